"""Aggregating per-object metrics and writing the run's tables and picture sheet."""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np
from PIL import Image

HEADLINE = ("cd", "sd", "iou", "fscore_0.01", "fscore_0.05", "lpips", "stlpips_vgg", "stlpips_alex", "psnr", "ssim")


def aggregate(rows: list[dict], prefix: str = "") -> dict[str, float]:
    """Mean of every numeric metric over objects (plus the number of empty predictions)."""
    out: dict[str, float] = {}
    keys = sorted({k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and k != "object"})
    for k in keys:
        values = [float(r[k]) for r in rows if isinstance(r.get(k), (int, float)) and math.isfinite(float(r[k]))]
        if values:
            out[prefix + k] = float(np.mean(values))
    if rows and "empty" in rows[0]:
        out[prefix + "n_empty"] = float(sum(int(r.get("empty", 0)) for r in rows))
    return out


def per_object_csv(rows: list[dict]) -> str:
    """The per-object table as CSV text."""
    keys = ["object"] + sorted({k for r in rows for k in r} - {"object"})
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys)
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def picture_sheet(paths: list[Path], out: Path, max_width: int = 2048) -> Path | None:
    """Stack per-object images (same width after resizing) into one PNG."""
    images = [Image.open(p).convert("RGB") for p in paths if p.is_file()]
    if not images:
        return None
    width = min(max_width, max(im.width for im in images))
    resized = [im.resize((width, max(1, round(im.height * width / im.width)))) for im in images]
    sheet = Image.new("RGB", (width, sum(im.height for im in resized)), "white")
    y = 0
    for im in resized:
        sheet.paste(im, (0, y))
        y += im.height
    sheet.save(out)
    return out


def trace_plot(traces: list[dict], out: Path) -> Path | None:
    """Guidance at work: mean energy terms and gradient / velocity norms against t (one line per object)."""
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


def format_summary(metrics: dict[str, float], note: str) -> str:
    """A few lines for the terminal."""
    def get(k: str) -> str:
        return f"{metrics[k]:.3f}" if k in metrics else "n/a"

    perceptual = "lpips" if "lpips" in metrics else next((k for k in metrics if k.startswith("stlpips")), "lpips")
    lines = [f"CD x1e3 {get('cd')}  SD x1e3 {get('sd')}  IoU {get('iou')}  {perceptual} {get(perceptual)}  "
             f"PSNR {get('psnr')}  empty {get('n_empty')}",
             f"prior (same objects, same noise): CD {get('prior_cd')}  SD {get('prior_sd')}  IoU {get('prior_iou')}"]
    if note:
        lines.append(note)
    return "\n".join(lines)
