"""`python -m pipeline.train`: retrain the embedded backbone from scratch (Hydra config `train`).

Writes the shipped weights and their provenance JSON; logs losses to MLflow.
"""
from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import json
import sys
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from pipeline import config as _config  # noqa: F401  (registers ${repo_root:})
from pipeline.config import REPO_ROOT
from pipeline.validate import ConfigError, check_number, check_range, check_switch
from stages.backbones.tiny.backbone import DEFAULT_WEIGHTS, TinyBackbone, save_weights
from stages.backbones.tiny.model import DECODER_FIELDS, TinyConfig
from stages.backbones.tiny.train import (TrainSettings, ViewSettings, build_training_set, encode_all, load_vae,
                                          settings_dict, train_flow, train_vae, training_set_path)
from stages.datasets.loaders import MIN_MESH_RESOLUTION
from stages.rendering.cameras import CUBE_HALF_DIAGONAL

MIN_INTEGERS = (("threads", 1), ("train.seed", 0), ("train.n_objects", 1), ("train.views_per_object", 1),
                ("train.mesh_resolution", MIN_MESH_RESOLUTION), ("train.workers", 1), ("train.vae_steps", 1),
                ("train.vae_batch", 1), ("train.flow_steps", 1), ("train.flow_batch", 1), ("train.decoder_steps", 1),
                ("views.size", 1))
POSITIVE = ("train.vae_lr", "train.flow_lr", "train.vae_max_minutes", "train.flow_max_minutes", "views.focal")


def _value(cfg: DictConfig, key: str):
    return OmegaConf.select(cfg, key)


def check_training_config(cfg: DictConfig) -> tuple[TrainSettings, ViewSettings, TinyConfig]:
    """The run's settings, or ConfigError / ValueError naming the first bad key, before any data is
    rendered: counts and steps of at least one, positive rates and time caps, probabilities in
    [0, 1], an EMA decay in [0, 1), cameras outside the cube, views the model's image size
    divides, weights files that exist (one kind of reuse at a time), sizes the model can build."""
    check_switch("tracking.enabled", cfg.tracking.enabled)
    for key, low in MIN_INTEGERS:
        check_number(key, _value(cfg, key), low, integer=True)
    for key in POSITIVE:
        check_number(key, _value(cfg, key), positive=True)
    check_number("train.kl_weight", cfg.train.kl_weight)
    for key in ("train.cond_dropout", "train.pointmap_prob"):
        check_range(key, _value(cfg, key), 0.0, 1.0)
    check_range("train.ema_decay", cfg.train.ema_decay, 0.0, 1.0, high_open=True)
    if not cfg.views.distance > CUBE_HALF_DIAGONAL:
        raise ConfigError(f"views.distance={cfg.views.distance!r}: must exceed {CUBE_HALF_DIAGONAL:.3f} (half the "
                          "cube's diagonal), or cameras lie inside the object's cube")
    check_range("views.elevation_min", cfg.views.elevation_min, -90.0, cfg.views.elevation_max)
    check_range("views.elevation_max", cfg.views.elevation_max, cfg.views.elevation_min, 90.0)
    _weights_sources(cfg.train)
    _output_file(cfg.output)
    model = TinyConfig(**OmegaConf.to_container(cfg.model, resolve=True))
    if cfg.views.size % model.image:
        raise ConfigError(f"views.size={cfg.views.size}: must be a multiple of model.image={model.image} "
                          "(views are average-pooled to it)")
    return (TrainSettings(**OmegaConf.to_container(cfg.train, resolve=True)),
            ViewSettings(**OmegaConf.to_container(cfg.views, resolve=True)), model)


def _weights_sources(train: DictConfig) -> None:
    """``vae_from`` and ``decoder_refit_from`` name existing weights files, and not both at once."""
    if train.vae_from and train.decoder_refit_from:
        raise ConfigError("train.vae_from and train.decoder_refit_from: give one (reuse a VAE and train the flow, "
                          "or keep encoder and flow and train a decoder)")
    for key in ("vae_from", "decoder_refit_from"):
        path = train[key]
        if path and not Path(path).is_file():
            raise ConfigError(f"train.{key}={path}: no such weights file")


