"""The benchmark measures what the guided step computes, timed in turns."""
from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from pipeline.bench import (_gflop, check_bench, cpu_description, cpu_line, cpu_model, default_run_line, energy_alone,
                            interleaved_medians, matmul_line, matmul_peak_gflop_per_s, timed_pipeline)
from stages.backbones.base import bf16_supported
from stages.backbones.tiny.model import Conv3d, dense, onednn_linear_available
from stages.guidance.likelihoods import Rays, SubvoxelLikelihood
from stages.guidance.ray_likelihood import BatchedRayObservations, ray_nll
from tests.conftest import compose_config
from tests.guidance.test_ray_likelihood import random_rays


@pytest.mark.parametrize("factor", [None, 2])
@pytest.mark.parametrize("chunk,layout", [(0, "dense"), (2, "dense"), (3, "sparse"), (8, "sparse")])
def test_energy_alone_gives_the_whole_batch_gradient_in_any_chunking(chunk, layout, factor):
    """Chunked or in one pass, through the PyTorch path or the compiled kernel (factor 2), the
    timed call returns the gradient of the batch's energy."""
    resolution, batch = 6, 5
    lik = SubvoxelLikelihood(upsample=2, surface_depth=0.25, free_band=1.0)
    obs = BatchedRayObservations.from_list(
        [lik.observe(Rays.make(*random_rays(30, seed)), resolution) for seed in range(batch)], layout)
    logits = torch.randn(batch, resolution, resolution, resolution, generator=torch.Generator().manual_seed(0))
    cfg = OmegaConf.create({"guidance": {"reduction": "per_ray", "lambda_f": 2.0, "terms": "both"}})
    expected = logits.clone().requires_grad_(True)
    ray_nll(lik.grid_logits(expected), obs, 2.0, "per_ray").sum().backward()
    grad = energy_alone(cfg, lik, obs, logits, chunk, factor)()
    assert grad.shape == logits.shape
    torch.testing.assert_close(grad, expected.grad, rtol=1e-5, atol=1e-7)


def test_interleaved_medians_time_the_calls_in_turns():
    """One untimed round, then one call of each per round, so host drift hits every call alike."""
    order: list[str] = []
    medians = interleaved_medians({"a": lambda: order.append("a"), "b": lambda: order.append("b")}, repeats=3)
    assert order == ["a", "b"] * 4
    assert set(medians) == {"a", "b"} and all(seconds >= 0 for seconds in medians.values())


def test_cpu_model_reads_the_model_name_and_falls_back_without_cpuinfo(tmp_path):
    """The model name comes from the kernel's cpuinfo; a host without one still gets a name."""
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9R14\nflags\t: fpu\n")
    assert cpu_model(str(cpuinfo)) == "AMD EPYC 9R14"
    assert cpu_model(str(tmp_path / "absent"))


def test_the_report_says_which_cpu_and_bfloat16_it_ran_on():
    """The description agrees with what refuses or allows backbone.dtype=bfloat16, and its line says it."""
    cpu = cpu_description()
    assert cpu["native_bf16"] == bf16_supported("cpu")
    assert cpu["vector_kernels"] in {"DEFAULT", "VSX", "Z VECTOR", "NO AVX", "AVX2", "AVX512", "SVE256"}
    line = cpu_line({"model": "X", "vector_kernels": "AVX2", "native_bf16": False, "amx": False})
    assert line == "CPU: X, vector kernels AVX2, native bfloat16 no, AMX no"


def test_a_failing_pipeline_child_raises_with_the_end_of_its_error():
    """What the bench runs as a user would (the default run, the Table 2 sweep) fails loudly."""
    with pytest.raises(RuntimeError, match=r"(?s)the default run failed \(no_such_key=1\).*no_such_key"):
        timed_pipeline(["no_such_key=1"], "the default run")


def test_the_default_run_line_gives_its_time_and_peak_or_says_how_to_measure_it():
    assert "not measured (bench.default_run.enabled=true runs it" in default_run_line({"default_run": None})
    line = default_run_line({"default_run": {"cold_s": 251.6, "peak_rss_mb": 1763.5}})
    assert line == "default run from an empty store (renders included): 252 s, peak RSS of its process 1764 MiB"
    assert default_run_line({"default_run": {"cold_s": 9.0, "peak_rss_mb": None}}).endswith("not readable here (no /proc)")


@pytest.mark.skipif(not onednn_linear_available(), reason="this torch build runs no oneDNN linear layers")
def test_the_flop_count_is_the_same_through_onednn_and_blas():
    """The FLOP counter counts oneDNN's linear layers as aten's addmm: the step's GFLOP (and the
    batching bound built on them) do not depend on the path the products take."""
    h, weight, bias = torch.randn(50, 24), torch.randn(40, 24), torch.randn(40)
    with torch.no_grad():
        through_onednn = _gflop(lambda: dense(h, weight, bias, True))
        through_blas = _gflop(lambda: dense(h, weight, bias, False))
    assert through_onednn == through_blas == pytest.approx(2 * 50 * 24 * 40 / 1e9)


@pytest.mark.skipif(not onednn_linear_available(), reason="this torch build has no oneDNN")
def test_the_flop_count_of_a_convolution_is_the_same_through_onednn():
    """The VAE's convolutions of one object call oneDNN's convolution directly, forward and
    input gradient; the counter counts them as torch's own convolution and its backward."""
    layer = Conv3d(4, 6, 3, padding=1).requires_grad_(False)
    h = torch.randn(1, 4, 5, 5, 5)

    def forward_and_input_gradient(onednn: bool) -> None:
        layer.onednn = onednn
        hs = h.clone().requires_grad_(True)
        layer(hs).sum().backward()

    through_onednn = _gflop(lambda: forward_and_input_gradient(True))
    through_torch = _gflop(lambda: forward_and_input_gradient(False))
    assert through_onednn == pytest.approx(through_torch) and through_torch == pytest.approx(2 * 2 * 125 * 6 * 4 * 27 / 1e9)


def test_the_matmul_ceiling_is_the_faster_path_and_the_report_names_both():
    """The bound's rate is the faster of the two paths; a build without oneDNN says so."""
    assert matmul_peak_gflop_per_s({"blas": 160.0, "onednn": 380.0}) == 380.0
    assert matmul_peak_gflop_per_s({"blas": 160.0, "onednn": None}) == 160.0
    assert "torch's BLAS 160 GFLOP/s, oneDNN 380 GFLOP/s" in matmul_line({"blas": 160.0, "onednn": 380.0})
    assert "oneDNN none in this torch build" in matmul_line({"blas": 160.0, "onednn": None})


@pytest.mark.parametrize("override, message", [
    ("bench.batches=[]", r"bench\.batches=\[\]: give at least one batch size"),
    ("bench.batches=[1,0]", r"bench\.batches=0: must be >= 1"),
    ("bench.repeats=0", r"bench\.repeats=0: must be >= 1"),
    ("bench.objects=0", r"bench\.objects=0: must be >= 1"),
    ("bench.method_steps=2.5", r"bench\.method_steps=2\.5: must be an integer"),
    ("bench.methods=[prior,nope]", r"bench\.methods='nope': no method config"),
    ("bench.table2.enabled=flase", r"bench\.table2\.enabled='flase': must be true or false"),
    ("bench.default_run.enabled=no", r"bench\.default_run\.enabled='no': must be true or false"),
])
def test_settings_the_benchmark_cannot_run_are_refused_naming_the_key(override, message):
    with pytest.raises(ValueError, match=message):
        check_bench(compose_config([override], name="bench").bench)
    check_bench(compose_config([], name="bench").bench)
