"""Config validation that runs before any work: a bad value fails with its key's name.

What the components accept is checked by building them (a method, a schedule, a likelihood
refuses its own bad fields); the rest are the run's plain knobs.
"""
from __future__ import annotations

import math
import sys
from contextlib import contextmanager
from typing import Any, Iterator

from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf

from stages.backbones.base import time_grid
from stages.datasets.captures import is_capture_dataset
from stages.guidance.lattice_kernel import ENERGY_KERNELS, KernelUnavailable, use_kernel
from stages.guidance.likelihoods import LIKELIHOOD_MEMBERS
from stages.guidance.ray_likelihood import REDUCTIONS, TERMS
from stages.methods.ours import guidance_settings
from stages.metrics.chamfer import CHAMFER_REDUCTIONS
from stages.metrics.perceptual import BACKBONE_WEIGHT_FILES, STLPIPS_NETS
from stages.rendering.cameras import CUBE_HALF_DIAGONAL

OBSERVATION_SOURCES = ("rendered", "files")
OBSERVATION_FRAMES = ("canonical", "mesh")
MIN_INTEGERS = (("sampler.steps", 1), ("backbone.batch_size", 1), ("score.num_points", 100),
                ("observability.num_views", 1), ("render.max_views", 1), ("render.pixel_stride", 1),
                ("render.novel_views", 1), ("decode.upsample", 1), ("seed", 0), ("threads", 1),
                ("guidance.fill_enclosure", 0), ("guidance.fill_min_views", 1),
                ("backbone.energy_chunk", 0), ("sampler.checkpoints", 0), ("sampler.ensemble", 1),
                ("render.size", 1), ("render.ring_views", 0), ("render.random_views", 0),
                ("score.icp.rotation_starts", 1), ("score.icp.iterations", 0), ("score.icp.coarse_points", 3),
                ("score.icp.refine_points", 3), ("guidance.inner_steps", 1), ("guidance.final_steps", 0))
NON_NEGATIVE = ("guidance.lambda_g", "guidance.lambda_f", "guidance.lambda_v", "guidance.final_lr", "sampler.cfg_strength",
                "render.depth_noise", "guidance.posterior_max", "guidance.fill_hidden", "perceptual_reference_mb")

BOOLEANS = ("guidance.through_network", "guidance.fill_closed", "guidance.normalize_grad", "guidance.background_rays",
            "guidance.likelihoods.voxel.background", "guidance.likelihoods.subvoxel.background",
            "score.chamfer.squared", "score.chamfer.sd_squared", "score.figures", "summary.prior_baseline",
            "tracking.enabled", "tracking.log_meshes", "backbone.tiny_test_model")
"""Switches: a value other than true or false (`through_network=flase`, `figures=off`) is a
non-empty string, which Python reads as true; keys a config does not have are skipped."""


class ConfigError(ValueError):
    """A config value that cannot be used; the message names the key."""


def _require(ok: bool, key: str, value: Any, expectation: str) -> None:
    if not ok:
        raise ConfigError(f"{key}={value!r}: {expectation}")


def _value(cfg: DictConfig, key: str) -> Any:
    value = cfg
    for part in key.split("."):
        value = value[part]
    return value


def _number(cfg: DictConfig, key: str, minimum: float = 0.0, integer: bool = False) -> None:
    check_number(key, _value(cfg, key), minimum, integer)


def check_mesh_dataset(cfg: DictConfig, entry: str) -> None:
    """Refuse, before any work, an entry point that compares against each object's ground-truth
    mesh when the dataset is a folder of captures (which has none: it failed after the whole run)."""
    if is_capture_dataset(cfg):
        raise ConfigError(f"dataset={cfg.dataset.name}: python -m {entry} compares each shape with its object's "
                          "ground-truth mesh, and captures have none; a capture's reconstruction is measured against "
                          "its own depth (report.json of python -m pipeline.reconstruct, or python -m pipeline "
                          "dataset=captures), and simulated captures against their meshes by python -m "
                          "pipeline.capture_bench")


def one_line(exc: BaseException) -> str:
    """An exception's message and notes on one line."""
    return "; ".join(part.strip() for part in [str(exc), *getattr(exc, "__notes__", [])] if part.strip())


@contextmanager
def bad_input_exits() -> Iterator[None]:
    """Around an entry point's checks before any work: a refused input (ValueError,
    FileNotFoundError) ends the process with one `error:` line on stderr and exit code 2, as
    `python -m pipeline.reconstruct` reports it, instead of Hydra's trace."""
    try:
        yield
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        raise SystemExit(2) from None


def check_number(key: str, value: Any, minimum: float = 0.0, integer: bool = False, positive: bool = False) -> None:
    """Raise ConfigError naming ``key`` unless ``value`` is a number (an integer when asked, never
    a bool) of at least ``minimum`` (above 0 when ``positive``: a rate, a focal length); for the
    entry points' own settings as for the run's."""
    kind = int if integer else (int, float)
    _require(isinstance(value, kind) and not isinstance(value, bool), key, value,
             f"must be {'an integer' if integer else 'a number'}")
    _require(value >= minimum, key, value, f"must be >= {minimum}")
    _require(not positive or value > 0, key, value, "must be > 0")


