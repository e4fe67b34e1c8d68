"""`python -m pipeline.figure`: the README's picture, regenerated from the pipeline's own entries.

For the first `figure.objects` objects of the configured experiment (any override applies):
the ground truth, the prior and the configured method, rendered in one grey from one oblique view each,
with the object id and both CDs under the row; written to `figure.out` (a small PNG).
"""
from __future__ import annotations

import io
from pathlib import Path

import hydra
import numpy as np
import torch
import trimesh
from hydra.utils import instantiate
from omegaconf import DictConfig, open_dict
from PIL import Image, ImageDraw, ImageFont

from pipeline import config as _config  # noqa: F401  (registers ${repo_root:})
from pipeline.cache import atomic_write_bytes
from pipeline.experiment import Experiment
from pipeline.graph import BASELINE_PREFIX, METHOD_PREFIX, RENDER
from pipeline.validate import bad_input_exits, check_mesh_dataset, validate
from stages.datasets.meshing import load_mesh
from stages.metrics.heatmaps import render_views
from stages.rendering.cameras import orbit_camera

CAPTION = 22


GREY = (175, 175, 175, 255)


def _grey(mesh):
    """The mesh in one shaded grey: the picture compares geometry, and decoded colours are
    mostly the photo's white background."""
    if mesh is None:
        return None
    plain = mesh.copy()
    plain.visual = trimesh.visual.ColorVisuals(plain, vertex_colors=np.tile(GREY, (len(plain.vertices), 1)))
    return plain


def _row(meshes: list, size: int) -> np.ndarray:
    """One object's meshes rendered side by side from one oblique camera."""
    camera = orbit_camera(35.0, 25.0, 1.6, size, size, 280.0 * size / 256)
    return np.concatenate([render_views(_grey(m), [camera])[0] for m in meshes], axis=1)


MIN_CELL = 32
"""The smallest rendered cell in pixels that still shows a shape."""


def check_figure(figure: DictConfig) -> None:
    """Refuse, before any sampling, a figure that cannot be drawn or written: fewer than one
    object, cells below MIN_CELL pixels, an ``out`` whose folder is a file or that is a folder."""
    from pipeline.validate import ConfigError, check_number

    for key, low in (("objects", 1), ("size", MIN_CELL)):
        check_number(f"figure.{key}", figure[key], low, integer=True)
    blocking = next((p for p in Path(figure.out).parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise ConfigError(f"figure.out={figure.out}: {blocking} is a file, not a folder")
    if Path(figure.out).is_dir():
        raise ConfigError(f"figure.out={figure.out}: is a folder; give the picture's file name "
                          f"(e.g. figure.out={Path(figure.out) / 'overview.png'})")


def figure_object_count(cfg: DictConfig) -> int:
    """How many objects the figure shows: ``figure.objects``, fewer when ``dataset.num_objects``
    asks for fewer, and at most what the dataset holds (after ``dataset.objects``) unless
    ``dataset.num_objects`` was given, whose own check then names it."""
    if cfg.dataset.num_objects is not None:
        return min(cfg.figure.objects, cfg.dataset.num_objects)
    validate(cfg)
    return min(cfg.figure.objects, len(instantiate(cfg.dataset, _convert_="all").load()))


@hydra.main(config_path="../conf", config_name="figure", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Run (or reuse) the experiment on the first objects and draw ground truth | prior | method."""
    with bad_input_exits():
        check_mesh_dataset(cfg, "pipeline.figure")
        check_figure(cfg.figure)
        with open_dict(cfg):
            cfg.dataset.num_objects = figure_object_count(cfg)
            cfg.summary.prior_baseline = True
        experiment = Experiment(cfg)
    torch.set_num_threads(cfg.threads)
    outcome = experiment.run()
    ex, size = experiment.executor, cfg.figure.size
    method_decode = ex.graph.node(ex.graph.results[METHOD_PREFIX]).upstream["decode"]
    prior_decode = ex.graph.node(ex.graph.results[BASELINE_PREFIX]).upstream["decode"]
    font = ImageFont.load_default(size=15)
    rows = []
    for i, spec in enumerate(experiment.objects):
        meshes = [load_mesh(ex.artifact(RENDER, i).gt_path), ex.artifact(prior_decode, i).mesh,
                  ex.artifact(method_decode, i).mesh]
        strip = Image.fromarray(np.concatenate([_row(meshes, size), np.full((CAPTION, 3 * size, 3), 255, np.uint8)]))
        ImageDraw.Draw(strip).text((6, size + 3), f"{spec.object_id}: prior CD {outcome.prior_rows[i]['cd']:.1f}, "
                                   f"{cfg.method.name} CD {outcome.rows[i]['cd']:.1f}", fill="black", font=font)
        rows.append(np.asarray(strip))
    head = Image.new("RGB", (3 * size, CAPTION), "white")
    for k, title in enumerate(("ground truth", "prior", cfg.method.name)):
        ImageDraw.Draw(head).text((k * size + 6, 3), title, fill="black", font=font)
    picture = Image.fromarray(np.concatenate([np.asarray(head), *rows]))
    out = Path(cfg.figure.out)
    buffer = io.BytesIO()
    picture.save(buffer, format="PNG", optimize=True)
    atomic_write_bytes(out, buffer.getvalue())
    print(f"wrote {out} ({picture.width}x{picture.height})")


if __name__ == "__main__":
    main()
