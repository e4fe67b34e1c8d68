# Also decode and score the plain prior for the same objects (paired "prior CD" in the summary).
prior_baseline: true
