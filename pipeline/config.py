"""Hydra/OmegaConf setup shared by every entry point."""
from __future__ import annotations

import ctypes
import sys
from functools import lru_cache
from pathlib import Path

from omegaconf import OmegaConf

REPO_ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = REPO_ROOT / "conf"


def register_resolvers() -> None:
    """``${repo_root:}`` resolves to the absolute repository root (outputs live under it);
    ``${mul:a,b}`` to the product a * b (a table's weights on another scale)."""
    if not OmegaConf.has_resolver("repo_root"):
        OmegaConf.register_new_resolver("repo_root", lambda: str(REPO_ROOT))
    if not OmegaConf.has_resolver("mul"):
        OmegaConf.register_new_resolver("mul", lambda a, b: float(a) * float(b))


register_resolvers()


MIN_ADDRESS_SPACE_GIB = 6
"""torch and open3d reserve address space at import: under `ulimit -v 3G` importing torch aborts
(std::bad_alloc) and 4 GiB fails inside open3d; 6 GiB works (measured)."""


def check_address_space(minimum_gib: float = MIN_ADDRESS_SPACE_GIB) -> None:
    """Exit with a clear message (code 2) when the process may not map enough virtual memory,
    instead of letting `import torch` abort. The `pipeline` package calls it on import, before
    any entry point imports torch."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY and soft < minimum_gib * 2**30:
        print(f"error: the virtual-memory limit (ulimit -v) is {soft / 2**30:.1f} GiB; obsguide needs at least "
              f"{minimum_gib} GiB of address space (torch and open3d reserve it at import). Raise it, e.g. "
              "`ulimit -v unlimited`, and run again.", file=sys.stderr)
        raise SystemExit(2)


HEAP_MMAP_THRESHOLD_BYTES = 16 * 2**20
"""Allocations at least this large get their own mapping, returned to the system when freed."""


def bound_heap_retention(threshold: int = HEAP_MMAP_THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes; returns whether it was set.

    glibc raises the threshold after each large free (up to 32 MB), so the batch-sized
    tensors of a sampling step (a batch of 30 at 64^3 is 31 MB) are then carved from the heap
    and kept there after they are freed: the default run's peak memory was 230 MB higher for
    it, at the same speed (measured on the sample stage). Nothing happens off glibc or when
    the user set MALLOC_MMAP_THRESHOLD_ themselves. The `pipeline` package calls it on import.
    """
    import os

    libc = _glibc()
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or libc is None:
        return False
    m_mmap_threshold = -3
    return bool(libc.mallopt(m_mmap_threshold, int(threshold)))


def return_free_heap() -> bool:
    """Hand the free pages inside glibc's heap back to the system (``malloc_trim``, well under
    a millisecond); returns whether it ran (never off glibc).

    A stage's smaller tensors, meshes and arrays leave freed blocks spread through the heap,
    which stay resident: the default run carried its scoring's and sampling's high-water marks
    into the next stages and peaked at 1,935-1,981 MiB from an empty store, 1,757-1,764 MiB
    with this called after every node (docs/benchmarks.md). The executor calls it after each node.
    """
    libc = _glibc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True


@lru_cache(maxsize=1)
def _glibc() -> ctypes.CDLL | None:
    """glibc as a ctypes library, or None where the C library is another."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None
