"""Hydra/OmegaConf setup shared by every entry point."""
from __future__ import annotations

import ctypes
import math
import os
import sys
from functools import lru_cache
from pathlib import Path

from omegaconf import OmegaConf

REPO_ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = REPO_ROOT / "conf"


CGROUP_CPU_MAX = Path("/sys/fs/cgroup/cpu.max")
"""A cgroup v2 CPU quota (``<quota> <period>`` or ``max <period>``): a container's ``--cpus``."""


def cgroup_cpu_quota(path: Path = CGROUP_CPU_MAX) -> int | None:
    """The CPUs a cgroup v2 quota grants (rounded up; None without a quota or a readable file)."""
    try:
        fields = path.read_text().split()
    except OSError:
        return None
    if len(fields) != 2 or fields[0] == "max" or not all(f.isdigit() for f in fields) or int(fields[1]) == 0:
        return None
    return max(1, math.ceil(int(fields[0]) / int(fields[1])))


def usable_cpus(quota_path: Path = CGROUP_CPU_MAX) -> int:
    """The CPUs this process may use: its affinity set, capped by a cgroup CPU quota, so that
    the default thread count uses a larger machine's cores without oversubscribing a container
    whose quota is smaller than the cores it sees."""
    count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = cgroup_cpu_quota(quota_path)
    return max(1, min(count, quota) if quota else count)


def register_resolvers() -> None:
    """``${repo_root:}`` resolves to the absolute repository root (outputs live under it);
    ``${mul:a,b}`` to the product a * b (a table's weights on another scale);
    ``${usable_cpus:}`` to the CPUs this process may use (the default ``threads``)."""
    if not OmegaConf.has_resolver("repo_root"):
        OmegaConf.register_new_resolver("repo_root", lambda: str(REPO_ROOT))
    if not OmegaConf.has_resolver("mul"):
        OmegaConf.register_new_resolver("mul", lambda a, b: float(a) * float(b))
    if not OmegaConf.has_resolver("usable_cpus"):
        OmegaConf.register_new_resolver("usable_cpus", usable_cpus, use_cache=True)  # read once per process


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

HEAP_TRIM_THRESHOLD_BYTES = 64 * 2**20
"""Free memory at the top of the heap kept for the next allocations instead of being returned at
once; the executor returns it between stages (:func:`return_free_heap`)."""


def bound_heap_retention(threshold: int = HEAP_MMAP_THRESHOLD_BYTES, trim: int = HEAP_TRIM_THRESHOLD_BYTES) -> bool:
    """Fix glibc's mmap threshold at ``threshold`` bytes and its trim threshold at ``trim``;
    returns whether the mmap threshold was set.

    glibc raises the mmap threshold after each large free (up to 32 MB), so the batch-sized
    tensors of a sampling step (a batch of 30 at 64^3 is 31 MB) are then carved from the heap
    and kept there after they are freed: the default run's peak memory was 230 MB higher for
    it, at the same speed (measured on the sample stage). Fixing it also stops glibc adapting
    its trim threshold, which then stays at 128 KB: every free at the heap's top handed the
    pages back and the next allocation faulted them in again, which made a guided sampling step
    at batch 30 about 20 % slower than with 64 MB kept (docs/benchmarks.md). Each is left as
    it is when the user set MALLOC_MMAP_THRESHOLD_ or MALLOC_TRIM_THRESHOLD_; nothing happens
    off glibc. The `pipeline` package calls it on import.
    """
    import os

    libc = _glibc()
    if libc is None:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        libc.mallopt(m_trim_threshold, int(trim))
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return False
    return bool(libc.mallopt(m_mmap_threshold, int(threshold)))


def return_free_heap() -> bool:
    """Hand the free pages inside glibc's heap back to the system (``malloc_trim``, well under
    a millisecond); returns whether it ran (never off glibc).

    A stage's smaller tensors, meshes and arrays leave freed blocks spread through the heap,
    which stay resident: the default run carried its scoring's and sampling's high-water marks
    into the next stages and peaked at 1,935-1,981 MiB from an empty store, 1,598-1,764 MiB
    with this called after every node (docs/benchmarks.md). The executor calls it after each node.
    """
    libc = _glibc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True


def high_water_mib(pid: int | str = "self") -> float | None:
    """A process's peak resident memory so far in MiB (Linux's VmHWM: the high-water mark of
    its own memory since it started its program), or None without /proc or once it has gone."""
    try:
        with open(f"/proc/{pid}/status") as lines:
            return next((int(line.split()[1]) / 1024 for line in lines if line.startswith("VmHWM:")), None)
    except OSError:
        return None


def peak_memory_mib() -> float:
    """This process's peak resident memory so far in MiB: :func:`high_water_mib`, not
    ``ru_maxrss``, which on Linux also holds the resident size of the parent it was forked from
    (the kernel carries it over at exec), so a run started by a large process would report
    that one's size; ``ru_maxrss`` only where there is no /proc."""
    import resource

    peak = high_water_mib()
    if peak is not None:
        return peak
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


@lru_cache(maxsize=1)
def _glibc() -> ctypes.CDLL | None:
    """glibc as a ctypes library, or None where the C library is another."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None
