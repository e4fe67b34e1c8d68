"""Per-object randomness: every random choice about an object is seeded by (seed, object, purpose).

So results never depend on batch composition or order, and two purposes (the views picked,
the initial noise, the novel views) never share a stream.
"""
from __future__ import annotations

import hashlib

import numpy as np


def object_seed(seed: int, object_id: str, purpose: str, num_bytes: int = 8) -> int:
    """A non-negative integer seed derived from (seed, object id, purpose) by sha256."""
    digest = hashlib.sha256(f"{seed}:{object_id}:{purpose}".encode()).digest()
    return int.from_bytes(digest[:num_bytes], "little")


def object_rng(seed: int, object_id: str, purpose: str) -> np.random.Generator:
    """A numpy generator for one purpose of one object."""
    return np.random.default_rng(object_seed(seed, object_id, purpose))


def noise_seed(seed: int, object_id: str, member: int = 0) -> int:
    """The torch seed of an object's initial sampling noise (shared by every method: paired comparisons).

    ``member`` > 0 draws the noise of an ensemble's further samples (``sampler.ensemble``), each
    from its own stream; member 0 is the single sample's noise, so an ensemble extends it."""
    if member < 0:
        raise ValueError(f"an ensemble member is numbered from 0, got {member}")
    return object_seed(seed, object_id, "noise" if member == 0 else f"noise:{member}", num_bytes=4)
