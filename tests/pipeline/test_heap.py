"""The pipeline returns freed memory to the system: batch-sized buffers (glibc's mmap threshold fixed)
and the free pages inside the heap after every stage (malloc_trim)."""
from __future__ import annotations

import subprocess
import sys

import pytest

from pipeline.config import REPO_ROOT

RETAINED_MB = """
import sys
import numpy as np
if sys.argv[1] == "pipeline":
    import pipeline
def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024
a = np.ones(30 * 2**20 // 8)
del a   # glibc raises its dynamic mmap threshold to 30 MB after this free
before = rss_mb()
b = np.ones(20 * 2**20 // 8)
del b
print(rss_mb() - before)
"""


def _printed(script: str, *args: str) -> list[float]:
    """The numbers ``script`` prints, run in a fresh interpreter with ``args``."""
    out = subprocess.run([sys.executable, "-c", script, *args], cwd=REPO_ROOT, check=True,
                         capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"})
    return [float(x) for x in out.stdout.split()]


def _measured_mb(script: str, mode: str) -> float:
    """The one number ``script`` prints, run with ``mode`` as its argument."""
    value, = _printed(script, mode)
    return value


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc behaviour")
def test_importing_pipeline_stops_freed_buffers_staying_resident() -> None:
    """A freed 20 MB buffer stays resident in a plain interpreter (the control) and not after
    `import pipeline`."""
    control = _measured_mb(RETAINED_MB, "plain")
    if control < 15:
        pytest.skip(f"this C library does not keep freed 20 MB buffers resident ({control:.1f} MB)")
    assert _measured_mb(RETAINED_MB, "pipeline") < 5


FRAGMENTED_MB = """
import ctypes
import sys
from pipeline.config import return_free_heap
def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
blocks = [libc.malloc(4000) for _ in range(40000)]   # 160 MB in the heap, each block below any mmap threshold
for b in blocks:
    ctypes.memset(b, 1, 4000)
for i, b in enumerate(blocks):
    if i % 32:   # every 32nd block stays allocated, the last one included: the heap cannot shrink from its top
        libc.free(b)
before = rss_mb()
if sys.argv[1] == "trim":
    assert return_free_heap()
print(before - rss_mb())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc behaviour")
def test_free_pages_inside_the_heap_go_back_to_the_system() -> None:
    """Blocks freed between live ones stay resident (the control) until return_free_heap, which
    the executor calls after every node."""
    if _measured_mb(FRAGMENTED_MB, "control") > 20:
        pytest.skip("this C library returns free pages inside its heap by itself")
    assert _measured_mb(FRAGMENTED_MB, "trim") > 100


CHILD_PEAKS = """
import resource
from pipeline.config import peak_memory_mib
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, peak_memory_mib())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and the kernel's ru_maxrss at exec")
def test_a_run_reports_its_own_peak_not_the_resident_size_of_the_process_that_started_it() -> None:
    """A child started by a process holding 400 MiB: ru_maxrss carries the parent's size over,
    peak_memory_mib (what runs log and the bench reads) does not."""
    from pipeline.config import high_water_mib

    held = bytearray(400 * 2**20)
    held[::4096] = b"\1" * len(held[::4096])
    assert high_water_mib() > 400 and high_water_mib(2**22 + 1) is None
    inherited, own = _printed(CHILD_PEAKS)
    assert inherited > 400 > 200 > own


KEPT_MB = """
import ctypes
import sys
import numpy as np
if sys.argv[1] == "pipeline":
    import pipeline
def rss_mb():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024
before = rss_mb()
a = np.ones(8 * 2**20 // 8)
del a   # 8 MB freed at the top of the heap (or unmapped, where glibc mapped it on its own)
kept = rss_mb() - before
ctypes.CDLL("libc.so.6").malloc_trim(0)   # what return_free_heap does
print(kept, rss_mb() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc behaviour")
def test_a_stage_reuses_freed_memory_at_the_heap_top_and_the_executor_returns_it() -> None:
    """After `import pipeline` a freed 8 MB block stays for the next allocation instead of being
    faulted in again (the trim threshold), until return_free_heap hands it back."""
    control, _ = _printed(KEPT_MB, "plain")
    if control > 6:
        pytest.skip(f"this C library keeps a freed 8 MB block by itself ({control:.1f} MB)")
    kept, after_trim = _printed(KEPT_MB, "pipeline")
    assert kept > 6 and after_trim < 2
