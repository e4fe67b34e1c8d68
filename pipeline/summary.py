"""Aggregating per-object metrics, the run's tables and its labelled picture sheets."""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

MAX_SHEET_SIDE = 4096
LABEL_HEIGHT = 26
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


def labelled_grid(images: list[Path], labels: list[str], out_stem: Path, max_side: int = MAX_SHEET_SIDE,
                  max_cell_width: int = 1536) -> list[Path]:
    """Per-object images as grid pages with each cell's label under it, at most ``max_side``
    pixels a side: ``<out_stem>.png``, then ``<out_stem>_p2.png``, ... Missing images are
    skipped; returns the pages written (none when no image exists)."""
    cells = [(Image.open(p).convert("RGB"), label) for p, label in zip(images, labels) if p.is_file()]
    if not cells:
        return []
    width = min(max_cell_width, max_side, max(im.width for im, _ in cells))
    font = ImageFont.load_default(size=18)
    resized = [(im.resize((width, max(1, round(im.height * width / im.width)))), label) for im, label in cells]
    cell_h = min(max(im.height for im, _ in resized) + LABEL_HEIGHT, max_side)
    cols, rows = max(1, max_side // width), max(1, max_side // cell_h)
    per_page = cols * rows
    pages: list[Path] = []
    for start in range(0, len(resized), per_page):
        chunk = resized[start:start + per_page]
        used_cols = min(cols, len(chunk))
        page = Image.new("RGB", (used_cols * width, -(-len(chunk) // used_cols) * cell_h), "white")
        draw = ImageDraw.Draw(page)
        for k, (im, label) in enumerate(chunk):
            x, y = (k % used_cols) * width, (k // used_cols) * cell_h
            page.paste(im.crop((0, 0, width, min(im.height, cell_h - LABEL_HEIGHT))), (x, y))
            draw.text((x + 6, y + cell_h - LABEL_HEIGHT + 3), label, fill="black", font=font)
        path = out_stem.with_name(out_stem.name + (f"_p{len(pages) + 1}" if pages else "") + ".png")
        page.save(path)
        pages.append(path)
    return pages


CAPTURE_METRICS = (("depth residual median m", "depth_residual_median_m"), ("silhouette IoU", "silhouette_iou"),
                   ("coverage", "coverage"), ("empty", "empty"))


def format_summary(metrics: dict[str, float], note: str) -> str:
    """A few lines for the terminal: the shape metrics against the ground truth, or, for RGB-D
    captures (which have none), the agreement with the measured depth."""
    def get(k: str) -> str:
        return f"{metrics[k]:.3f}" if k in metrics else "n/a"

    if "cd" not in metrics and "silhouette_iou" in metrics:
        def line(prefix: str) -> str:
            return "  ".join(f"{label} {metrics[prefix + k]:.4g}" for label, k in CAPTURE_METRICS
                             if prefix + k in metrics)
        lines = [f"against the measured depth: {line('')}"]
        if "prior_silhouette_iou" in metrics:
            lines.append(f"prior (same capture, same noise): {line('prior_')}")
    else:
        perceptual = "lpips" if "lpips" in metrics else next((k for k in metrics if k.startswith("stlpips")), "lpips")
        lines = [f"CD x1e3 {get('cd')}  SD x1e3 {get('sd')}  IoU {get('iou')}  {perceptual} {get(perceptual)}  "
                 f"PSNR {get('psnr')}  empty {get('n_empty')}",
                 f"prior (same objects, same noise): CD {get('prior_cd')}  SD {get('prior_sd')}  IoU {get('prior_iou')}"]
    if note:
        lines.append(note)
    return "\n".join(lines)


def observation_totals(counts: dict[str, dict]) -> dict[str, float]:
    """Totals over the user's observation files of the rays kept and the inputs dropped."""
    keys = sorted({k for c in counts.values() for k, v in c.items() if isinstance(v, int)})
    return {f"observations.{k}": float(sum(c.get(k, 0) for c in counts.values())) for k in keys}


def observation_line(counts: dict[str, dict]) -> str:
    """One summary line about the user's observation files ('' when the observations were rendered)."""
    if not counts:
        return ""
    t = observation_totals(counts)

    def dropped(item: tuple[str, dict]) -> int:
        return item[1].get("dropped_nonfinite", 0) + item[1].get("dropped_invalid_depth", 0)

    worst = max(counts.items(), key=dropped)
    where = f"most in {worst[1]['file']}; " if dropped(worst) else ""
    line = (f"observation files: {int(t['observations.rays'])} rays kept; dropped {int(t['observations.dropped_nonfinite'])} "
            f"non-finite points and {int(t['observations.dropped_invalid_depth'])} negative or non-finite depth pixels "
            f"({where}per file: observations.csv)")
    if outside := int(t.get("observations.dropped_outside_mask", 0)):
        line += f"; {outside} depth readings outside their views' masks left out"
    among = int(t.get("observations.origins_among_points", 0))
    if among:
        line += (f"; {among} rays start inside the bounding box of their object's points and claim its inside free "
                 "(are those origins camera centres?)")
    return line


def seconds_line(seconds: dict[str, float], at_least: float = 0.5) -> str:
    """One line on where a run's time went: each node that computed for ``at_least`` seconds,
    largest first ('' when every entry was cached)."""
    spent = sorted(((s, name) for name, s in seconds.items() if s >= at_least), reverse=True)
    if not spent:
        return ""
    return "computed in: " + ", ".join(f"{name} {s:.0f} s" if s >= 10 else f"{name} {s:.1f} s" for s, name in spent)
