"""Decoder sizes in the weights' config, old files still loading, and the decoder-only refit."""
from __future__ import annotations

import dataclasses
import json

import torch

from pipeline.train import _refit_decoder
from stages.backbones.tiny.backbone import TinyBackbone, save_weights
from stages.backbones.tiny.model import LEGACY_DECODER, VAE, TinyConfig
from stages.backbones.tiny.train import TrainSettings, load_vae, train_vae


def _grids(n: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    return torch.rand(n, 32, 32, 32, generator=gen) < 0.3


def test_weights_without_decoder_sizes_build_the_original_decoder():
    cfg = TinyConfig.from_dict({k: v for k, v in TinyConfig().to_dict().items() if not k.startswith("decoder")})
    assert {k: getattr(cfg, k) for k in LEGACY_DECODER} == LEGACY_DECODER
    convs = [m for m in VAE(cfg).decoder if isinstance(m, torch.nn.Conv3d)]
    assert [c.out_channels for c in convs] == [64, 48, 8]
    assert TinyConfig.from_dict(TinyConfig().to_dict()) == TinyConfig()


def test_the_light_decoder_is_smaller_and_decodes_to_the_grid():
    light, legacy = VAE(TinyConfig()), VAE(TinyConfig.from_dict({}))
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(light.decoder) < count(legacy.decoder) / 3
    assert light.decode(torch.zeros(2, 512, 8)).shape == (2, 32, 32, 32)


def test_frozen_encoder_training_changes_only_the_decoder():
    cfg = TinyConfig()
    torch.manual_seed(1)
    encoder = VAE(cfg).encoder
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    settings = TrainSettings(decoder_steps=3, vae_batch=2)
    vae, losses = train_vae(_grids(4), settings, cfg, lambda m, s: None, deadline=float("inf"), frozen_encoder=encoder)
    assert losses["vae_steps_done"] == 3
    assert all(torch.equal(before[k], v) for k, v in vae.encoder.state_dict().items())
    torch.manual_seed(settings.seed)
    fresh = VAE(cfg)
    assert not all(torch.equal(a, b) for a, b in zip(fresh.decoder.parameters(), vae.decoder.parameters()))


def test_refit_keeps_encoder_flow_and_statistics_of_the_base_file(tmp_path):
    legacy = TinyConfig.from_dict({})
    base = TinyBackbone.random(seed=2, cfg=legacy)
    path = tmp_path / "base.safetensors"
    mean, std = torch.randn(8), torch.rand(8) + 0.5
    save_weights(path, base.vae, base.flow, mean, std, {"model": legacy.to_dict(), "final_losses": {"flow_mse": 0.3}})
    settings = TrainSettings(decoder_refit_from=str(path), decoder_steps=2, vae_batch=2)
    model, vae, flow, m, s, losses, record = _refit_decoder(settings, TinyConfig(), _grids(4), lambda x, y: None)
    assert dataclasses.asdict(model) == TinyConfig().to_dict()
    assert all(torch.equal(a, b) for a, b in zip(vae.encoder.state_dict().values(), base.vae.encoder.state_dict().values()))
    assert all(torch.equal(a, b) for a, b in zip(flow.state_dict().values(), base.flow.state_dict().values()))
    assert torch.equal(m, mean) and torch.equal(s, std)
    assert losses["flow_mse"] == 0.3 and record["decoder_refit_of"]["provenance"]["final_losses"]["flow_mse"] == 0.3
    assert len(record["decoder_refit_of"]["sha256"]) == 64
    out = tmp_path / "light.safetensors"
    save_weights(out, vae, flow, m, s, {"model": model.to_dict()})
    assert TinyBackbone.load(out).cfg == TinyConfig()
    _, reused_cfg = load_vae(path, TinyConfig())
    assert reused_cfg.decoder_width == 64 and json.loads(out.with_suffix(".json").read_text())["model"]["decoder_width"] == 32
