# Guidance rays come from the rendered depth of the observability level's views (the benchmark).
source: rendered
root: null
