"""What a run imports before it computes anything: a run whose entries are all cached should
pay for reading them, not for importing the scoring libraries (issue 19's cached path)."""
import subprocess
import sys

SCORING_ONLY = ("open3d", "scipy.stats", "torchvision", "lpips", "stlpips_pytorch", "matplotlib.pyplot", "pyrender")
"""Libraries only scoring, figures or rendering use (0.5-1.2 s each to import on 2 cores)."""


def test_building_the_graphs_imports_no_scoring_library():
    probe = ("import sys, pipeline.__main__, pipeline.experiment, pipeline.graph, pipeline.capture_graph; "
             f"print(','.join(m for m in {SCORING_ONLY!r} if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "", f"imported at start-up: {loaded}"
