"""The embedded backbone: conventions (token order, time grid, CFG) and the shipped weights."""
from __future__ import annotations

import time

import pytest
import torch

from stages.backbones.base import ViewBatch, cfg_combine, grid_to_tokens, time_grid, tokens_to_grid
from stages.backbones.tiny.backbone import DEFAULT_WEIGHTS, TinyBackbone, TinySpec
from stages.backbones.tiny.model import (VAE, Conv3d, FlowDiT, Linear, TinyConfig, onednn_linear_available,
                                        use_onednn)
from stages.rendering.cameras import orbit_camera


def _views(batch: int, size: int = 64) -> ViewBatch:
    cam = orbit_camera(30, 30, 1.6, size, size, 280.0 * size / 256)
    g = torch.Generator().manual_seed(0)
    return ViewBatch(torch.rand(batch, 3, size, size, generator=g), torch.ones(batch, 1, size, size),
                     torch.full((batch, 3, size, size), float("nan")),
                     torch.tensor(cam.K, dtype=torch.float32).repeat(batch, 1, 1),
                     torch.tensor(cam.world_to_cam, dtype=torch.float32).repeat(batch, 1, 1))


def test_token_order_is_x_major():
    L = 4
    grid = torch.arange(L ** 3, dtype=torch.float32).view(1, 1, L, L, L)
    tokens = grid_to_tokens(grid)
    x, y, z = 1, 2, 3
    assert tokens[0, x * L * L + y * L + z, 0] == grid[0, 0, x, y, z]
    assert torch.equal(tokens_to_grid(tokens, L), grid)


def test_patchify_roundtrip_and_token_attention_broadcast():
    backbone = TinyBackbone.random()
    x = torch.randn(2, 512, 8)
    assert torch.equal(backbone.flow.unpatchify(backbone.flow.patchify(x)), x)
    attn = torch.rand(2, 64, 5)
    cells = backbone.token_attention(attn)
    assert cells.shape == (2, 512, 5)
    grid = tokens_to_grid(cells, 8)
    assert torch.allclose(grid[:, :, 0, 0, 0], attn[:, 0]) and torch.allclose(grid[:, :, 1, 1, 1], attn[:, 0])
    assert torch.allclose(grid[:, :, 7, 7, 7], attn[:, 63])


def test_time_grid_follows_sam3d_rescaling():
    g = time_grid(4, 3.0)
    s = torch.linspace(0, 1, 5)
    assert torch.allclose(g, s / (1 + 2 * (1 - s)))
    assert g[0] == 0 and g[-1] == 1 and torch.all(g[1:] > g[:-1])


def test_cfg_is_the_formula_and_only_inside_its_interval():
    backbone = TinyBackbone.random(seed=1)
    for p in backbone.flow.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    cond = backbone.condition(_views(2))
    x = {"shape": torch.randn(2, 512, 8, generator=torch.Generator().manual_seed(3))}
    t = torch.tensor([0.3])
    v_c = backbone.velocity(x, t, cond)["shape"]
    v_u = backbone.velocity(x, t, backbone.flow.null_condition(2))["shape"]
    v = backbone.velocity(x, t, cond, cfg_strength=2.0, cfg_interval=(0.0, 0.5))["shape"]
    assert torch.allclose(v, cfg_combine(v_c, v_u, 2.0), atol=1e-5)
    assert torch.allclose(v, 3 * v_c - 2 * v_u, atol=1e-5)
    outside = backbone.velocity(x, torch.tensor([0.8]), cond, cfg_strength=2.0, cfg_interval=(0.0, 0.5))["shape"]
    assert torch.allclose(outside, backbone.velocity(x, torch.tensor([0.8]), cond)["shape"])


def test_flow_is_deterministic_and_shaped():
    cfg = TinyConfig()
    torch.manual_seed(0)
    a = FlowDiT(cfg)
    torch.manual_seed(0)
    b = FlowDiT(cfg)
    views = _views(1)
    args = (views.rgb, views.mask, views.pointmap, views.K, views.world_to_cam)
    x, t = torch.randn(1, 512, 8), torch.tensor([0.5])
    out_a = a(x, t, a.encode_condition(*args))
    assert out_a.shape == (1, 512, 8)
    assert torch.equal(out_a, b(x, t, b.encode_condition(*args)))


