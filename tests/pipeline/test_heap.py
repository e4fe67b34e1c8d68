"""The pipeline returns freed batch-sized buffers to the system (glibc's mmap threshold fixed)."""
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


def _retained_mb(importing: str) -> float:
    out = subprocess.run([sys.executable, "-c", RETAINED_MB, importing], cwd=REPO_ROOT, check=True,
                         capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"})
    return float(out.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc behaviour")
def test_importing_pipeline_stops_freed_buffers_staying_resident() -> None:
    """A freed 20 MB buffer stays resident in a plain interpreter (the control) and not after
    `import pipeline`."""
    control = _retained_mb("plain")
    if control < 15:
        pytest.skip(f"this C library does not keep freed 20 MB buffers resident ({control:.1f} MB)")
    assert _retained_mb("pipeline") < 5
