"""The TRELLIS adapter on a tiny instance of the real upstream classes (random weights, the
zero-initialised layers re-randomised): gradients, CFG and the Euler step against upstream's
own sampler (time reversed), token order, decode / encode, attention maps, loading a folder."""
from __future__ import annotations

import json

import pytest
import torch

from stages.backbones.base import grid_to_tokens, time_grid, tokens_to_grid
from stages.backbones.gpu import TrellisSpec
from stages.backbones.upstream import head_probabilities, import_upstream
from tests.backbones.conftest import influence_centre, make_views, nearest_axis_order, requires_trellis

pytestmark = requires_trellis
TINY = dict(device="cpu", dtype="float32", tiny_test_model=True, grid_resolution=32, attention_layer=1)
SIGMA_MIN = 1e-5


@pytest.fixture(scope="module")
def trellis():
    """The tiny TRELLIS backbone."""
    spec = TrellisSpec(**TINY)
    spec.check()
    return spec.load()


@pytest.fixture(scope="module")
def cond(trellis, views):
    """Conditioning of the two test views."""
    return trellis.condition(views)


@pytest.fixture(scope="module")
def sampler():
    """TRELLIS' own Euler sampler with CFG inside an interval (its pipelines package needs rembg: skipped)."""
    flow_euler, = import_upstream("trellis", ["trellis.pipelines.samplers.flow_euler"], ("trellis", "trellis.pipelines"))
    return flow_euler.FlowEulerGuidanceIntervalSampler(sigma_min=SIGMA_MIN)


def _noise(backbone, batch: int = 2, seed: int = 1) -> torch.Tensor:
    return backbone.noise(batch, torch.Generator().manual_seed(seed))["shape"]


def test_gradients_reach_the_latent_through_velocity_and_decoder(trellis, cond):
    x = _noise(trellis).requires_grad_(True)
    v = trellis.velocity({"shape": x}, torch.tensor([0.3]), cond, 2.0, (0.0, 0.5))["shape"]
    (v.square().sum() + trellis.decode_logits(x + 0.7 * v).sigmoid().sum()).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().min() > 0


def test_cfg_equals_the_upstream_interval_guidance(trellis, cond, sampler):
    x, L = _noise(trellis), trellis.latent_resolution
    upstream = sampler._inference_model(trellis.parts.flow, tokens_to_grid(x, L), 0.7, cond.tokens,
                                        torch.zeros_like(cond.tokens), 3.0, (0.5, 1.0))
    ours = trellis.velocity({"shape": x}, torch.tensor([0.3]), cond, 3.0, (0.0, 0.5))["shape"]
    conditional = trellis.velocity({"shape": x}, torch.tensor([0.3]), cond)["shape"]
    torch.testing.assert_close(ours, -grid_to_tokens(upstream), atol=1e-5, rtol=1e-5)
    assert (ours - conditional).abs().max() > 1e-3


@pytest.mark.parametrize("step", [1, 3])
def test_euler_step_equals_the_upstream_sampler_in_reversed_time(trellis, cond, sampler, step):
    x, L = _noise(trellis), trellis.latent_resolution
    grid = time_grid(4, 1.0)
    t, t_next = float(grid[step]), float(grid[step + 1])
    upstream = sampler.sample_once(trellis.parts.flow, tokens_to_grid(x, L), 1.0 - t, 1.0 - t_next, cond.tokens,
                                   neg_cond=torch.zeros_like(cond.tokens), cfg_strength=5.0, cfg_interval=(0.5, 1.0))
    v = trellis.velocity({"shape": x}, grid[step].reshape(1), cond, 5.0, (0.0, 0.5))["shape"]
    torch.testing.assert_close(x + (t_next - t) * v, grid_to_tokens(upstream.pred_x_prev), atol=1e-5, rtol=1e-5)


def test_clean_estimate_matches_trellis_up_to_sigma_min(trellis, cond, sampler):
    x, L, t = _noise(trellis), trellis.latent_resolution, 0.4
    v = trellis.velocity({"shape": x}, torch.tensor([t]), cond)["shape"]
    x0, _, _ = sampler._get_model_prediction(trellis.parts.flow, tokens_to_grid(x, L), 1.0 - t, cond.tokens,
                                             neg_cond=cond.tokens, cfg_strength=0.0, cfg_interval=(0.0, 1.0))
    torch.testing.assert_close(x + (1 - t) * v, grid_to_tokens(x0), atol=1e-3, rtol=1e-3)