def test_inference_mlp_in_chunks_equals_the_modules(monkeypatch):
    """Without autograd the block MLP runs in row chunks with the sigmoid-form GELU: the same
    values as the modules to float rounding, across a chunk boundary; with autograd (training,
    gradients through the network) it is the modules themselves."""
    from stages.backbones.tiny import model
    from stages.backbones.tiny.model import MLP_CHUNK_ROWS, DiTBlock, tanh_gelu, token_mlp

    chunk_rows = []
    monkeypatch.setattr(model, "tanh_gelu", lambda part: chunk_rows.append(part.shape[0]) or tanh_gelu(part))
    torch.manual_seed(0)
    mlp = DiTBlock(32, 4).mlp
    h = torch.randn(3, MLP_CHUNK_ROWS // 2 + 5, 32) * 3
    x = torch.linspace(-12, 12, 2001)
    torch.testing.assert_close(tanh_gelu(x), torch.nn.functional.gelu(x, approximate="tanh"), rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        expected = mlp(h)
        chunked = token_mlp(mlp, h)
    assert chunked.shape == expected.shape and chunk_rows == [MLP_CHUNK_ROWS, h.shape[0] * h.shape[1] - MLP_CHUNK_ROWS]
    torch.testing.assert_close(chunked, expected, rtol=1e-5, atol=1e-6)
    hg = h.clone().requires_grad_(True)
    traced = token_mlp(mlp, hg)
    assert torch.equal(traced, mlp(hg)) and traced.grad_fn is not None and len(chunk_rows) == 2


def test_inference_self_attention_equals_the_module():
    """Without autograd the block's self-attention projects with one product and attends with
    batched products: the module's values to float rounding; with autograd through frozen
    weights the same path gives the module's gradient, through BLAS or oneDNN; with autograd
    through trainable weights it is the module itself."""
    from stages.backbones.tiny.model import DiTBlock, token_self_attention

    torch.manual_seed(0)
    attn = DiTBlock(32, 4).attn.eval()
    h = torch.randn(3, 10, 32) * 2
    with torch.no_grad():
        expected = attn(h, h, h, need_weights=False)[0]
        fast = token_self_attention(attn, h)
    torch.testing.assert_close(fast, expected, rtol=1e-5, atol=1e-6)
    hg = h.clone().requires_grad_(True)
    traced = token_self_attention(attn, hg)
    assert torch.equal(traced, attn(hg, hg, hg, need_weights=False)[0]) and traced.grad_fn is not None
    attn.requires_grad_(False)  # frozen weights, gradients to the input: the same path, differentiable
    for onednn in (False, True) if onednn_linear_available() else (False,):
        hf = h.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(token_self_attention(attn, hf, onednn).square().sum(), hf)
        hm = h.clone().requires_grad_(True)
        (expected_grad,) = torch.autograd.grad(attn(hm, hm, hm, need_weights=False)[0].square().sum(), hm)
        torch.testing.assert_close(grad, expected_grad, rtol=1e-4, atol=1e-5)


def test_inference_attention_equals_scaled_dot_product_attention():
    """Without autograd on the CPU, attention is three batched products: the values of
    ``scaled_dot_product_attention`` to float rounding, for keys and values as the
    cross-attention slices them from one projection (not contiguous) and with fewer keys than
    queries; with autograd it is ``scaled_dot_product_attention`` itself."""
    from stages.backbones.tiny.model import attend

    g = torch.Generator().manual_seed(0)
    q = torch.randn(3, 4, 10, 8, generator=g) * 2
    k, v = torch.randn(2, 3, 4, 7, 8, generator=g).unbind(0)
    kv = torch.randn(3, 7, 2, 4, 8, generator=g).permute(2, 0, 3, 1, 4)
    for keys, values in ((k, v), (kv[0], kv[1])):
        with torch.no_grad():
            fast = attend(q, keys, values)
        expected = torch.nn.functional.scaled_dot_product_attention(q, keys, values)
        torch.testing.assert_close(fast, expected, rtol=1e-5, atol=1e-6)
    qg = q.clone().requires_grad_(True)
    traced = attend(qg, k, v)
    assert traced.grad_fn is not None
    assert torch.equal(traced, torch.nn.functional.scaled_dot_product_attention(qg, k, v))


def test_conditioning_keeps_its_keys_values_and_cfg_pair_only_without_autograd():
    """A sampler's later steps reuse the image tokens' key-value projections and the CFG pair
    kept on the conditioning: the same velocity bit for bit; with autograd nothing is kept."""
    backbone = TinyBackbone.random(seed=0)
    with torch.no_grad():
        for weight in backbone.flow.parameters():  # adaLN-zero would make every velocity 0
            weight.normal_(0.0, 0.05)
    cond = backbone.condition(_views(2))
    x, t = {"shape": torch.randn(2, 512, 8)}, torch.tensor([0.5])
    with torch.no_grad():
        first = backbone.velocity(x, t, cond, cfg_strength=2.0)["shape"]
        kept = len(cond.memo)
        again = backbone.velocity(x, t, cond, cfg_strength=2.0)["shape"]
    assert kept == 1 and len(cond.memo[(backbone.flow, "with_null")].memo) == backbone.cfg.depth
    assert torch.equal(first, again) and first.abs().max() > 0
    traced_cond = backbone.condition(_views(2))
    traced = backbone.velocity({"shape": x["shape"].requires_grad_(True)}, t, traced_cond, cfg_strength=2.0)["shape"]
    assert traced_cond.memo == {} and traced.grad_fn is not None
    torch.testing.assert_close(traced, first, rtol=1e-4, atol=1e-5)


def _perturbed(cpu_matmul: str) -> TinyBackbone:
    """A random tiny backbone whose adaLN-zero layers are not zero (its velocity is not 0)."""
    torch.manual_seed(0)
    cfg = TinyConfig()
    backbone = TinyBackbone(VAE(cfg), FlowDiT(cfg), torch.zeros(cfg.channels), torch.ones(cfg.channels),
                            cpu_matmul=cpu_matmul)
    with torch.no_grad():
        for weight in backbone.flow.parameters():
            weight.normal_(0.0, 0.05)
    return backbone


def _onednn_calls(fn, operator: str = "mkldnn::_linear_pointwise") -> tuple[object, int]:
    """``fn()`` and how many times it called ``operator`` (by default oneDNN's linear layer),
    forward and backward."""
    from torch.profiler import profile

    with profile() as prof:
        out = fn()
    return out, sum(e.count for e in prof.key_averages() if e.key == operator)


def _onednn_convolutions(fn) -> tuple[object, int]:
    """``fn()`` and how many times it called oneDNN's convolution, forward and backward."""
    return _onednn_calls(fn, "aten::mkldnn_convolution")


@pytest.mark.skipif(not onednn_linear_available(), reason="this torch build runs no oneDNN linear layers")
def test_onednn_products_equal_blas_without_and_with_autograd():
    """``backbone.cpu_matmul=auto`` multiplies every linear layer of the velocity network
    through oneDNN on the CPU: the velocity of torch's BLAS path to float rounding without
    autograd, and with autograd through the frozen weights (guidance through the network) the
    same velocity and the same gradient to the input, oneDNN's operator also in the backward."""
    fast, plain = _perturbed("auto"), _perturbed("blas")
    assert all(m.onednn for m in fast.flow.modules() if isinstance(m, Linear))
    assert not any(m.onednn for m in plain.flow.modules() if isinstance(m, Linear))
    x, t = torch.randn(3, 512, 8), torch.tensor([0.4])
    with torch.no_grad():
        cond_fast, cond_plain = fast.condition(_views(3)), plain.condition(_views(3))
        v_fast, calls = _onednn_calls(lambda: fast.velocity({"shape": x}, t, cond_fast, cfg_strength=2.0)["shape"])
        v_plain, none = _onednn_calls(lambda: plain.velocity({"shape": x}, t, cond_plain, cfg_strength=2.0)["shape"])
    assert calls >= 8 * fast.cfg.depth and none == 0 and v_fast.abs().max() > 0.1
    torch.testing.assert_close(v_fast, v_plain, rtol=1e-4, atol=1e-5)

    def traced(backbone: TinyBackbone) -> tuple[torch.Tensor, torch.Tensor]:
        xs = x.clone().requires_grad_(True)
        v = backbone.velocity({"shape": xs}, t, backbone.condition(_views(3)), cfg_strength=2.0)["shape"]
        return v.detach(), torch.autograd.grad(v.square().sum(), xs)[0]

    (v_traced, grad_fast), traced_calls = _onednn_calls(lambda: traced(fast))
    v_blas, grad_plain = traced(plain)
    # the backward: per block the self-attention's two products, the cross-attention's query
    # and output, the MLP's two (the rest of the forward does not depend on the input)
    assert traced_calls >= calls + 6 * fast.cfg.depth, "the backward multiplies through oneDNN too"
    torch.testing.assert_close(v_traced, v_blas, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(grad_fast, grad_plain, rtol=1e-4, atol=1e-5)
    assert grad_fast.abs().max() > 0


@pytest.mark.skipif(not onednn_linear_available(), reason="this torch build runs no oneDNN linear layers")
def test_trainable_weights_keep_torchs_linear_layer():
    """Training (weights that require gradients) keeps ``F.linear``: oneDNN's operator has no
    backward for the weights, so it is never called and the weights get their gradients."""
    torch.manual_seed(0)
    layer = Linear(8, 4)
    layer.onednn = True
    h = torch.randn(5, 8, requires_grad=True)
    out, calls = _onednn_calls(lambda: layer(h))
    out.sum().backward()
    assert calls == 0 and layer.weight.grad is not None and h.grad is not None
    torch.testing.assert_close(out, torch.nn.functional.linear(h, layer.weight, layer.bias))
    layer.requires_grad_(False)
    frozen, frozen_calls = _onednn_calls(lambda: layer(h))
    (grad,) = torch.autograd.grad(frozen.sum(), h)
    assert frozen_calls == 1 and frozen.grad_fn is not None
    torch.testing.assert_close(grad, layer.weight.sum(dim=0).expand(5, 8))


@pytest.mark.skipif(not onednn_linear_available(), reason="this torch build has no oneDNN")
def test_the_decoder_convolves_through_onednn_at_batch_one():
    """At batch 1 torch runs the decoder's small 3D convolutions on its own slower path;
    ``backbone.cpu_matmul=auto`` sends every one through oneDNN, forward and, for guidance,
    backward to the latent, with the same logits and gradient to float rounding."""
    fast, plain = _perturbed("auto"), _perturbed("blas")
    convs = [m for m in fast.vae.decoder.modules() if isinstance(m, Conv3d)]
    assert convs and all(m.onednn for m in convs)
    assert not any(m.onednn for m in plain.vae.modules() if isinstance(m, Conv3d))
    x = torch.randn(1, 512, 8, generator=torch.Generator().manual_seed(1))

    def decoded(backbone: TinyBackbone) -> tuple[torch.Tensor, torch.Tensor]:
        xs = x.clone().requires_grad_(True)
        logits = backbone.decode_logits(xs)
        return logits.detach(), torch.autograd.grad(logits.square().sum(), xs)[0]

    (logits_fast, grad_fast), calls = _onednn_convolutions(lambda: decoded(fast))
    (logits_plain, grad_plain), plain_calls = _onednn_convolutions(lambda: decoded(plain))
    assert calls >= 2 * len(convs) and plain_calls < calls, "forward and input gradient through oneDNN"
    torch.testing.assert_close(logits_fast, logits_plain, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(grad_fast, grad_plain, rtol=1e-4, atol=1e-4 * float(grad_plain.abs().max()))
    assert grad_fast.abs().max() > 0


@pytest.mark.skipif(not onednn_linear_available(), reason="this torch build has no oneDNN")
@pytest.mark.parametrize("kernel,padding", [(3, 0), (3, 1), (3, 2), (1, 0), (2, 1)])
def test_the_input_gradient_of_one_object_is_the_flipped_convolution(kernel: int, padding: int):
    """At batch 1 a frozen stride-1 layer's input gradient is a oneDNN convolution with the
    flipped, channel-transposed kernel: torch's gradient to float rounding at every padding."""
    torch.manual_seed(kernel * 10 + padding)
    layer = Conv3d(3, 5, kernel, padding=padding).requires_grad_(False)
    h = torch.randn(1, 3, 6, 7, 5)
    results = []
    for onednn in (False, True):
        layer.onednn = onednn
        hs = h.clone().requires_grad_(True)
        out = layer(hs)
        weights = torch.linspace(-1, 1, out.numel()).view_as(out)
        results.append((out.detach(), torch.autograd.grad(out, hs, weights)[0]))
    (out_torch, grad_torch), (out_onednn, grad_onednn) = results
    torch.testing.assert_close(out_onednn, out_torch, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grad_onednn, grad_torch, rtol=1e-5, atol=1e-5)
    assert grad_torch.abs().max() > 0.1


@pytest.mark.skipif(not onednn_linear_available(), reason="this torch build has no oneDNN")
def test_trainable_convolutions_keep_torchs_choice():
    """Training keeps ``nn.Conv3d``'s own forward (torch's slow path for this small input),
    and its weights get their gradients; frozen, the same layer calls oneDNN once."""
    torch.manual_seed(0)
    layer = Conv3d(2, 3, 3, padding=1)
    layer.onednn = True
    h = torch.randn(1, 2, 4, 4, 4, requires_grad=True)
    out, calls = _onednn_convolutions(lambda: layer(h))
    out.sum().backward()
    assert calls == 0 and layer.weight.grad is not None and h.grad is not None
    layer.requires_grad_(False)
    frozen, frozen_calls = _onednn_convolutions(lambda: layer(h))
    assert frozen_calls == 1 and frozen.grad_fn is not None
    torch.testing.assert_close(frozen, out.detach(), rtol=1e-5, atol=1e-6)


def test_a_torch_without_onednn_convolution_keeps_torchs_choice(monkeypatch):
    """Where this torch exposes no ``torch.mkldnn_convolution`` the VAE convolves as torch chooses."""
    vae = VAE(TinyConfig())
    monkeypatch.delattr(torch, "mkldnn_convolution")
    vae.use_onednn(True)
    assert not any(m.onednn for m in vae.modules() if isinstance(m, Conv3d))


def test_cpu_matmul_choices_are_checked_before_any_work(monkeypatch):
    """``blas`` never uses oneDNN, ``auto`` only on a CPU where it runs, and ``onednn`` off the
    CPU, on a torch without oneDNN or an unknown choice is refused, naming the key, when the
    backbone's spec is built."""
    from stages.backbones.tiny import model

    with monkeypatch.context() as patched:
        patched.setattr(model, "onednn_linear_available", lambda: False)
        assert use_onednn("auto", "cpu") is False
        with pytest.raises(ValueError, match="cpu_matmul=onednn: this torch has no oneDNN"):
            use_onednn("onednn", "cpu")
    assert use_onednn("blas", "cpu") is False
    assert use_onednn("auto", "cpu") is onednn_linear_available()
    assert use_onednn("auto", "cuda") is False
    with pytest.raises(ValueError, match="cpu_matmul=onednn.*not the CPU"):
        use_onednn("onednn", "cuda")
    with pytest.raises(ValueError, match="cpu_matmul='fast'"):
        TinySpec(cpu_matmul="fast")


@pytest.mark.parametrize("layer", [-1, 6, 2.5])
def test_an_attention_layer_the_weights_lack_is_refused_before_any_work(layer):
    """MV-SAM3D reads one cross-attention layer: -1 silently read the last one (Python's
    indexing) and 6 raised an IndexError in the middle of sampling."""
    TinySpec(attention_layer=5).check()
    with pytest.raises(ValueError, match=r"backbone\.attention_layer=.*: the tiny weights at .* have 6 cross-attention layers \(0 to 5\)"):
        TinySpec(attention_layer=layer).check()


def test_conditioning_in_chunks_equals_one_forward_per_view():
    """A batch larger than CONDITION_CHUNK is encoded in chunks; each view's conditioning is
    the one it gets alone."""
    from stages.backbones.tiny.backbone import CONDITION_CHUNK

    backbone = TinyBackbone.random(seed=0)
    views = _views(CONDITION_CHUNK + 3)
    batched = backbone.condition(views)
    assert batched.tokens.shape[0] == CONDITION_CHUNK + 3
    for i in (0, CONDITION_CHUNK - 1, CONDITION_CHUNK, CONDITION_CHUNK + 2):
        one = backbone.condition(ViewBatch(*(x[i:i + 1] for x in (views.rgb, views.mask, views.pointmap, views.K,
                                                                  views.world_to_cam))))
        for name in ("proj", "tokens", "glob"):
            torch.testing.assert_close(getattr(batched, name)[i:i + 1], getattr(one, name), rtol=1e-5, atol=1e-5)


def test_shipped_weights_load_and_sample_one_object_quickly():
    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 25e6
    start = time.time()
    backbone = TinyBackbone.load()
    cond = backbone.condition(_views(1, 256))
    x = backbone.noise(1, torch.Generator().manual_seed(0))
    grid = time_grid(10)
    with torch.no_grad():
        for i in range(10):
            x = {"shape": x["shape"] + (grid[i + 1] - grid[i]) * backbone.velocity(x, grid[i:i + 1], cond)["shape"]}
        logits = backbone.decode_logits(x["shape"])
    assert logits.shape == (1, 32, 32, 32) and torch.isfinite(logits).all()
    assert time.time() - start < 30


def test_shipped_vae_round_trips_a_simple_grid():
    backbone = TinyBackbone.load()
    grid = torch.zeros(1, 32, 32, 32)
    grid[:, 8:24, 10:22, 4:20] = 1
    with torch.no_grad():
        rec = backbone.decode_logits(backbone.encode_occupancy(grid)) > 0
    inter = (rec & grid.bool()).sum().item()
    union = (rec | grid.bool()).sum().item()
    assert inter / union > 0.8
