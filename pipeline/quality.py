"""`python -m pipeline.quality`: what the shipped backbone and the configured guidance can do,
measured against reference rows that bound them.

Prints and writes outputs/quality/quality.{json,md} and a copy named after the dataset and
level, quality_<dataset>_<level>.{json,md} (then _base<b> and _seed<s> where the object stream
``dataset.base_seed`` or the benchmark ``seed`` is not 0, and the run's other overrides, so the
rows of a sweep, ``guidance.lambda_g=512,2048 -m``, each keep theirs), and prior_sheet.png, for
the configured dataset, observability level and method (any override applies; ``overrides`` in
the JSON lists them):

- ceiling: the ground truth's occupancy encoded and decoded by the backbone's VAE (what its
  decoder can represent at best); ``vae_iou`` is its IoU;
- observed: the observed points voxelised, no model at all;
- prior and ours (the configured method), scored by the pipeline itself (same objects, noise);
- shuffled: the prior conditioned on another object's image (the image must matter; one sample
  per object, also under an ensemble);
- gt_violation_rate: the fraction of observed rays on which the ground truth's occupancy grid
  contradicts the configured likelihood, and the same for every likelihood of the guidance
  group (``gt_violation_rate_by_likelihood``);
- gt_energy_per_ray / ours_energy_per_ray: the configured likelihood's energy per ray of the
  ground truth (its occupancy as logits +-10) and of the method's final shapes, split into
  the occupancy and free-space parts (unweighted: lambda_f is not applied);
- ceiling_volume / prior_volume / ours_volume: each shape's occupied voxels against the
  ground truth's at the same resolution (``ratio``: its voxels over the truth's; ``missed``
  and ``extra``: the truth's voxels it leaves empty and its voxels outside the truth, as
  fractions of the truth's). CD normalises both shapes to the unit box, so a shape eroded or
  dilated all round scores almost as well as the truth; these say which way a shape errs;
- prior_uncertainty / ours_uncertainty: the voxels whose occupancy probability lies in (0.1,
  0.9) (for an ensemble, ``sampler.ensemble``, where its members disagree; for one sample the
  decoder's soft band at the surface): ``share`` (of the truth's voxels), ``errors_flagged``
  (the fraction of the shape's wrong voxels among them), ``uncertain_wrong`` (the fraction of
  them that are wrong).
"""
from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import TYPE_CHECKING

import hydra
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from pipeline import config as _config  # noqa: F401
from pipeline.cache import write_report
from pipeline.experiment import Experiment
from pipeline.graph import BASELINE_PREFIX, METHOD_PREFIX, OBSERVATIONS, RENDER, method_config
from pipeline.summary import labelled_grid
from pipeline.validate import bad_input_exits, check_mesh_dataset
from stages.align_score import uncertainty_terms, volume_terms, voxel_iou
from stages.datasets.meshing import load_mesh, occupancy_grid
from stages.decode import logits_to_mesh
from stages.guidance.likelihoods import occupancy_logits
from stages.guidance.ray_likelihood import ray_nll_terms
from stages.inputs import level_rays, object_inputs
from stages.methods.ours import likelihood_of, likelihood_rays
from stages.metrics.chamfer import evaluate_geometry
from stages.observations import voxelize_points
from stages.seeding import noise_seed

if TYPE_CHECKING:
    from pipeline.experiment import Outcome


def _score(cfg: DictConfig, logits: np.ndarray, gt_mesh) -> tuple[float, float]:
    """CD (the pipeline's protocol) and voxel IoU of one logit grid."""
    s = cfg.score
    result = evaluate_geometry(logits_to_mesh(logits, cfg.decode.threshold), gt_mesh, num_points=s.num_points,
                               seed=cfg.seed, icp=OmegaConf.to_container(s.icp), chamfer=OmegaConf.to_container(s.chamfer))
    return float(result.metrics["cd"]), voxel_iou(logits, gt_mesh, cfg.decode.threshold)


def _energy(likelihood, logits: torch.Tensor, obs) -> dict[str, float]:
    """The likelihood's per-ray energy terms of one logit grid on counted observations."""
    terms = ray_nll_terms(likelihood.grid_logits(logits[None].float()), obs, reduction="per_ray")
    return {name: float(value[0]) for name, value in terms.items()}


def _decoded(experiment: Experiment, prefix: str) -> list:
    """The decoded entries of the method (METHOD_PREFIX) or baseline (BASELINE_PREFIX) branch."""
    ex = experiment.executor
    return ex.artifacts(ex.graph.node(ex.graph.results[prefix]).upstream["decode"])