def check_switch(key: str, value: Any) -> None:
    """Raise ConfigError naming ``key`` unless ``value`` is true or false: a typo (``flase``,
    ``off``) is a non-empty string, which Python reads as true; for the entry points' own
    switches as for the run's (BOOLEANS)."""
    _require(isinstance(value, bool), key, value, "must be true or false")


def check_range(key: str, value: Any, low: float, high: float, high_open: bool = False) -> None:
    """Raise ConfigError naming ``key`` unless ``value`` is a number in [low, high] (in [low,
    high) when ``high_open``): a probability, a decay, an angle."""
    check_number(key, value, low)
    _require(value < high if high_open else value <= high, key, value,
             f"must be in [{low}, {high}{')' if high_open else ']'}")


def finite_floats(node: Any, prefix: str = "") -> None:
    """Refuse inf and NaN anywhere in the config (no knob of this project means anything then)."""
    if isinstance(node, (DictConfig, ListConfig)):
        node = OmegaConf.to_container(node, resolve=True, throw_on_missing=False)
    if isinstance(node, dict):
        for key, value in node.items():
            finite_floats(value, f"{prefix}{key}.")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            finite_floats(value, f"{prefix}{i}.")
    elif isinstance(node, float) and not math.isfinite(node):
        raise ConfigError(f"{prefix[:-1]}={node!r}: must be a finite number")


def component(cfg: DictConfig, key: str) -> Any:
    """Build the component configured at ``key`` (``_target_``), its own checks naming the key
    (a message that already starts with it, e.g. ``dataset.up=...``, is not prefixed again)."""
    try:
        return instantiate(_value(cfg, key))
    except InstantiationException as exc:
        message = str(exc.__cause__ or exc)
        raise ConfigError(message if message.startswith(f"{key}.") else f"{key}: {message}") from exc


def _named(cfg: DictConfig, choice: str, table: str) -> Any:
    """The component a name key picks from its table (e.g. guidance.schedule in guidance.schedules)."""
    name, options = _value(cfg, choice), _value(cfg, table)
    _require(name in options, choice, name, f"must be one of {tuple(options)}")
    return component(cfg, f"{table}.{name}")


def _schedule(cfg: DictConfig) -> None:
    """The chosen schedule gives a finite multiplier >= 0 at every time the sampler steps through:
    one's own schedule returning a negative weight would push the samples away from the
    observations, a NaN would fall back to the unguided velocity at every step, both silently."""
    schedule = _named(cfg, "guidance.schedule", "guidance.schedules")
    key = f"guidance.schedules.{cfg.guidance.schedule}"
    for t in time_grid(cfg.sampler.steps, cfg.sampler.rescale_t)[:-1].tolist():
        try:
            value = float(schedule(t))
        except Exception as exc:  # one's own component may fail in any way; name it and the time
            raise ConfigError(f"{key}: calling it at t={t:.4g} raised {type(exc).__name__}: {exc}") from exc
        _require(math.isfinite(value) and value >= 0, f"{key}(t={t:.4g})", value,
                 "a schedule must give a finite multiplier >= 0 of guidance.lambda_g at every step")


def _likelihood(cfg: DictConfig) -> None:
    """The chosen likelihood has what guidance and the scoring call (one's own class missing one
    failed after the renders, in the observations stage or at the end of pipeline.quality)."""
    likelihood = _named(cfg, "guidance.likelihood", "guidance.likelihoods")
    missing = [name for name in LIKELIHOOD_MEMBERS if not hasattr(likelihood, name)]
    key = f"guidance.likelihoods.{cfg.guidance.likelihood}"
    _require(not missing, key, type(likelihood).__name__,
             f"has no {', '.join(missing)}: a likelihood needs {', '.join(LIKELIHOOD_MEMBERS)} "
             "(stages.guidance.likelihoods.Likelihood)")


