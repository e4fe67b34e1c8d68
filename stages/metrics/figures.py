"""Figures of a whole run: the guidance trace."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def trace_plot(traces: list[dict], out: Path) -> Path | None:
    """Guidance at work: energy terms and gradient / velocity norms against t (one line per
    object); None when no trace has steps (an unguided method)."""
    traces = [t for t in traces if t.get("t")]
    if not traces:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.5))
    for tr in traces:
        axes[0].plot(tr["t"], tr["occupancy"], color="tab:blue", alpha=0.4)
        axes[0].plot(tr["t"], tr["free"], color="tab:red", alpha=0.4)
        axes[1].plot(tr["t"], np.asarray(tr["grad_norm"]) * np.asarray(tr["weight"]), color="tab:green", alpha=0.4)
        axes[2].plot(tr["t"], tr["velocity_norm"], color="tab:gray", alpha=0.4)
    axes[0].set_title("energy terms (blue occupancy, red free space)")
    axes[1].set_title("|lambda_g(t) grad J|")
    axes[2].set_title("|v|")
    for ax in axes:
        ax.set_xlabel("t (0 noise, 1 data)")
    axes[0].set_yscale("log")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
