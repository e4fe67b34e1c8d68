"""Runs the stages an experiment needs, per object: a cache hit is reused, a miss computed
(batched over objects for the sampling stages) and written atomically."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import trimesh
from omegaconf import DictConfig, OmegaConf, open_dict
from tqdm import tqdm

from pipeline.cache import Cache, stage_key, sweep_stale_tmp
from pipeline.stage import Stage
from stages import align_score, decode, guided_sample, render_observations, sample_prior
from stages.backbones.registry import load_backbone, weights_fingerprint
from stages.datasets.loaders import ObjectSpec, load_dataset
from stages.datasets.meshing import load_mesh
from stages.methods.run import ObjectInputs, object_noise, sample
from stages.observations import files_digest, from_views, load_user_observation, observation_file

PRIOR_METHOD = {"name": "prior", "guided": False, "pointmap": False, "multiview": False, "init": "noise"}


@dataclass
class Outcome:
    """What an experiment produced: per-object metrics of the method (and the prior), stage keys."""

    rows: list[dict]
    prior_rows: list[dict]
    keys: dict[str, str]
    entries: dict[str, list[Path]] = field(default_factory=dict)
    computed: dict[str, int] = field(default_factory=dict)


class Runner:
    """One experiment (one Hydra job)."""

    def __init__(self, cfg: DictConfig, progress: bool = True):
        self.cfg, self.progress = cfg, progress
        self.cache = Cache(cfg.paths.cache)
        sweep_stale_tmp(cfg.paths.cache)
        d = cfg.dataset
        self.objects: list[ObjectSpec] = load_dataset(d.name, d.root, d.num_objects, d.base_seed, d.mesh_resolution,
                                                      d.extent, list(d.objects) if d.objects else None)
        self._backbone = None
        self.computed: dict[str, int] = {}
        with open_dict(cfg):
            cfg.backbone.fingerprint = weights_fingerprint(cfg.backbone)
        self.observation_files = self._observation_files()

    def _observation_files(self) -> dict[str, Path]:
        """With observations=files: every object's file, found (and hashed into the config,
        for the cache key) before any work; empty for rendered observations."""
        obs = self.cfg.observations
        if obs.source != "files":
            return {}
        files = {o.object_id: observation_file(obs.root, o.object_id) for o in self.objects}
        with open_dict(self.cfg):
            self.cfg.observations.content_sha256 = files_digest([files[o.object_id] for o in self.objects])
        return files

    @property
    def backbone(self):
        """Loaded on first use: a fully cached run never loads a model."""
        if self._backbone is None:
            self._backbone = load_backbone(self.cfg.backbone)
        return self._backbone

    def _ensure(self, stage: Stage, key: str, compute: Callable[[list[ObjectSpec]], None], batch: int = 1) -> list[Path]:
        """Compute the missing entries of ``stage`` in batches; return every object's entry dir."""
        missing = set(self.cache.missing(stage, key, [o.entry for o in self.objects]))
        todo = [o for o in self.objects if o.entry in missing]
        self.computed[stage.name] = self.computed.get(stage.name, 0) + len(todo)
        for i in range(0, len(todo), batch):
            compute(todo[i:i + batch])
        return [self.cache.entry_dir(stage.name, key, o.entry) for o in self.objects]

    def render(self) -> tuple[str, list[Path]]:
        """Stage 1 for every object."""
        stage = render_observations.STAGE
        key = stage_key(stage, self.cfg, {})

        def compute(specs: list[ObjectSpec]) -> None:
            for spec in tqdm(specs, desc="render observations", disable=not self.progress, leave=False):
                with self.cache.writer(stage, key, spec.entry) as tmp:
                    render_observations.run(self.cfg, spec, tmp)

        return key, self._ensure(stage, key, compute)

    def _inputs(self, render_entries: dict[str, Path], specs: list[ObjectSpec], multiview: bool) -> list[ObjectInputs]:
        level = self.cfg.observability.name
        r = self.cfg.render
        out = []
        for spec in specs:
            data = render_observations.load(render_entries[spec.entry])
            idx = data["levels"][level] if level in data["levels"] else list(range(self.cfg.observability.num_views))
            idx = idx[: self.cfg.observability.num_views]
            seed = _object_seed(self.cfg.seed, spec.object_id)
            if self.observation_files:
                rays = load_user_observation(self.observation_files[spec.object_id])
            else:
                rays = from_views(data["depth"], data["cameras"], idx, r.depth_noise, r.pixel_stride, seed,
                                  background=bool(self.cfg.guidance.background_rays))
            views = idx if multiview else idx[:1]
            out.append(ObjectInputs(rgb=data["rgb"][views], mask=data["mask"][views], depth=data["depth"][views],
                                    cameras=[data["cameras"][i] for i in views], rays=rays,
                                    noise=object_noise(self.backbone, seed)))
        return out

    def _sample(self, stage: Stage, key: str, method: DictConfig, render_entries: dict[str, Path]) -> list[Path]:
        def compute(specs: list[ObjectSpec]) -> None:
            inputs = self._inputs(render_entries, specs, method.multiview)
            latents, traces = sample(self.backbone, method, self.cfg.sampler, self.cfg.guidance, inputs,
                                     self.cfg.backbone.attention_layer, self.progress)
            for spec, inp, latent, trace in zip(specs, inputs, latents, traces):
                with self.cache.writer(stage, key, spec.entry) as tmp:
                    np.save(tmp / "latent.npy", latent.numpy())
                    (tmp / "trace.json").write_text(json.dumps(trace))
                    (tmp / "views_used.json").write_text(json.dumps(len(inp.cameras)))

        return self._ensure(stage, key, compute, self.cfg.backbone.batch_size)

    def _decode(self, sample_key: str, render_key: str, sample_entries: list[Path], render_entries: dict[str, Path]) -> tuple[str, list[Path]]:
        stage = decode.STAGE
        key = stage_key(stage, self.cfg, {"sample": sample_key, "render_observations": render_key})
        by_entry = {o.entry: e for o, e in zip(self.objects, sample_entries)}

        def compute(specs: list[ObjectSpec]) -> None:
            latents = torch.from_numpy(np.stack([np.load(by_entry[s.entry] / "latent.npy") for s in specs]))
            with torch.no_grad():
                logits = self.backbone.decode_logits(latents.to(self.backbone.device)).cpu().numpy()
            for spec, lg in zip(specs, logits):
                n_views = json.loads((by_entry[spec.entry] / "views_used.json").read_text())
                data = render_observations.load(render_entries[spec.entry])
                idx = data["levels"][self.cfg.observability.name][:n_views]
                with self.cache.writer(stage, key, spec.entry) as tmp:
                    decode.write_entry(tmp, lg, self.cfg.decode.threshold, self.cfg.decode.upsample,
                                       [data["rgb"][i] for i in idx], [data["cameras"][i] for i in idx])

        return key, self._ensure(stage, key, compute, self.cfg.backbone.batch_size)

    def _score(self, decode_key: str, render_key: str, decode_entries: list[Path], render_entries: dict[str, Path]) -> tuple[str, list[dict]]:
        stage = align_score.STAGE
        key = stage_key(stage, self.cfg, {"decode": decode_key, "render_observations": render_key})
        by_entry = {o.entry: e for o, e in zip(self.objects, decode_entries)}
        perceptual = _perceptual(self.cfg.score.perceptual.net, self.cfg.score.perceptual.fallback_net)
        level = self.cfg.observability.name

        def compute(specs: list[ObjectSpec]) -> None:
            for spec in tqdm(specs, desc="align + score", disable=not self.progress, leave=False):
                d = by_entry[spec.entry]
                data = render_observations.load(render_entries[spec.entry])
                with self.cache.writer(stage, key, spec.entry) as tmp:
                    align_score.run(self.cfg, decode.load_mesh(d), np.load(d / "logits.npy"), load_mesh(data["gt_path"]),
                                    data["novel"][level], perceptual, tmp, gt_views=data["novel_gt"][level])

        entries = self._ensure(stage, key, compute)
        rows = [{"object": o.object_id, **json.loads((e / "metrics.json").read_text())} for o, e in zip(self.objects, entries)]
        return key, rows

    def run(self) -> Outcome:
        """Render, sample (prior and method), decode and score every object."""
        cfg = self.cfg
        render_key, render_list = self.render()
        render_entries = {o.entry: e for o, e in zip(self.objects, render_list)}
        keys = {"render_observations": render_key}
        prior_key = stage_key(sample_prior.STAGE, cfg, {"render_observations": render_key})
        prior_method = OmegaConf.create(PRIOR_METHOD)
        need_prior = cfg.method.name == "prior" or cfg.summary.prior_baseline
        prior_rows: list[dict] = []
        if need_prior:
            prior_entries = self._sample(sample_prior.STAGE, prior_key, prior_method, render_entries)
            keys["sample_prior"] = prior_key
            pdk, pde = self._decode(prior_key, render_key, prior_entries, render_entries)
            psk, prior_rows = self._score(pdk, render_key, pde, render_entries)
            keys["decode_prior"], keys["align_score_prior"] = pdk, psk
        if cfg.method.name == "prior":
            return Outcome(prior_rows, prior_rows, keys, computed=self.computed)
        stage = guided_sample.stage_for(cfg)
        method_key = stage_key(stage, cfg, {"render_observations": render_key})
        keys["guided_sample"] = method_key
        entries = self._sample(stage, method_key, cfg.method, render_entries)
        dk, de = self._decode(method_key, render_key, entries, render_entries)
        sk, rows = self._score(dk, render_key, de, render_entries)
        keys["decode"], keys["align_score"] = dk, sk
        return Outcome(rows, prior_rows, keys, computed=self.computed)


def _object_seed(seed: int, object_id: str) -> int:
    digest = hashlib.sha256(f"{seed}:{object_id}:noise".encode()).digest()
    return int.from_bytes(digest[:4], "little")


_PERCEPTUAL: dict[str, object] = {}


def _perceptual(net: str, fallback_net: str):
    """One perceptual-metric instance per process (networks are built once)."""
    from stages.metrics.perceptual import PerceptualMetric

    key = f"{net}/{fallback_net}"
    if key not in _PERCEPTUAL:
        _PERCEPTUAL[key] = PerceptualMetric(net=net, fallback_net=fallback_net)
    return _PERCEPTUAL[key]
