"""Training-free guidance: the ray-consistent observation likelihood and weight schedules."""
from stages.guidance.ray_likelihood import BatchedRayObservations, RayObservations, ray_nll, ray_nll_terms
from stages.guidance.schedules import SCHEDULES, make_schedule

__all__ = [
    "BatchedRayObservations", "RayObservations", "SCHEDULES", "make_schedule", "ray_nll", "ray_nll_terms",
]
