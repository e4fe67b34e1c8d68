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


def noise_seed(seed: int, object_id: str) -> int:
    """The torch seed of an object's initial sampling noise (shared by every method: paired comparisons)."""
    return object_seed(seed, object_id, "noise", num_bytes=4)
