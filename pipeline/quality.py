"""`python -m pipeline.quality`: what the shipped embedded backbone can do, measured.

Prints and writes (outputs/quality/quality.{json,md}, prior_sheet.png):
VAE reconstruction IoU of the evaluation objects at 32^3; the prior's IoU and CD from the
first view of high observability; and the CD of samples conditioned on shuffled images
(another object's first view, same noise) — the image must matter.
"""
from __future__ import annotations

import json
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from pipeline import config as _config  # noqa: F401
from pipeline.cache import atomic_write_json, atomic_write_text
from pipeline.runner import PRIOR_METHOD, Runner
from pipeline.summary import picture_sheet
from stages import render_observations
from stages.datasets.meshing import load_mesh, occupancy_grid
from stages.decode import logits_to_mesh
from stages.methods.run import sample
from stages.metrics.chamfer import evaluate_geometry


def vae_iou(runner: Runner, render_entries: list[Path]) -> list[float]:
    """IoU of VAE reconstructions (posterior mean -> decoder) of each GT occupancy grid."""
    R = runner.backbone.grid_resolution
    out = []
    for entry in render_entries:
        gt = occupancy_grid(load_mesh(entry / "gt.glb"), R)
        with torch.no_grad():
            rec = runner.backbone.decode_logits(runner.backbone.encode_occupancy(torch.from_numpy(gt)[None].float()))[0] > 0
        rec = rec.numpy()
        out.append(float((rec & gt).sum() / max((rec | gt).sum(), 1)))
    return out


def shuffled_cd(runner: Runner, render_entries: list[Path]) -> list[float]:
    """CD of prior samples conditioned on the next object's first view (same noise as the prior)."""
    cfg = runner.cfg
    entries = {o.entry: e for o, e in zip(runner.objects, render_entries)}
    inputs = runner._inputs(entries, runner.objects, multiview=False)
    shuffled = [inputs[(i + 1) % len(inputs)] for i in range(len(inputs))]
    for own, other in zip(inputs, shuffled):
        other.noise = own.noise
    cds = []
    bs = cfg.backbone.batch_size
    for i in range(0, len(shuffled), bs):
        latents, _ = sample(runner.backbone, OmegaConf.create(PRIOR_METHOD), cfg.sampler, cfg.guidance,
                            shuffled[i:i + bs], cfg.backbone.attention_layer)
        with torch.no_grad():
            logits = runner.backbone.decode_logits(latents).numpy()
        for j, lg in enumerate(logits):
            gt = load_mesh(render_entries[i + j] / "gt.glb")
            result = evaluate_geometry(logits_to_mesh(lg), gt, num_points=cfg.score.num_points, seed=cfg.seed,
                                       icp=OmegaConf.to_container(cfg.score.icp), chamfer=OmegaConf.to_container(cfg.score.chamfer))
            cds.append(float(result.metrics["cd"]))
    return cds


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Measure and report the shipped backbone's quality."""
    torch.set_num_threads(cfg.threads)
    cfg.method = OmegaConf.create(PRIOR_METHOD)
    runner = Runner(cfg)
    _, render_entries = runner.render()
    outcome = runner.run()
    rows = outcome.prior_rows
    vae = vae_iou(runner, render_entries)
    shuffled = shuffled_cd(runner, render_entries)
    prior_cd = [r["cd"] for r in rows]
    result = {"objects": len(rows), "vae_iou": float(np.mean(vae)), "prior_iou": float(np.mean([r["iou"] for r in rows])),
              "prior_cd": float(np.mean(prior_cd)), "shuffled_cd": float(np.mean(shuffled)),
              "cd_ratio_prior_over_shuffled": float(np.mean(prior_cd) / np.mean(shuffled)),
              "sampler_steps": cfg.sampler.steps, "cfg_strength": cfg.sampler.cfg_strength,
              "per_object": [{"object": r["object"], "vae_iou": v, "prior_iou": r["iou"], "prior_cd": r["cd"], "shuffled_cd": s}
                             for r, v, s in zip(rows, vae, shuffled)]}
    out = Path(cfg.paths.outputs) / "quality"
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "quality.json", result)
    md = ("| metric | value | target |\n|---|---|---|\n"
          f"| VAE reconstruction IoU (32^3) | {result['vae_iou']:.3f} | >= 0.90 |\n"
          f"| prior IoU (view 0 of high) | {result['prior_iou']:.3f} | >= 0.45 |\n"
          f"| prior CD x1e3 | {result['prior_cd']:.2f} | |\n"
          f"| shuffled-image CD x1e3 | {result['shuffled_cd']:.2f} | |\n"
          f"| prior CD / shuffled CD | {result['cd_ratio_prior_over_shuffled']:.3f} | <= 0.5 |\n")
    atomic_write_text(out / "quality.md", md)
    score_key = outcome.keys["align_score_prior"]
    sheet = picture_sheet([runner.cache.entry_dir("align_score", score_key, o.entry) / "novel_views.png" for o in runner.objects],
                          out / "prior_sheet.png")
    print(md)
    print(f"written to {out} (prior sheet: {sheet})")


if __name__ == "__main__":
    main()
