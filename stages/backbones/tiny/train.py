"""Training the embedded backbone from scratch on the benchmark's training split.

Three steps, each reproducible from a seed: build the training set (procedural objects
that never overlap the 30 evaluation objects, their 32^3 occupancy and conditioning views
rendered exactly like evaluation views), train the VAE, then train the flow model on the
VAE's normalised posterior means.
"""
from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import time
from dataclasses import dataclass, asdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from stages.backbones.tiny.model import DECODER_FIELDS, VAE, FlowDiT, TinyConfig

LogFn = Callable[[dict, int], None]


@dataclass
class ViewSettings:
    """How conditioning views are rendered (shared with the evaluation views)."""

    size: int = 256
    focal: float = 280.0
    distance: float = 1.6
    elevation_min: float = 5.0
    elevation_max: float = 60.0


@dataclass
class TrainSettings:
    """Knobs of one training run (recorded in the provenance JSON)."""

    seed: int = 0
    n_objects: int = 2400
    views_per_object: int = 3
    mesh_resolution: int = 48
    workers: int = 2
    vae_steps: int = 700
    vae_batch: int = 32
    vae_lr: float = 1e-3
    kl_weight: float = 1e-4
    flow_steps: int = 3600
    flow_batch: int = 48
    flow_lr: float = 1e-3
    cond_dropout: float = 0.1
    pointmap_prob: float = 0.5
    ema_decay: float = 0.998
    vae_from: str | None = None
    decoder_refit_from: str | None = None
    decoder_steps: int = 2400
    vae_max_minutes: float = 20.0
    flow_max_minutes: float = 55.0


def _render_training_object(args: tuple) -> dict:
    from stages.datasets.meshing import occupancy_grid
    from stages.datasets.synthetic import synthetic_object
    from stages.rendering.cameras import orbit_camera
    from stages.rendering.render import render_mesh
    from stages.rendering.views import downsample_view

    index, views, grid, image, mesh_res, vs = args
    rng = np.random.default_rng(10_000_019 + index)
    _, mesh = synthetic_object("train", index, resolution=mesh_res)
    out = {"occ": np.packbits(occupancy_grid(mesh, grid, seed=index)), "rgb": [], "mask": [], "pointmap": [], "K": [], "w2c": []}
    for _ in range(views):
        cam = orbit_camera(rng.uniform(0, 360), rng.uniform(vs.elevation_min, vs.elevation_max), vs.distance,
                           vs.size, vs.size, vs.focal)
        r = render_mesh(mesh, cam)
        rgb, mask, pm, small = downsample_view(r.rgb, r.mask, r.depth, cam, image)
        out["rgb"].append((rgb * 255).round().astype(np.uint8))
        out["mask"].append((mask * 255).round().astype(np.uint8))
        out["pointmap"].append(pm.astype(np.float16))
        out["K"].append(small.K.astype(np.float32))
        out["w2c"].append(small.world_to_cam.astype(np.float32))
    return out


DATA_VERSION = 2  # bump when the rendering of training views changes (2: outward-facing meshes)


def load_vae(path: str | Path, cfg: TinyConfig) -> tuple[VAE, TinyConfig]:
    """A VAE from an earlier weights file (to retrain only the flow), and ``cfg`` with that
    file's decoder sizes (the VAE keeps the decoder it was trained with)."""
    import dataclasses

    from safetensors.torch import load_file

    from stages.backbones.tiny.backbone import weights_config

    stored = weights_config(path)
    cfg = dataclasses.replace(cfg, **{k: getattr(stored, k) for k in DECODER_FIELDS})
    vae = VAE(cfg)
    vae.load_state_dict({k[4:]: v for k, v in load_file(str(path)).items() if k.startswith("vae.")})
    return vae.eval(), cfg


def training_set_path(folder: Path, settings: TrainSettings, cfg: TinyConfig, views: ViewSettings) -> Path:
    """Where the training set of these settings is kept under ``folder``: named by everything
    its arrays depend on (the objects, views per object, mesh resolution, the occupancy grid and
    image sizes, every view setting, DATA_VERSION), so another grid or camera never reuses it."""
    content = {"n_objects": settings.n_objects, "views_per_object": settings.views_per_object,
               "mesh_resolution": settings.mesh_resolution, "grid": cfg.grid, "image": cfg.image,
               "views": asdict(views), "data_version": DATA_VERSION}
    digest = hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:12]
    return folder / (f"train_n{settings.n_objects}_v{settings.views_per_object}_m{settings.mesh_resolution}"
                     f"_g{cfg.grid}_{digest}_d{DATA_VERSION}.npz")


