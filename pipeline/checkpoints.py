"""Partial results a stage can resume from, shared between runs whose keys differ only in
settings that act after the partial result.

A stage's entries are keyed by everything it reads (`pipeline.cache.stage_key`). A partial
result, such as the state of a sampling trajectory after k of its steps, may not depend on
all of that: two runs that differ only in a guidance weight applied after step k share their
first k steps. The stage names the reads its partial result does not depend on and what it
depends on instead (the weights of the steps taken); the digest is the node's key payload
with those reads removed and that added, so it is derived from declared settings only, never
from paths or time. Checkpoints are published atomically as the cache's derived folders
(`_checkpoints/<digest16>`), so an interrupted run leaves none half-written.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from pipeline.cache import Cache, StageKey

KIND = "checkpoints"


class Checkpoints:
    """The checkpoints of one node's run: its cache and its full key."""

    def __init__(self, cache: Cache, key: StageKey) -> None:
        """Bind the store to the cache and the node's key (its payload seeds every digest)."""
        self.cache, self.key = cache, key

    def digest(self, entry: str, independent: Iterable[str], depends_on: Mapping[str, Any]) -> str:
        """The key (sha256, as :class:`StageKey` hashes) of the node's payload for object folder
        ``entry``, with the reads in ``independent`` removed and ``depends_on`` added (a partial
        result's own identity)."""
        dropped = set(independent)
        params = {name: value for name, value in self.key.payload["params"].items() if name not in dropped}
        return str(StageKey({**self.key.payload, "params": params, "entry": entry, "partial": dict(depends_on)}))

    def find(self, digest: str) -> Path | None:
        """The published checkpoint folder of ``digest``, or None."""
        return self.cache.find_derived(KIND, digest)

    def save(self, digest: str, write: Callable[[Path], None]) -> Path:
        """Publish ``write(temporary folder)`` as the checkpoint of ``digest`` (once; atomic)."""
        return self.cache.derived(KIND, digest, write)
