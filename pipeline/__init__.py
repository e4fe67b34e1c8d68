"""obsguide plumbing: the Hydra entry points, the stage executor, the cache and MLflow tracking."""
from pipeline.config import bound_heap_retention, check_address_space

check_address_space()
bound_heap_retention()