def build_training_set(settings: TrainSettings, cfg: TinyConfig, views: ViewSettings, path: Path) -> dict:
    """Render (or load from ``path``) the training split as stacked arrays."""
    if path.exists():
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    jobs = [(i, settings.views_per_object, cfg.grid, cfg.image, settings.mesh_resolution, views)
            for i in range(settings.n_objects)]
    ctx = mp.get_context("fork")
    with ctx.Pool(settings.workers) as pool:
        items = list(tqdm(pool.imap(_render_training_object, jobs, chunksize=8), total=len(jobs), desc="training set"))
    data = {"occ": np.stack([it["occ"] for it in items])}
    for key in ("rgb", "mask", "pointmap", "K", "w2c"):
        data[key] = np.stack([np.stack(it[key]) for it in items])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **data)
    tmp.replace(path)
    return data


def _augment(occ: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Random flips of x and y and an x/y swap: symmetries of a z-up object frame."""
    if torch.rand(1, generator=gen) < 0.5:
        occ = occ.flip(1)
    if torch.rand(1, generator=gen) < 0.5:
        occ = occ.flip(2)
    if torch.rand(1, generator=gen) < 0.5:
        occ = occ.transpose(1, 2)
    return occ


def _cosine_lr(step: int, total: int, base: float, warmup: int = 50) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    return base * 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, total - warmup)))


def soft_iou_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """1 - soft IoU, which directly rewards the metric the VAE is judged on."""
    p = torch.sigmoid(logits)
    inter = (p * target).sum(dim=(1, 2, 3))
    union = (p + target - p * target).sum(dim=(1, 2, 3)).clamp_min(1.0)
    return (1 - inter / union).mean()


def train_vae(occ: torch.Tensor, settings: TrainSettings, cfg: TinyConfig, log: LogFn,
              deadline: float, frozen_encoder: nn.Module | None = None) -> tuple[VAE, dict]:
    """Train the VAE on occupancy grids (N, R, R, R) bool; returns it and final losses.

    With ``frozen_encoder`` only a new decoder (cfg's decoder sizes) is trained against that
    encoder for ``decoder_steps``: the latent space, hence a flow trained on it, is unchanged.
    """
    gen = torch.Generator().manual_seed(settings.seed)
    torch.manual_seed(settings.seed)
    vae = VAE(cfg)
    steps = settings.vae_steps
    if frozen_encoder is not None:
        vae.encoder.load_state_dict(frozen_encoder.state_dict())
        vae.encoder.requires_grad_(False)
        steps = settings.decoder_steps
    opt = torch.optim.AdamW([p for p in vae.parameters() if p.requires_grad], lr=settings.vae_lr, weight_decay=1e-4)
    last = {}
    bar = tqdm(range(steps), desc="vae" if frozen_encoder is None else "decoder")
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = _cosine_lr(step, steps, settings.vae_lr)
        idx = torch.randint(len(occ), (settings.vae_batch,), generator=gen)
        target = _augment(occ[idx].float(), gen)
        mean, logvar = vae.encode(target)
        z = mean + torch.randn(mean.shape, generator=gen) * torch.exp(0.5 * logvar)
        logits = vae.decode(z)
        bce = F.binary_cross_entropy_with_logits(logits, target)
        iou = soft_iou_loss(logits, target)
        kl = 0.5 * (mean ** 2 + logvar.exp() - 1 - logvar).mean()
        loss = bce + 0.5 * iou + settings.kl_weight * kl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        last = {"vae_bce": bce.item(), "vae_soft_iou_loss": iou.item(), "vae_kl": kl.item()}
        bar.set_postfix(bce=f"{last['vae_bce']:.4f}", iou=f"{1 - last['vae_soft_iou_loss']:.3f}")
        if step % 20 == 0:
            log(last, step)
        if time.time() > deadline:
            break
    last["vae_steps_done"] = step + 1
    return vae.eval(), last


@torch.no_grad()
def encode_all(vae: VAE, occ: torch.Tensor, batch: int = 64) -> torch.Tensor:
    """Posterior means of every grid, (N, L^3, C)."""
    return torch.cat([vae.encode(occ[i:i + batch].float())[0] for i in range(0, len(occ), batch)])


def _sample_pointmaps(pm: torch.Tensor, keep: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Drop whole pointmaps (keep False) and a random fraction of pixels of the kept ones."""
    B = pm.shape[0]
    frac = torch.rand(B, 1, 1, 1, generator=gen) * 0.6 + 0.4
    pixel_keep = torch.rand(B, 1, *pm.shape[2:], generator=gen) < frac
    ok = pixel_keep & keep.view(B, 1, 1, 1)
    return torch.where(ok, pm, torch.full_like(pm, float("nan")))


def train_flow(latents: torch.Tensor, data: dict, settings: TrainSettings, cfg: TinyConfig, log: LogFn,
               deadline: float) -> tuple[FlowDiT, dict]:
    """Rectified-flow training (t = 0 noise, t = 1 data) with conditioning dropout and EMA."""
    gen = torch.Generator().manual_seed(settings.seed + 1)
    torch.manual_seed(settings.seed + 1)
    flow = FlowDiT(cfg)
    ema = FlowDiT(cfg)
    ema.load_state_dict(flow.state_dict())
    ema.requires_grad_(False)
    opt = torch.optim.AdamW(flow.parameters(), lr=settings.flow_lr, weight_decay=0.01)
    N, V = data["rgb"].shape[:2]
    last = {}
    bar = tqdm(range(settings.flow_steps), desc="flow")
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = _cosine_lr(step, settings.flow_steps, settings.flow_lr, warmup=100)
        B = settings.flow_batch
        obj = torch.randint(N, (B,), generator=gen)
        view = torch.randint(V, (B,), generator=gen)
        rgb = torch.from_numpy(data["rgb"][obj, view]).permute(0, 3, 1, 2).float() / 255
        mask = torch.from_numpy(data["mask"][obj, view]).float()[:, None] / 255
        pm = torch.from_numpy(data["pointmap"][obj, view].astype(np.float32)).permute(0, 3, 1, 2)
        pm = _sample_pointmaps(pm, torch.rand(B, generator=gen) < settings.pointmap_prob, gen)
        K = torch.from_numpy(data["K"][obj, view])
        w2c = torch.from_numpy(data["w2c"][obj, view])
        x1 = latents[obj]
        x0 = torch.randn(x1.shape, generator=gen)
        t = torch.sigmoid(torch.randn(B, generator=gen))
        xt = (1 - t[:, None, None]) * x0 + t[:, None, None] * x1
        cond = flow.encode_condition(rgb, mask, pm, K, w2c)
        drop = torch.rand(B, generator=gen) < settings.cond_dropout
        null = flow.null_condition(B)
        cond.proj = torch.where(drop[:, None, None], null.proj, cond.proj)
        cond.tokens = torch.where(drop[:, None, None], null.tokens, cond.tokens)
        cond.glob = torch.where(drop[:, None], null.glob, cond.glob)
        loss = F.mse_loss(flow(xt, t, cond), x1 - x0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(flow.parameters(), 1.0)
        opt.step()
        decay = min(settings.ema_decay, (1 + step) / (10 + step))
        with torch.no_grad():
            for pe, p in zip(ema.parameters(), flow.parameters()):
                pe.lerp_(p, 1 - decay)
        last = {"flow_mse": loss.item()}
        bar.set_postfix(mse=f"{last['flow_mse']:.4f}")
        if step % 20 == 0:
            log(last, step)
        if time.time() > deadline:
            break
    last["flow_steps_done"] = step + 1
    return ema.eval(), last


def settings_dict(settings: TrainSettings, cfg: TinyConfig, views: ViewSettings) -> dict:
    """Everything that defines a training run, for the provenance JSON."""
    return {"train": asdict(settings), "model": cfg.to_dict(), "views": asdict(views)}
