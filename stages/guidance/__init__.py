"""Training-free guidance: the ray-consistent observation likelihoods and weight schedules."""
from stages.guidance.likelihoods import Rays, SubvoxelLikelihood, VoxelLikelihood
from stages.guidance.ray_likelihood import BatchedRayObservations, RayObservations, ray_nll, ray_nll_terms
from stages.guidance.schedules import Constant, Cooldown, CosineDecay, LinearDecay, Posterior

__all__ = [
    "BatchedRayObservations", "Constant", "Cooldown", "CosineDecay", "LinearDecay", "Posterior", "RayObservations",
    "Rays", "SubvoxelLikelihood", "VoxelLikelihood", "ray_nll", "ray_nll_terms",
]