def reference_rows(experiment: Experiment) -> list[dict]:
    """Per object: ceiling, observed, violation rates and energies (see the module docstring);
    the energies read the observations stage's counts where the graph ran it."""
    cfg, backbone = experiment.cfg, experiment.context.backbone
    g = cfg.guidance
    likelihood = likelihood_of(g)
    others = {name: instantiate(g.likelihoods[name]) for name in g.likelihoods}
    ex = experiment.executor
    ours, prior = _decoded(experiment, METHOD_PREFIX), _decoded(experiment, BASELINE_PREFIX)
    counted = ex.artifacts(OBSERVATIONS) if OBSERVATIONS in ex.runs else [None] * len(ours)
    rows = []
    per_object = zip(experiment.objects, ex.artifacts(RENDER), ours, prior, counted)
    for spec, views, decoded, prior_decoded, obs in tqdm(per_object, total=len(ours), desc="reference_rows",
                                                         unit="object", dynamic_ncols=True):
        gt_mesh = load_mesh(views.gt_path)
        gt = torch.from_numpy(occupancy_grid(gt_mesh, backbone.grid_resolution))
        rays = likelihood_rays(level_rays(cfg, spec.object_id, views, noise_seed(cfg.seed, spec.object_id)))
        with torch.no_grad():
            ceiling = backbone.decode_logits(backbone.encode_occupancy(gt[None].float().to(backbone.device)))[0].cpu().numpy()
        observed = occupancy_logits(voxelize_points(rays.points.numpy(), backbone.grid_resolution)).numpy()
        row = {"object": spec.object_id}
        row["ceiling_cd"], row["ceiling_iou"] = _score(cfg, ceiling, gt_mesh)
        row["observed_cd"], row["observed_iou"] = _score(cfg, observed, gt_mesh)
        row["gt_violation_rate"] = float(likelihood.violations(rays, gt).float().mean())
        row["gt_violation_rate_by_likelihood"] = {n: float(lk.violations(rays, gt).float().mean()) for n, lk in others.items()}
        obs = obs if obs is not None else likelihood.observe(rays, backbone.grid_resolution)
        row["gt_energy_per_ray"] = _energy(likelihood, occupancy_logits(gt), obs)
        row["ours_energy_per_ray"] = _energy(likelihood, torch.from_numpy(decoded.logits), obs)
        for name, logits in (("ceiling", ceiling), ("prior", prior_decoded.logits), ("ours", decoded.logits)):
            row[f"{name}_volume"] = volume_terms(logits, gt.numpy(), cfg.decode.threshold)
        for name, logits in (("prior", prior_decoded.logits), ("ours", decoded.logits)):
            row[f"{name}_uncertainty"] = uncertainty_terms(logits, gt.numpy(), cfg.decode.threshold)
        rows.append(row)
    return rows


def shuffled_cd(experiment: Experiment) -> list[float]:
    """CD of prior samples conditioned on the next object's first view (each with its own noise)."""
    cfg, backbone = experiment.cfg, experiment.context.backbone
    views = experiment.executor.artifacts(RENDER)
    inputs = [object_inputs(cfg, o.object_id, v, backbone, 1, False) for o, v in zip(experiment.objects, views)]
    shuffled = [inputs[(i + 1) % len(inputs)] for i in range(len(inputs))]
    for own, other in zip(inputs, shuffled):
        other.noise = own.noise
    prior = instantiate(method_config(cfg.summary.baseline))
    cds, bs = [], cfg.backbone.batch_size
    for i in tqdm(range(0, len(shuffled), bs), desc="shuffled_prior", unit="batch", dynamic_ncols=True):
        latents, _ = prior.sample(backbone, shuffled[i:i + bs], cfg, progress=False)
        with torch.no_grad():
            logits = backbone.decode_logits(latents.to(backbone.device)).cpu().numpy()
        cds += [_score(cfg, lg, load_mesh(v.gt_path))[0] for lg, v in zip(logits, views[i:i + bs])]
    return cds


def _mean(rows: list[dict], key: str) -> float:
    return float(np.mean([r[key] for r in rows]))


def _mean_parts(rows: list[dict], key: str) -> dict[str, float]:
    return {part: float(np.mean([r[key][part] for r in rows])) for part in rows[0][key]}


