"""obsguide plumbing: the Hydra entry points, the stage executor, the cache and MLflow tracking."""
from pipeline.config import check_address_space

check_address_space()