def _output_file(output: object) -> None:
    """``output`` names a weights file to write: a path that is not a folder. It defaults to the
    run's outputs, so an experiment with the training never replaces the shipped weights, which
    only ``output=<the shipped file>`` does."""
    if not isinstance(output, str) or not output.strip():
        raise ConfigError(f"output={output!r}: give the weights file to write, e.g. "
                          f"output=outputs/train/tiny.safetensors (output={DEFAULT_WEIGHTS.relative_to(REPO_ROOT)} "
                          "replaces the shipped weights)")
    if Path(output).is_dir():
        raise ConfigError(f"output={output}: is a folder; give the weights file to write (<folder>/tiny.safetensors)")


def _logger(cfg: DictConfig):
    if not cfg.tracking.enabled:
        return lambda metrics, step: None, None
    from pipeline.tracking import JobRun, resolve_tracking_uri

    run = JobRun(resolve_tracking_uri(cfg.tracking.uri, cfg.paths.outputs), "train_tiny", f"train_seed{cfg.train.seed}",
                 params=OmegaConf.to_container(cfg.train, resolve=True), tags={"obsguide.kind": "train"}, parent_run_id=None)
    return run.log_metrics, run


@hydra.main(config_path="../conf", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Build the training set, train VAE then flow (or only a new decoder), save weights + provenance."""
    try:
        settings, views, model = check_training_config(cfg)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    torch.set_num_threads(cfg.threads)
    start = time.time()
    log, run = _logger(cfg)
    ctx = run if run is not None else _Null()
    with ctx:
        data_path = training_set_path(Path(cfg.paths.outputs) / "train_data", settings, model, views)
        data = build_training_set(settings, model, views, data_path)
        grids = np.unpackbits(data["occ"], axis=1)[:, : model.grid ** 3]
        occ = torch.from_numpy(grids).view(-1, model.grid, model.grid, model.grid).bool()
        if settings.decoder_refit_from:
            model, vae, flow, mean, std, losses, base = _refit_decoder(settings, model, occ, log)
        else:
            model, vae, flow, mean, std, losses = _train_vae_and_flow(settings, model, occ, data, log)
            base = {}
        out = Path(cfg.output)
        provenance = settings_dict(settings, model, views) | base | {
            "final_losses": losses, "minutes": (time.time() - start) / 60,
            "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "torch": torch.__version__, "threads": cfg.threads,
            "note": "trained on the synthetic training split only (seeds disjoint from the 30 evaluation objects)"}
        save_weights(out, vae, flow, mean, std, provenance)
        if run is not None:
            log(losses, 0)
            run.log_artifact(str(out.with_suffix(".json")))
        print(f"saved {out} ({out.stat().st_size / 1e6:.1f} MB) after {provenance['minutes']:.1f} min; "
              f"run with it: python -m pipeline backbone.weights={out}")


def _train_vae_and_flow(settings: TrainSettings, model: TinyConfig, occ: torch.Tensor, data: dict, log):
    """The VAE (trained, or reused with ``vae_from``), then the flow on its normalised means."""
    if settings.vae_from:
        vae, model = load_vae(settings.vae_from, model)
        vae_losses = json.loads(Path(settings.vae_from).with_suffix(".json").read_text())["final_losses"]
        vae_losses = {k: v for k, v in vae_losses.items() if k.startswith("vae")}
    else:
        vae, vae_losses = train_vae(occ, settings, model, log, time.time() + settings.vae_max_minutes * 60)
    latents = encode_all(vae, occ)
    mean, std = latents.mean(dim=(0, 1)), latents.std(dim=(0, 1)).clamp_min(1e-3)
    flow, flow_losses = train_flow((latents - mean) / std, data, settings, model, log,
                                   time.time() + settings.flow_max_minutes * 60)
    return model, vae, flow, mean, std, vae_losses | flow_losses


def _refit_decoder(settings: TrainSettings, model: TinyConfig, occ: torch.Tensor, log):
    """A new decoder (the configured decoder sizes) for the encoder, flow and latent statistics
    of an existing weights file, which are kept bit for bit; provenance records that file."""
    path = Path(settings.decoder_refit_from)
    base = TinyBackbone.load(path)
    model = dataclasses.replace(base.cfg, **{k: getattr(model, k) for k in DECODER_FIELDS})
    vae, losses = train_vae(occ, settings, model, log, time.time() + settings.vae_max_minutes * 60,
                            frozen_encoder=base.vae.encoder)
    base_provenance = json.loads(path.with_suffix(".json").read_text())
    flow_losses = {k: v for k, v in base_provenance.get("final_losses", {}).items() if k.startswith("flow")}
    record = {"decoder_refit_of": {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                                   "provenance": base_provenance}}
    return model, vae, base.flow, base.mean, base.std, losses | flow_losses, record


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


if __name__ == "__main__":
    main()
