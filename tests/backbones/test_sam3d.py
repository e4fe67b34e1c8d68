"""The SAM 3D adapter on a tiny instance of the real upstream classes (random weights, the
zero-initialised layers re-randomised): gradients, CFG and the Euler step against upstream's
own wrapper and solver, token order, decode / encode, attention maps, loading a folder."""
from __future__ import annotations

import importlib.util

import pytest
import torch

from stages.backbones.base import time_grid, tokens_to_grid
from stages.backbones.gpu import Sam3dSpec
from stages.backbones.upstream import head_probabilities
from tests.backbones.conftest import influence_centre, make_views, nearest_axis_order, requires_sam3d

pytestmark = requires_sam3d
TINY = dict(device="cpu", dtype="float32", tiny_test_model=True, grid_resolution=32, attention_layer=1)


@pytest.fixture(scope="module")
def sam():
    """The tiny SAM 3D backbone."""
    spec = Sam3dSpec(**TINY)
    spec.check()
    return spec.load()


@pytest.fixture(scope="module")
def cond(sam, views):
    """Conditioning of the two test views (no pointmap)."""
    return sam.condition(views)


def _noise(sam, batch: int = 2, seed: int = 1) -> torch.Tensor:
    return sam.noise(batch, torch.Generator().manual_seed(seed))["shape"]


