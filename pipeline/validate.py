"""Config validation that runs before any work: bad values fail with the key's name."""
from __future__ import annotations

from omegaconf import DictConfig

from stages.guidance.schedules import SCHEDULES

REDUCTIONS = ("sum", "mean", "per_ray")
TERMS = ("both", "occupancy", "free")
METHOD_INITS = ("noise", "latent")


class ConfigError(ValueError):
    """A config value that cannot be used; the message names the key."""


def _require(ok: bool, key: str, value, expectation: str) -> None:
    if not ok:
        raise ConfigError(f"{key}={value!r}: {expectation}")


def _number(cfg: DictConfig, key: str, minimum: float = 0.0, integer: bool = False) -> None:
    value = cfg
    for part in key.split("."):
        value = value[part]
    kind = int if integer else (int, float)
    _require(isinstance(value, kind) and not isinstance(value, bool), key, value,
             f"must be {'an integer' if integer else 'a number'}")
    _require(value >= minimum, key, value, f"must be >= {minimum}")


def validate(cfg: DictConfig) -> None:
    """Raise ConfigError naming the first bad key."""
    for key in ("guidance.lambda_g", "guidance.lambda_f", "guidance.lambda_v", "sampler.cfg_strength",
                "render.depth_noise", "guidance.posterior_max"):
        _number(cfg, key)
    for key, low in (("sampler.steps", 1), ("backbone.batch_size", 1), ("score.num_points", 100),
                     ("observability.num_views", 1), ("render.max_views", 1), ("render.pixel_stride", 1),
                     ("render.novel_views", 1), ("decode.upsample", 1)):
        _number(cfg, key, low, integer=True)
    _number(cfg, "sampler.rescale_t", 1e-6)
    g = cfg.guidance
    _require(g.reduction in REDUCTIONS, "guidance.reduction", g.reduction, f"must be one of {REDUCTIONS}")
    _require(g.terms in TERMS, "guidance.terms", g.terms, f"must be one of {TERMS}")
    _require(g.schedule in SCHEDULES, "guidance.schedule", g.schedule, f"must be one of {tuple(SCHEDULES)}")
    _require(0 <= g.cooldown_start <= 1, "guidance.cooldown_start", g.cooldown_start, "must be in [0, 1]")
    lo, hi = cfg.sampler.cfg_interval
    _require(0 <= lo <= hi <= 1, "sampler.cfg_interval", [lo, hi], "must be [lo, hi] with 0 <= lo <= hi <= 1")
    _require(cfg.observability.num_views <= cfg.render.max_views, "observability.num_views",
             cfg.observability.num_views, f"exceeds render.max_views={cfg.render.max_views}")
    sources = ("rendered", "files")
    _require(cfg.observations.source in sources, "observations.source", cfg.observations.source, f"must be one of {sources}")
    m = cfg.method
    _require(m.init in METHOD_INITS, "method.init", m.init, f"must be one of {METHOD_INITS}")
    if m.init == "latent":
        _number(cfg, "method.steps", 1, integer=True)
        _require(0 <= m.start_index < m.steps, "method.start_index", m.start_index, f"must be in [0, {m.steps})")