def summarise(cfg: DictConfig, outcome: Outcome, refs: list[dict], shuffled: list[float]) -> dict:
    """quality.json: means, the reference rows and per-object values."""
    ours, prior = outcome.rows, outcome.prior_rows
    result = {"objects": len(ours), "dataset": cfg.dataset.name, "base_seed": cfg.dataset.base_seed,
              "observability": cfg.observability.name, "method": cfg.method.name, "likelihood": cfg.guidance.likelihood,
              "sampler_steps": cfg.sampler.steps, "sampler_ensemble": cfg.sampler.ensemble,
              "cfg_strength": cfg.sampler.cfg_strength,
              "vae_iou": _mean(refs, "ceiling_iou"), "ceiling_cd": _mean(refs, "ceiling_cd"),
              "ceiling_iou": _mean(refs, "ceiling_iou"), "observed_cd": _mean(refs, "observed_cd"),
              "observed_iou": _mean(refs, "observed_iou"), "prior_cd": _mean(prior, "cd"), "prior_iou": _mean(prior, "iou"),
              "prior_sd": _mean(prior, "sd"), "ours_cd": _mean(ours, "cd"), "ours_iou": _mean(ours, "iou"),
              "ours_sd": _mean(ours, "sd"), "shuffled_cd": float(np.mean(shuffled)),
              "gt_violation_rate": _mean(refs, "gt_violation_rate"),
              "gt_violation_rate_by_likelihood": _mean_parts(refs, "gt_violation_rate_by_likelihood"),
              "gt_energy_per_ray": _mean_parts(refs, "gt_energy_per_ray"),
              "ours_energy_per_ray": _mean_parts(refs, "ours_energy_per_ray"),
              **{f"{row}_volume": _mean_parts(refs, f"{row}_volume") for row in ("ceiling", "prior", "ours")},
              **{f"{row}_uncertainty": _mean_parts(refs, f"{row}_uncertainty") for row in ("prior", "ours")}}
    result["cd_ratio_prior_over_shuffled"] = result["prior_cd"] / result["shuffled_cd"]
    result["ours_over_ceiling_cd"] = result["ours_cd"] / result["ceiling_cd"]
    result["ours_over_observed_cd"] = result["ours_cd"] / result["observed_cd"]
    result["ours_worse_than_prior"] = int(sum(o["cd"] > p["cd"] for o, p in zip(ours, prior)))
    result["per_object"] = [{**ref, "prior_cd": p["cd"], "prior_iou": p["iou"], "ours_cd": o["cd"], "ours_iou": o["iou"],
                             "ours_sd": o["sd"], "prior_sd": p["sd"], "shuffled_cd": s}
                            for ref, o, p, s in zip(refs, ours, prior, shuffled)]
    return result


def to_markdown(r: dict) -> str:
    """The reference rows as a Markdown table, then the likelihood's consistency with the truth."""
    head = (f"{r['objects']} objects of {r['dataset']} (base_seed {r['base_seed']}), {r['observability']} observability, "
            f"method {r['method']}, likelihood {r['likelihood']}, {r['sampler_steps']} steps"
            + (f", ensembles of {r['sampler_ensemble']} samples (prior and {r['method']} alike)"
               if r.get("sampler_ensemble", 1) > 1 else "")
            + (f"; overrides: {' '.join(r['overrides'])}" if r.get("overrides") else "") + "\n\n")
    rows = [("latent ceiling (GT encoded and decoded)", r["ceiling_cd"], r["ceiling_iou"]),
            ("observed points voxelised", r["observed_cd"], r["observed_iou"]),
            ("prior", r["prior_cd"], r["prior_iou"]), (f"{r['method']}", r["ours_cd"], r["ours_iou"])]
    table = "| row | CD x1e3 | IoU |\n|---|---|---|\n" + "".join(f"| {n} | {cd:.2f} | {iou:.3f} |\n" for n, cd, iou in rows)
    gt, ours = r["gt_energy_per_ray"], r["ours_energy_per_ray"]
    rates = ", ".join(f"{n} {v:.4f}" for n, v in r["gt_violation_rate_by_likelihood"].items())
    return (head + table + "\n"
            f"- {r['method']} / ceiling CD: {r['ours_over_ceiling_cd']:.2f}; {r['method']} / observed CD: "
            f"{r['ours_over_observed_cd']:.2f}; objects where {r['method']} is worse than the prior: "
            f"{r['ours_worse_than_prior']} of {r['objects']}\n"
            f"- rays on which the ground truth violates the likelihood: {r['gt_violation_rate']:.4f} ({rates})\n"
            f"- energy per ray, occupancy / free: ground truth {gt['occupancy']:.3f} / {gt['free']:.3f}, "
            f"{r['method']} {ours['occupancy']:.3f} / {ours['free']:.3f}\n"
            f"- occupied volume against the ground truth's (ratio; missed / extra, fractions of the truth's voxels; "
            f"CD normalises scale away and cannot see this): ceiling {_volume_text(r['ceiling_volume'])}, "
            f"prior {_volume_text(r['prior_volume'])}, "
            f"{r['method']} {_volume_text(r['ours_volume'])}\n"
            f"- uncertain voxels, occupancy probability in (0.1, 0.9) ({_uncertain_source(r)}; their share of the "
            f"truth's voxels / of the shape's wrong voxels among them / wrong among them): "
            f"prior {_uncertainty_text(r['prior_uncertainty'])}, {r['method']} {_uncertainty_text(r['ours_uncertainty'])}\n"
            f"- VAE IoU {r['vae_iou']:.3f}; prior CD / shuffled-image CD {r['cd_ratio_prior_over_shuffled']:.3f} "
            f"(shuffled CD {r['shuffled_cd']:.2f})\n")