def validate(cfg: DictConfig) -> None:
    """Raise ConfigError naming the first bad key."""
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ConfigError(f"{missing[0]} is required (its default is ???): give it on the command line, "
                          f"e.g. {missing[0]}=/path/to/data")
    finite_floats(cfg)
    for key in BOOLEANS:
        check_switch(key, OmegaConf.select(cfg, key, default=False))
    for key in NON_NEGATIVE:
        _number(cfg, key)
    for key, low in MIN_INTEGERS:
        _number(cfg, key, low, integer=True)
    _number(cfg, "sampler.rescale_t", 1e-6)
    if cfg.dataset.num_objects is not None:
        _number(cfg, "dataset.num_objects", 1, integer=True)
    g = cfg.guidance
    _require(g.reduction in REDUCTIONS, "guidance.reduction", g.reduction, f"must be one of {REDUCTIONS}")
    _require(g.terms in TERMS, "guidance.terms", g.terms, f"must be one of {TERMS}")
    _require(g.fill_enclosure <= 6, "guidance.fill_enclosure", g.fill_enclosure, "counts axis directions: 0 to 6")
    _require(0 <= g.cooldown_start <= 1, "guidance.cooldown_start", g.cooldown_start, "must be in [0, 1]")
    _schedule(cfg)
    _likelihood(cfg)
    _guidance_settings(g)
    lo, hi = cfg.sampler.cfg_interval
    _require(0 <= lo <= hi <= 1, "sampler.cfg_interval", [lo, hi], "must be [lo, hi] with 0 <= lo <= hi <= 1")
    _require(cfg.observability.num_views <= cfg.render.max_views, "observability.num_views",
             cfg.observability.num_views, f"exceeds render.max_views={cfg.render.max_views}")
    _render(cfg.render)
    _score(cfg.score)
    _require(cfg.score.icp.max_correspondence > 0, "score.icp.max_correspondence", cfg.score.icp.max_correspondence,
             "must be a positive distance")
    experiment = cfg.tracking.experiment
    _require(not cfg.tracking.enabled or (isinstance(experiment, str) and experiment.strip() != ""), "tracking.experiment",
             experiment, "must be a non-empty MLflow experiment name")
    _require(cfg.observations.source in OBSERVATION_SOURCES, "observations.source", cfg.observations.source,
             f"must be one of {OBSERVATION_SOURCES}")
    if cfg.observations.source == "files":
        _require(cfg.observations.get("frame") in OBSERVATION_FRAMES, "observations.frame", cfg.observations.get("frame"),
                 f"must be one of {OBSERVATION_FRAMES}")
        _require(not is_capture_dataset(cfg), "observations.source", "files",
                 f"dataset={cfg.dataset.name} takes its rays from each capture's own depth, in a frame it estimates; "
                 "the files would replace them (leave observations at its default)")
    component(cfg, "dataset")
    component(cfg, "method")
    component(cfg, "backbone")
    _energy_kernel(cfg.backbone.energy_kernel, cfg.backbone.device)


def _guidance_settings(g: DictConfig) -> None:
    """The guided velocity's own rules (inner steps only without the network's Jacobian)."""
    try:
        guidance_settings(g)
    except ValueError as exc:
        raise ConfigError(f"guidance.{exc}") from exc


def _render(r: DictConfig) -> None:
    """The simulated cameras: a positive focal length, outside the object's cube, enough candidate
    views for the most views an object is rendered from, elevations and angles that exist."""
    for key in ("focal", "distance"):
        check_number(f"render.{key}", r[key], positive=True)
    _require(r.distance > CUBE_HALF_DIAGONAL, "render.distance", r.distance,
             f"must exceed {CUBE_HALF_DIAGONAL:.3f} (half the cube's diagonal), or cameras lie inside the object's cube")
    _require(r.ring_views + r.random_views >= r.max_views, "render.max_views", r.max_views,
             f"exceeds the render.ring_views + render.random_views = {r.ring_views + r.random_views} candidate views")
    for key in ("ring_elevation", "elevation_min", "elevation_max"):
        _require(-90 <= r[key] <= 90, f"render.{key}", r[key], "must be an elevation in [-90, 90] degrees")
    _require(r.elevation_min <= r.elevation_max, "render.elevation_min", r.elevation_min,
             f"exceeds render.elevation_max={r.elevation_max}")
    _require(0 <= r.novel_min_angle < 180, "render.novel_min_angle", r.novel_min_angle, "must be in [0, 180) degrees")


def _score(s: DictConfig) -> None:
    """Scoring's choices, which the score stage would otherwise refuse only after the sampling."""
    c = s.chamfer
    _require(c.reduction in CHAMFER_REDUCTIONS, "score.chamfer.reduction", c.reduction,
             f"must be one of {CHAMFER_REDUCTIONS}")
    _require(isinstance(c.fscore_thresholds, ListConfig), "score.chamfer.fscore_thresholds", c.fscore_thresholds,
             "must be a list of distances, e.g. [0.01, 0.05]")
    for threshold in c.fscore_thresholds:
        check_number("score.chamfer.fscore_thresholds", threshold, positive=True)
    lpips_nets = tuple(sorted(BACKBONE_WEIGHT_FILES))
    _require(s.perceptual.net in lpips_nets, "score.perceptual.net", s.perceptual.net, f"must be one of {lpips_nets}")
    _require(s.perceptual.fallback_net in STLPIPS_NETS, "score.perceptual.fallback_net", s.perceptual.fallback_net,
             f"must be one of {STLPIPS_NETS} (ST-LPIPS ships weights for these)")


def _energy_kernel(choice: str, device: str) -> None:
    """Refuse an unknown ``backbone.energy_kernel``, and ``compiled`` where the kernel cannot run."""
    _require(choice in ENERGY_KERNELS, "backbone.energy_kernel", choice, f"must be one of {ENERGY_KERNELS}")
    try:
        use_kernel(choice, device)
    except KernelUnavailable as exc:
        raise ConfigError(f"backbone.energy_kernel=compiled: {exc} (use auto or torch)") from exc