def _pose(sam, batch: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(5)
    return {k: torch.randn(batch, *dims, generator=g) for k, dims in sam.pose.items()}


def test_gradients_reach_the_latent_through_velocity_and_decoder(sam, cond):
    x = _noise(sam).requires_grad_(True)
    v = sam.velocity({"shape": x}, torch.tensor([0.3]), cond, 2.0, (0.0, 0.5))["shape"]
    (v.square().sum() + sam.decode_logits(x + 0.7 * v).sigmoid().sum()).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().min() > 0


def test_cfg_equals_the_upstream_wrapper(sam, cond):
    wrapper, x = sam.parts.generator.reverse_fn, _noise(sam)
    wrapper.strength, wrapper.interval = 3.0, [0, 500]
    time, d = torch.tensor([300.0]), torch.zeros(1)
    upstream = wrapper({"shape": x, **_pose(sam)}, time, cond.tokens, d=d)["shape"]
    ours = sam.velocity({"shape": x}, torch.tensor([0.3]), cond, 3.0, (0.0, 0.5))["shape"]
    conditional = sam.velocity({"shape": x}, torch.tensor([0.3]), cond)["shape"]
    torch.testing.assert_close(ours, upstream, atol=1e-5, rtol=1e-5)
    assert (ours - conditional).abs().max() > 1e-3


@pytest.mark.parametrize("step", [1, 3])
def test_euler_step_equals_the_upstream_solver(sam, cond, step):
    generator, x = sam.parts.generator, _noise(sam)
    generator.reverse_fn.strength, generator.reverse_fn.interval = 7.0, [0, 500]
    grid = time_grid(4, 1.0)
    t, t_next = float(grid[step]), float(grid[step + 1])
    upstream = generator._solver.step(generator._generate_dynamics, {"shape": x, **_pose(sam)}, t, t_next - t,
                                      0.0, cond.tokens)["shape"]
    v = sam.velocity({"shape": x}, grid[step].reshape(1), cond, 7.0, (0.0, 0.5))["shape"]
    torch.testing.assert_close(x + (t_next - t) * v, upstream, atol=1e-5, rtol=1e-5)


def test_shape_tokens_follow_the_grid_convention(sam):
    from sam3d_objects.model.backbone.tdfy_dit.modules.transformer import AbsolutePositionEmbedder

    L, shape = sam.latent_resolution, sam.flow.latent_mapping["shape"]
    i = torch.arange(L ** 3)
    coords = torch.stack([i // L ** 2, (i // L) % L, i % L], dim=-1)
    torch.testing.assert_close(shape.pos_emb, AbsolutePositionEmbedder(shape.pos_emb.shape[1], 3)(coords))


def test_decode_matches_the_upstream_cube(sam):
    x, L, R = _noise(sam, 1), sam.latent_resolution, sam.grid_resolution
    with torch.no_grad():
        logits = sam.decode_logits(x)
        cube = x.permute(0, 2, 1).contiguous().view(1, 8, L, L, L)
        torch.testing.assert_close(logits, sam.parts.decoder(cube)[:, 0])
    assert logits.shape == (1, R, R, R)


@pytest.mark.parametrize("cell", [(1, 5, 2), (6, 2, 4)])
def test_a_tokens_decoded_influence_sits_at_its_cell(sam, cell):
    assert nearest_axis_order(influence_centre(sam, cell), cell) == (0, 1, 2)


def test_encode_is_the_posterior_mean_in_token_order(sam):
    occupancy = (sam.decode_logits(_noise(sam, 1)) > 0).float()
    tokens = sam.encode_occupancy(occupancy)
    with torch.no_grad():
        mean = sam.parts.encoder(x=occupancy[:, None])["mean"]
    assert tokens.shape == (1, sam.latent_resolution ** 3, 8)
    torch.testing.assert_close(tokens_to_grid(tokens, sam.latent_resolution), mean)


def test_attention_recomputed_by_the_hook_rebuilds_the_layer_output(sam, cond):
    layer = sam.cross_attention[0]
    x = torch.randn(2, 10, layer.channels)
    p = head_probabilities(layer, x, cond.tokens)
    v = layer.to_kv(cond.tokens).reshape(2, cond.tokens.shape[1], 2, layer.num_heads, -1)[:, :, 1]
    rebuilt = layer.to_out(torch.einsum("bhqk,bkhd->bqhd", p, v).reshape(2, 10, -1))
    torch.testing.assert_close(rebuilt, layer(x, cond.tokens), atol=1e-5, rtol=1e-5)


def test_attention_maps_are_the_conditional_pass_in_any_chunking(sam, cond, monkeypatch):
    x, t = _noise(sam), torch.tensor([0.3])
    _, plain = sam.velocity({"shape": x}, t, cond, return_attention=True)
    monkeypatch.setattr("stages.backbones.upstream.ATTENTION_CHUNK_ELEMENTS", 10000)
    _, guided = sam.velocity({"shape": x}, t, cond, 3.0, (0.0, 0.5), return_attention=True)
    patches = cond.image_tokens.stop - cond.image_tokens.start
    assert len(plain) == sam.num_layers and plain[1].shape == (2, sam.latent_resolution ** 3, patches)
    assert (plain[1].sum(dim=-1) < 1).all() and (plain[1] > 0).all()
    for a, b in zip(plain, guided):
        torch.testing.assert_close(a, b)


def test_no_pointmap_drops_the_pointmap_tokens_and_stacking_is_object_major(sam, cond, views):
    counts = 16 + 16
    assert cond.tokens.shape == (2, 4 * 5 + counts, 32) and (cond.tokens[:, -counts:] == 0).all()
    assert cond.image_tokens == slice(1, 5)
    other = sam.condition(make_views(seed=3))
    stacked = sam.stack_conditions([cond, other])
    torch.testing.assert_close(stacked.tokens[1], other.tokens[0])
    torch.testing.assert_close(stacked.tokens[2], cond.tokens[1])


@pytest.mark.skipif(importlib.util.find_spec("pytorch3d") is None,
                    reason="SAM 3D's pointmap normalisation needs pytorch3d (a GPU install has it)")
def test_a_pointmap_conditions_through_its_embedder(sam, cond):
    with_points = sam.condition(make_views(pointmap=True))
    assert torch.isfinite(with_points.tokens).all() and with_points.tokens[:, -32:].abs().max() > 0


def test_camera_pointmap_is_in_pytorch3d_axes():
    from stages.backbones.sam3d.backbone import camera_pointmap

    w2c = torch.eye(4)
    w2c[:3, 3] = torch.tensor([0.1, 0.2, 1.5])
    points = torch.tensor([0.3, -0.2, 0.1]).view(3, 1, 1)
    torch.testing.assert_close(camera_pointmap(points, w2c).flatten(), torch.tensor([-0.4, 0.0, 1.6]))


def test_a_folder_in_the_release_layout_loads_the_same_model(sam, cond, tmp_path):
    from omegaconf import OmegaConf

    from stages.backbones.sam3d import tiny

    for stem, config in tiny.configs().items():
        OmegaConf.save(OmegaConf.create(config), tmp_path / f"{stem}.yaml")
    state = {f"_base_models.generator.{k}": v for k, v in sam.parts.generator.state_dict().items()}
    state |= {f"_base_models.condition_embedder.{k}": v for k, v in sam.parts.embedder.state_dict().items()}
    torch.save({"state_dict": state}, tmp_path / "ss_generator.ckpt")
    torch.save(sam.parts.decoder.state_dict(), tmp_path / "ss_decoder.ckpt")
    torch.save(sam.parts.encoder.state_dict(), tmp_path / "ss_encoder.ckpt")
    spec = Sam3dSpec(weights=str(tmp_path), device="cpu", dtype="float32", grid_resolution=32, attention_layer=1)
    spec.check()
    loaded, x, t = spec.load(), _noise(sam), torch.tensor([0.3])
    views = make_views()
    torch.testing.assert_close(loaded.condition(views).tokens, cond.tokens)
    torch.testing.assert_close(loaded.velocity({"shape": x}, t, cond, 2.0)["shape"],
                               sam.velocity({"shape": x}, t, cond, 2.0)["shape"])
    torch.testing.assert_close(loaded.decode_logits(x), sam.decode_logits(x))


def test_multiview_fusion_reads_the_configured_layer(sam):
    from stages.methods.multiview import MultiViewFusion

    conds = [sam.condition(make_views(seed=s)) for s in (0, 3)]
    fusion = MultiViewFusion(sam, conds, 2.0, (0.0, 0.5), alpha=30.0, min_weight=0.001, layer=1)
    x, t = {"shape": _noise(sam)}, torch.tensor([0.2])
    warm, fused = fusion(x, t, 0)["shape"], fusion(x, t, 1)["shape"]
    assert fusion.weights.shape == (2, 2, sam.latent_resolution ** 3)
    torch.testing.assert_close(fusion.weights.sum(dim=1), torch.ones(2, sam.latent_resolution ** 3))
    assert warm.shape == fused.shape == x["shape"].shape and (warm - fused).abs().max() > 0