def test_shape_tokens_follow_the_grid_convention(trellis):
    from trellis.modules.transformer import AbsolutePositionEmbedder

    L, flow = trellis.latent_resolution, trellis.parts.flow
    i = torch.arange(L ** 3)
    coords = torch.stack([i // L ** 2, (i // L) % L, i % L], dim=-1)
    torch.testing.assert_close(flow.pos_emb, AbsolutePositionEmbedder(flow.model_channels, 3)(coords))


@pytest.mark.parametrize("cell", [(1, 5, 2), (6, 2, 4)])
def test_a_tokens_decoded_influence_sits_at_its_cell(trellis, cell):
    assert nearest_axis_order(influence_centre(trellis, cell), cell) == (0, 1, 2)


def test_decode_and_encode_shapes_and_posterior_mean(trellis):
    L, R = trellis.latent_resolution, trellis.grid_resolution
    logits = trellis.decode_logits(_noise(trellis, 1))
    tokens = trellis.encode_occupancy((logits > 0).float())
    with torch.no_grad():
        _, mean, _ = trellis.parts.encoder((logits > 0).float()[:, None], sample_posterior=True, return_raw=True)
    assert logits.shape == (1, R, R, R) and tokens.shape == (1, L ** 3, 8)
    torch.testing.assert_close(tokens_to_grid(tokens, L), mean)


def test_attention_recomputed_by_the_hook_rebuilds_the_layer_output(trellis, cond):
    layer = trellis.cross_attention[0]
    x = torch.randn(2, 10, layer.channels)
    p = head_probabilities(layer, x, cond.tokens)
    v = layer.to_kv(cond.tokens).reshape(2, cond.tokens.shape[1], 2, layer.num_heads, -1)[:, :, 1]
    rebuilt = layer.to_out(torch.einsum("bhqk,bkhd->bqhd", p, v).reshape(2, 10, -1))
    torch.testing.assert_close(rebuilt, layer(x, cond.tokens), atol=1e-5, rtol=1e-5)


def test_attention_maps_read_the_patch_tokens_of_the_conditional_pass(trellis, cond):
    x, t = _noise(trellis), torch.tensor([0.3])
    _, plain = trellis.velocity({"shape": x}, t, cond, return_attention=True)
    _, guided = trellis.velocity({"shape": x}, t, cond, 3.0, (0.0, 0.5), return_attention=True)
    assert cond.tokens.shape == (2, 1 + 2 + 4, 32) and cond.image_tokens == slice(3, 7)
    assert len(plain) == trellis.num_layers and plain[0].shape == (2, trellis.latent_resolution ** 3, 4)
    for a, b in zip(plain, guided):
        torch.testing.assert_close(a, b)


def test_conditioning_sees_only_the_masked_crop_and_stacks_object_major(trellis, cond, views):
    outside = make_views()
    outside.rgb[views.mask.expand(-1, 3, -1, -1) == 0] = 0.5
    torch.testing.assert_close(trellis.condition(outside).tokens, cond.tokens)
    other = trellis.condition(make_views(seed=3))
    stacked = trellis.stack_conditions([cond, other])
    torch.testing.assert_close(stacked.tokens[1], other.tokens[0])


def test_a_folder_in_the_release_layout_loads_the_same_model(trellis, cond, tmp_path, monkeypatch):
    from safetensors.torch import save_file

    from stages.backbones.trellis import tiny
    from stages.backbones.trellis.backbone import DECODER, ENCODER, FLOW

    (tmp_path / "ckpts").mkdir()
    (tmp_path / "pipeline.json").write_text(json.dumps({"name": "TrellisImageTo3DPipeline",
                                                        "args": {"image_cond_model": "dinov2_vitl14_reg"}}))
    for stem, role in ((FLOW, "flow"), (DECODER, "decoder"), (ENCODER, "encoder")):
        (tmp_path / f"{stem}.json").write_text(json.dumps(tiny.configs()[role]))
        state = getattr(trellis.parts, role).state_dict()
        save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / f"{stem}.safetensors"))
    asked = []
    monkeypatch.setattr(torch.hub, "load", lambda *args, **kw: asked.append((args, kw)) or trellis.parts.image_encoder)
    spec = TrellisSpec(weights=str(tmp_path), device="cpu", dtype="float32", grid_resolution=32, attention_layer=1)
    spec.check()
    loaded, x, t = spec.load(), _noise(trellis), torch.tensor([0.3])
    assert asked == [(("facebookresearch/dinov2", "dinov2_vitl14_reg"), {"source": "github", "pretrained": True})]
    with pytest.raises(ValueError, match=r"backbone\.grid_resolution=64 but the trellis decoder outputs 32\^3"):
        TrellisSpec(weights=str(tmp_path), device="cpu", dtype="float32", attention_layer=1).load()
    torch.testing.assert_close(loaded.velocity({"shape": x}, t, cond, 2.0)["shape"],
                               trellis.velocity({"shape": x}, t, cond, 2.0)["shape"])
    torch.testing.assert_close(loaded.encode_occupancy(trellis.decode_logits(x) > 0),
                               trellis.encode_occupancy(trellis.decode_logits(x) > 0))