def _volume_text(volume: dict[str, float]) -> str:
    return f"{volume['ratio']:.3f} ({volume['missed']:.3f} / {volume['extra']:.3f})"


def _uncertain_source(r: dict) -> str:
    if r.get("sampler_ensemble", 1) > 1:
        return f"where the {r['sampler_ensemble']} members disagree, and the decoder's soft band"
    return "one sample: the decoder's soft band at the surface"


def _uncertainty_text(terms: dict[str, float]) -> str:
    return f"{terms['share']:.3f} / {terms['errors_flagged']:.3f} / {terms['uncertain_wrong']:.3f}"


UNRECORDED_ROOTS = ("paths", "tracking", "hydra", "threads")
"""Override roots that cannot change a result (where files go, tracking, thread count)."""

NAMED_KEYS = ("dataset", "observability", "seed", "dataset.base_seed", "sampler", "sampler.ensemble")
"""Overrides the kept copy's name already spells out (or, ``sampler``, through the ensemble size)."""

MAX_SUFFIX = 100
"""Longer override suffixes (a dataset path) are replaced by a digest of them."""


def recorded_overrides(overrides: list[str]) -> list[str]:
    """The command-line overrides that can change a result, sorted: all but paths, tracking,
    Hydra's own and the thread count."""
    return sorted(o for o in overrides if o.lstrip("+~").split("=", 1)[0].split(".")[0] not in UNRECORDED_ROOTS)


def named_stem(cfg: DictConfig, overrides: list[str] = ()) -> str:
    """The kept copy's name: dataset and level, then the object stream and the benchmark seed
    where they are not 0, the ensemble's size where it is above 1, then every other override that
    can change a result (``__guidance.lambda_g=512``; a digest where they are long), so validation
    runs, other seeds, ensembles and other settings never overwrite the evaluation's or each other."""
    stem = f"quality_{cfg.dataset.name}_{cfg.observability.name}"
    base_seed = OmegaConf.select(cfg, "dataset.base_seed", default=0)
    if base_seed:
        stem += f"_base{base_seed}"
    stem += f"_seed{cfg.seed}" if cfg.seed else ""
    stem += f"_ensemble{cfg.sampler.ensemble}" if cfg.sampler.ensemble > 1 else ""
    rest = [o for o in recorded_overrides(list(overrides)) if o.lstrip("+~").split("=", 1)[0] not in NAMED_KEYS]
    if not rest:
        return stem
    suffix = "__".join(re.sub(r"[^A-Za-z0-9._=,+-]", "-", o) for o in rest)
    if len(suffix) > MAX_SUFFIX:
        suffix = "settings-" + hashlib.sha256("\n".join(rest).encode()).hexdigest()[:12]
    return f"{stem}__{suffix}"


def task_overrides() -> list[str]:
    """This run's command-line overrides (none outside a Hydra run)."""
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Measure and report."""
    torch.set_num_threads(cfg.threads)
    cfg.summary.prior_baseline = True
    with bad_input_exits():
        check_mesh_dataset(cfg, "pipeline.quality")
        experiment = Experiment(cfg)
    outcome = experiment.run()
    result = summarise(cfg, outcome, reference_rows(experiment), shuffled_cd(experiment))
    overrides = task_overrides()
    result["overrides"] = recorded_overrides(overrides)
    out = Path(cfg.paths.outputs) / "quality"
    md = to_markdown(result)
    kept = named_stem(cfg, overrides)
    for stem in ("quality", kept):
        write_report(out, stem, result, md)
    run = experiment.executor.runs[experiment.graph.results[BASELINE_PREFIX]]
    labels = [f"{o.object_id}   CD {row['cd']:.2f}" for o, row in zip(experiment.objects, outcome.prior_rows)]
    labelled_grid([e / "novel_views.png" for e in run.entries], labels, out / "prior_sheet")
    print(md)
    print(f"written to {out}: quality.{{json,md}} and {kept}.{{json,md}}")


if __name__ == "__main__":
    main()
