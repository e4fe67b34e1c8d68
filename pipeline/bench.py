"""`python -m pipeline.bench`: what guidance costs, measured on the embedded backbone.

Prints a table and writes outputs/bench/bench.{json,md}. Keys: step.<batch>.{unguided_s,
guided_s, floor_s, ratio, overhead_vs_floor, guided_gflop, guided_gflop_per_s, guided_op_shares}
(floor = one forward + backward of the velocity network and the decoder alone), energy_s and
energy_one_pass_s (the energy alone on fixed logits: in chunks of ``backbone.energy_chunk``
objects as the guided step computes it, and in one pass over the batch) and energy_torch_s (the
chunked energy through the PyTorch path), energy_share (the chunked energy over the guided step at
the largest batch), energy_share_one_pass and energy_share_torch, energy_chunk, energy_kernel
(``compiled`` or ``torch``: what ``backbone.energy_kernel`` ran),
batching_gain and batching_bound, matmul_gflop_per_s.{blas, onednn} (a 2048^2 fp32 matmul
through torch's BLAS and through oneDNN; the faster is the bound's rate), rays.{build_s, per_s},
score.per_object_s with a breakdown,
score.{kept_reference_per_object_s, kept_reference_perceptual_s} (the same with the GT's perceptual
features kept, as a sweep's later rows score), score.{perceptual_gflop, perceptual_floor_s} (the
perceptual networks' GFLOP per object and the seconds they need at least at the matmul rate),
methods.<name>.per_object_s, peak_rss_mb, the machine it ran on, cpu.{model, vector_kernels,
native_bf16, amx} (the CPU's name, the widest vector kernels torch dispatches to on it, and its
bfloat16 and AMX support), and bfloat16.{unguided_s, guided_s, speedup_unguided,
speedup_guided} at the largest batch (the same step under bfloat16 autocast, only where the
device computes bfloat16 natively; null otherwise), and with ``bench.table2.enabled=true`` table2.{cold_s, cached_s}: the
Table 2 sweep from an empty cache and then fully cached, as a user runs it, with
table2.cold_stages_s (each stage node's computing seconds summed over the cold sweep's jobs;
null otherwise), and with ``bench.default_run.enabled=true`` default_run.{cold_s, peak_rss_mb}:
the default run from an empty store, its wall seconds and its peak resident memory (MiB, as
peak_rss_mb; null otherwise).
The step measurements of every batch are timed in turns, so that their ratios (the batching
gain included) survive a host whose speed drifts between minutes.
"""
from __future__ import annotations

import functools
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from hydra.utils import instantiate

from pipeline.cache import write_report
from pipeline.config import high_water_mib, peak_memory_mib
from pipeline.experiment import Experiment
from pipeline.graph import NOVEL, RENDER, method_config, observation_graph
from pipeline.validate import bad_input_exits
from stages.align_score import perceptual_metric
from stages.backbones.base import Backbone, bf16_supported
from stages.backbones.tiny.model import dense, onednn_linear_available
from stages.datasets.meshing import load_mesh
from stages.decode import logits_to_mesh
from stages.inputs import object_inputs
from stages.methods.base import view_batch
from stages.methods.guided import GuidanceTrace, guided_velocity, ray_energy
from stages.methods.multiview import single_view
from stages.methods.ours import guidance_settings, kernel_factor, likelihood_of, likelihood_rays, observe
from stages.metrics.perceptual import PerceptualMetric, ReferenceFeatures
from stages.metrics.scoring import score_object

if TYPE_CHECKING:
    from stages.guidance.likelihoods import Likelihood
    from stages.guidance.ray_likelihood import BatchedRayObservations
    from stages.inputs import ObjectInputs


def _sync() -> None:
    """Wait for queued GPU work (timings on a CUDA device); nothing on a CPU."""
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def _median_time(fn, repeats: int) -> float:
    """Median wall seconds of ``fn`` over ``repeats`` calls after one untimed call."""
    return interleaved_medians({"call": fn}, repeats)["call"]


def interleaved_medians(calls: dict, repeats: int) -> dict:
    """Median wall seconds of each call, timed in turns (one of each per round, after one
    untimed round), so that a host whose speed drifts between minutes drifts under all of them
    alike and their ratios compare the calls rather than the moments they ran at."""
    for fn in calls.values():
        fn()
    times: dict = {name: [] for name in calls}
    for _ in range(repeats):
        for name, fn in calls.items():
            _sync()
            start = time.perf_counter()
            fn()
            _sync()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def step_calls(cfg: DictConfig, bb: Backbone, inputs: list[ObjectInputs],
               batch: int) -> dict[str, Callable[[], object]]:
    """The calls the bench times at ``batch`` objects: one sampling step unguided and guided,
    the floor, and the energy alone (chunked as the step computes it, and in one pass)."""
    objs = [inputs[i % len(inputs)] for i in range(batch)]
    cond = bb.condition(view_batch(objs, 0, False))
    interval = tuple(cfg.sampler.cfg_interval)
    base = single_view(bb, cond, cfg.sampler.cfg_strength, interval)
    likelihood = likelihood_of(cfg.guidance)
    obs = observe(likelihood, objs, bb)
    factor = kernel_factor(likelihood, cfg)
    energy = ray_energy(bb.decode_logits, obs, cfg.guidance.lambda_f, cfg.guidance.reduction, cfg.guidance.terms,
                        likelihood.grid_logits, cfg.backbone.energy_chunk, factor)
    guided = guided_velocity(base, energy, guidance_settings(cfg.guidance), GuidanceTrace())
    x = {"shape": torch.stack([o.noise for o in objs]).to(bb.device)}
    t = torch.tensor([0.3], device=bb.device)

    def unguided_step():
        with torch.no_grad():
            base(x, t, 0)

    def guided_step():
        with torch.no_grad():
            guided(x, t, 0)

    def floor():
        xs = x["shape"].detach().requires_grad_(True)
        v = base({"shape": xs}, t, 0)["shape"]
        logits = bb.decode_logits(xs + (1 - t) * v)
        torch.autograd.grad(logits.sum(), xs)

    logits = bb.decode_logits(x["shape"]).detach()
    return {"unguided_s": unguided_step, "guided_s": guided_step, "floor_s": floor,
            "energy_s": energy_alone(cfg, likelihood, obs, logits, cfg.backbone.energy_chunk, factor),
            "energy_one_pass_s": energy_alone(cfg, likelihood, obs, logits, 0, factor),
            "energy_torch_s": energy_alone(cfg, likelihood, obs, logits, cfg.backbone.energy_chunk, None)}


def step_costs(cfg: DictConfig, bb: Backbone, inputs: list[ObjectInputs], batches: list[int],
               repeats: int) -> dict[str, dict]:
    """Per batch: the medians of :func:`step_calls`, every batch's calls timed in turns (so the
    batching gain, too, compares batches rather than moments), their ratios, the guided step's
    GFLOP, rate and operator shares."""
    calls = {batch: step_calls(cfg, bb, inputs, batch) for batch in batches}
    medians = interleaved_medians({(batch, name): fn for batch, named in calls.items() for name, fn in named.items()},
                                  repeats)
    costs = {}
    for batch, named in calls.items():
        out = {name: medians[(batch, name)] for name in named}
        out["ratio"] = out["guided_s"] / out["unguided_s"]
        out["overhead_vs_floor"] = out["guided_s"] / out["floor_s"]
        out["guided_gflop"] = _gflop(named["guided_s"])
        out["guided_op_shares"] = op_shares(named["guided_s"])
        out["guided_gflop_per_s"] = out["guided_gflop"] / out["guided_s"]
        costs[str(batch)] = out
    return costs


def energy_alone(cfg: DictConfig, likelihood: Likelihood, obs: BatchedRayObservations,
                 logits: torch.Tensor, chunk: int, factor: int | None) -> Callable[[], torch.Tensor]:
    """A call computing the guided step's energy (:func:`ray_energy`, its decoder left out) and
    its gradient on fixed decoded ``logits``: in chunks of ``chunk`` objects as the step computes
    it (``backbone.energy_chunk``: each chunk's grids stay in the CPU's caches), or in one pass
    over the batch (0); with the compiled kernel on the lattice ``factor`` times finer, or the
    PyTorch path (None). Timed by the bench; all give the same gradient to float rounding."""
    energy = ray_energy(lambda lattice_input: lattice_input, obs, cfg.guidance.lambda_f, cfg.guidance.reduction,
                        cfg.guidance.terms, likelihood.grid_logits, chunk, factor)

    def run() -> torch.Tensor:
        lg = logits.clone().requires_grad_(True)
        total, _ = energy(lg)
        return torch.autograd.grad(total.sum(), lg)[0]

    return run


def _gflop(fn) -> float:
    """Matrix-multiply and convolution GFLOP of one call (torch's FLOP counter, taught oneDNN's
    linear layers and convolutions by :func:`_count_onednn_operators`; elementwise work such as
    norms and activations is not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    _count_onednn_operators()

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


@functools.lru_cache(maxsize=1)
def _count_onednn_operators() -> None:
    """Register the FLOPs of oneDNN's linear layer (2 x rows x inputs x outputs, as for addmm)
    and of its convolution called directly (the VAE's at batch 1, as for ``aten.convolution``)
    with torch's FLOP counter, which counts only aten's generic products otherwise."""
    if not onednn_linear_available():
        return
    from torch.utils.flop_counter import conv_flop_count, register_flop_formula

    @register_flop_formula(torch.ops.mkldnn._linear_pointwise)
    def _linear_flop(x_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
        return 2 * math.prod(x_shape[:-1]) * x_shape[-1] * w_shape[0]

    @register_flop_formula(torch.ops.aten.mkldnn_convolution)
    def _convolution_flop(x_shape, w_shape, *args, out_shape=None, **kwargs) -> int:
        return conv_flop_count(x_shape, w_shape, out_shape, transposed=False)


def matmul_rates(size: int = 2048, repeats: int = 5) -> dict[str, float | None]:
    """GFLOP/s of a large fp32 matrix multiply on this machine through torch's BLAS (``a @ b``)
    and through oneDNN (the linear layers' path under ``backbone.cpu_matmul=auto``; None where
    this torch build has none). They differ by up to 2.3x: MKL, torch's BLAS on x86, runs
    without AVX-512 on AMD CPUs, oneDNN's kernels do not ask the vendor."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    flop = 2 * size ** 3 / 1e9
    rates: dict[str, float | None] = {"blas": flop / _median_time(lambda: a @ b, repeats), "onednn": None}
    if onednn_linear_available():
        weight = b.t().contiguous()
        with torch.no_grad():
            rates["onednn"] = flop / _median_time(lambda: dense(a, weight, None, onednn=True), repeats)
    return rates


def matmul_peak_gflop_per_s(rates: dict[str, float | None]) -> float:
    """The faster of :func:`matmul_rates`: the practical compute ceiling that the batching gain
    and the perceptual networks' floor are measured against (oneDNN also runs the convolutions)."""
    return max(rate for rate in rates.values() if rate is not None)


def matmul_line(rates: dict[str, float | None]) -> str:
    """The report's line for :func:`matmul_rates`."""
    onednn = "none in this torch build" if rates["onednn"] is None else f"{rates['onednn']:.0f} GFLOP/s"
    return (f"2048^2 fp32 matmul: torch's BLAS {rates['blas']:.0f} GFLOP/s, oneDNN {onednn} "
            "(backbone.cpu_matmul=auto runs the velocity network's linear layers through oneDNN where it has one)")


def _op_category(name: str) -> str:
    """Which kind of work an aten operator is, for the profile of a guided step."""
    if "scaled_dot_product" in name or "attention" in name:
        return "attention"
    products = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "mkldnn::_linear_pointwise")
    if name in products or "convolution" in name:
        return "matmul_conv"
    if name in ("aten::copy_", "aten::fill_", "aten::zero_", "aten::clone", "aten::cat", "aten::contiguous"):
        return "copies"
    return "elementwise_norm"


def op_shares(fn: Callable[[], object], repeats: int = 3) -> dict[str, float]:
    """Share of the self CPU time of aten (and oneDNN) operators per kind (matmul/conv, attention,
    elementwise and norms, copies) over ``repeats`` calls under torch's profiler: what the
    time goes to, hence what a larger batch can and cannot amortise."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(repeats):
            fn()
    totals: dict[str, float] = {}
    for event in prof.key_averages():
        if event.key.startswith(("aten::", "mkldnn::")):
            kind = _op_category(event.key)
            totals[kind] = totals.get(kind, 0.0) + event.self_cpu_time_total
    whole = sum(totals.values()) or 1.0
    return {kind: value / whole for kind, value in sorted(totals.items())}


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name as the kernel reports it (``platform.processor()`` or the
    architecture where there is no ``/proc/cpuinfo``)."""
    try:
        for line in Path(cpuinfo).read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_description() -> dict:
    """What of the CPU a timing depends on: its model, the widest vector kernels torch dispatches
    to (``DEFAULT``, ``AVX2``, ``AVX512``, ...), and whether it computes bfloat16 natively and has
    AMX tiles. Two 2-core hosts named alike ran Table 2 in 407 and 578-759 s (docs/benchmarks.md),
    so a report that does not say which CPU it ran on cannot be compared with another."""
    return {"model": cpu_model(), "vector_kernels": torch.backends.cpu.get_cpu_capability(),
            "native_bf16": bf16_supported("cpu"), "amx": bool(torch.cpu._is_amx_tile_supported())}


def cpu_line(cpu: dict) -> str:
    """The report's line for :func:`cpu_description`."""
    return (f"CPU: {cpu['model']}, vector kernels {cpu['vector_kernels']}, native bfloat16 "
            f"{'yes' if cpu['native_bf16'] else 'no'}, AMX {'yes' if cpu['amx'] else 'no'}")


def batching_bound(step: dict, peak: float) -> dict:
    """What the batching gain could be at best: the largest batch's FLOPs per object at the
    machine's matmul rate, over the batch-1 time per object."""
    sizes = sorted(step, key=int)
    one, big = step[sizes[0]], step[sizes[-1]]
    per_object_floor = big["guided_gflop"] / int(sizes[-1]) / peak
    return {"matmul_peak_gflop_per_s": peak, "best_possible_gain": per_object_floor / (one["guided_s"] / int(sizes[0]))}


def ray_build(experiment: Experiment, inputs: list[ObjectInputs]) -> dict:
    """Building the configured likelihood's observations of one object (the level's views): the
    observations stage's work, done once per object and level."""
    likelihood, resolution = likelihood_of(experiment.cfg.guidance), experiment.context.backbone.grid_resolution
    rays = likelihood_rays(inputs[0].rays)
    seconds = _median_time(lambda: likelihood.observe(rays, resolution), 3)
    return {"build_s": seconds, "per_s": 1.0 / seconds, "rays": int(rays.points.shape[0])}


def _metric_with_kept_reference(perceptual: PerceptualMetric, gt_views) -> PerceptualMetric:
    """A metric like ``perceptual`` whose store of its own already keeps ``gt_views``' features,
    as a sweep's third row finds them (a first run notes the views, a second keeps them)."""
    references = ReferenceFeatures()

    def run() -> PerceptualMetric:
        return PerceptualMetric(net=perceptual.net, fallback_net=perceptual.fallback_net, device=perceptual.device,
                                reference_mb=math.inf, references=references)

    for _ in range(2):
        run().compare(gt_views, gt_views)
    return run()


def score_cost(experiment: Experiment, inputs: list[ObjectInputs], peak_gflop_per_s: float) -> dict:
    """Scoring time per object (prior samples of the first objects), with its breakdown; the GT's
    novel views come from the novel-views stage, as in the pipeline. Also the same scoring with
    the GT's perceptual features kept (what a sweep's later rows pay, measured on a store of
    its own holding one object at a time), and the perceptual networks' GFLOP for one object's
    view pairs and the seconds they take at least at the machine's matmul rate: the floor under
    the perceptual part of scoring."""
    cfg, bb = experiment.cfg, experiment.context.backbone
    prior = instantiate(method_config(cfg.summary.baseline))
    latents, _ = prior.sample(bb, inputs, OmegaConf.merge(cfg, {"sampler": {"steps": 10}}), False)
    with torch.no_grad():
        logits = bb.decode_logits(latents).numpy()
    perceptual = perceptual_metric(experiment.context)
    parts: dict[str, list[float]] = {}
    totals, kept_totals, kept_perceptual = [], [], []
    ex = experiment.executor
    for i, lg in enumerate(logits):
        views, novel = ex.artifact(RENDER, i), ex.artifact(NOVEL, i)
        mesh, gt_mesh = logits_to_mesh(lg), load_mesh(views.gt_path)

        def score(metric: PerceptualMetric):
            return score_object(mesh, gt_mesh, novel.cameras, num_points=cfg.score.num_points,
                                icp=OmegaConf.to_container(cfg.score.icp), chamfer=OmegaConf.to_container(cfg.score.chamfer),
                                perceptual=metric, figure_views=0, gt_views=novel.gt_views)

        start = time.perf_counter()
        res = score(perceptual)
        totals.append(time.perf_counter() - start)
        for k, v in res.metrics.items():
            if k.startswith("time_"):
                parts.setdefault(k[5:], []).append(v)
        metric = _metric_with_kept_reference(perceptual, novel.gt_views)
        start = time.perf_counter()
        kept_perceptual.append(score(metric).metrics["time_perceptual_s"])
        kept_totals.append(time.perf_counter() - start)
    gt_views = ex.artifact(NOVEL, 0).gt_views  # the networks' work does not depend on what the images show
    plain = PerceptualMetric(net=perceptual.net, fallback_net=perceptual.fallback_net, device=perceptual.device)
    perceptual_gflop = _gflop(lambda: plain.compare(gt_views, gt_views))
    return {"per_object_s": statistics.mean(totals), "breakdown": {k: statistics.mean(v) for k, v in parts.items()},
            "kept_reference_per_object_s": statistics.mean(kept_totals),
            "kept_reference_perceptual_s": statistics.mean(kept_perceptual),
            "perceptual": perceptual.describe(), "perceptual_gflop": perceptual_gflop,
            "perceptual_floor_s": perceptual_gflop / peak_gflop_per_s}


def method_costs(experiment: Experiment, inputs: list[ObjectInputs], steps: int, names: list[str]) -> dict:
    """Seconds per object of each method for a batch of ``len(inputs)`` objects."""
    cfg = OmegaConf.merge(experiment.cfg, {"sampler": {"steps": steps}})
    out = {}
    for name in names:
        method = instantiate(method_config(name))
        start = time.perf_counter()
        method.sample(experiment.context.backbone, inputs, cfg, False)
        out[name] = {"per_object_s": (time.perf_counter() - start) / len(inputs),
                     "steps": steps if method.uses_steps() else int(method.steps) - int(method.start_index)}
    return out


def bfloat16_costs(cfg: DictConfig, inputs: list[ObjectInputs], batch: int, repeats: int, float32: dict) -> dict | None:
    """The step at ``batch`` with the backbone under bfloat16 autocast, beside ``float32`` (that
    step's costs); None unless the configured backbone runs float32 on a device with native bf16."""
    if OmegaConf.select(cfg, "backbone.dtype") != "float32" or not bf16_supported(cfg.backbone.device):
        return None
    backbone = instantiate(cfg.backbone, dtype="bfloat16").load()
    step = step_costs(cfg, backbone, inputs, [batch], repeats)[str(batch)]
    return {"unguided_s": step["unguided_s"], "guided_s": step["guided_s"],
            "speedup_unguided": float32["unguided_s"] / step["unguided_s"],
            "speedup_guided": float32["guided_s"] / step["guided_s"]}


def table2_times(cfg: DictConfig) -> dict | None:
    """Wall seconds of the Table 2 sweep (``+ablation=table2 -m``, plus ``bench.table2.overrides``)
    from an empty cache, renders included, then fully cached: subprocesses in a fresh temporary
    store, its own MLflow store included; None unless ``bench.table2.enabled``."""
    if not cfg.bench.table2.enabled:
        return None
    times = {}
    with tempfile.TemporaryDirectory(prefix="obsguide-table2-") as store:
        args = ["+ablation=table2", *cfg.bench.table2.overrides, f"paths.outputs={store}", "-m"]
        for name in ("cold_s", "cached_s"):
            times[name], _ = timed_pipeline(args, "the Table 2 sweep")
            if name == "cold_s":
                times["cold_stages_s"] = _sweep_stage_seconds(store)
    return times


def default_run_cost(cfg: DictConfig) -> dict | None:
    """The default run as a user's first one (``python -m pipeline`` plus
    ``bench.default_run.overrides``, in a fresh temporary store, renders included): its wall
    seconds and the peak resident memory of its process in MiB (``cold_s``, ``peak_rss_mb``;
    its rendering worker, a few hundred MiB, apart), which the benchmark's own peak does not
    show; None unless ``bench.default_run.enabled``."""
    if not cfg.bench.default_run.enabled:
        return None
    with tempfile.TemporaryDirectory(prefix="obsguide-default-") as store:
        seconds, peak = timed_pipeline([*cfg.bench.default_run.overrides, f"paths.outputs={store}"], "the default run")
    return {"cold_s": seconds, "peak_rss_mb": peak}


def timed_pipeline(args: list[str], what: str, poll_s: float = 0.1) -> tuple[float, float | None]:
    """Wall seconds and peak resident memory (MiB) of ``python -m pipeline *args`` run in the
    repository, without the caller's MLFLOW_TRACKING_URI (so it tracks into its own store).

    The peak is the child's VmHWM read every ``poll_s`` while it runs (None without /proc): its
    own high-water mark, whereas its ``ru_maxrss`` would start at this large process's resident
    size, which the kernel carries over into a forked child at exec. Raises RuntimeError with the
    end of its stderr when it fails."""
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    peak = None
    with tempfile.TemporaryFile(mode="w+") as stderr:
        start = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "pipeline", *args], cwd=Path(__file__).resolve().parents[1],
                                env=env, stdout=subprocess.DEVNULL, stderr=stderr, text=True)
        while proc.poll() is None:
            seen = high_water_mib(proc.pid)
            if seen is not None:
                peak = max(seen, peak or 0.0)
            time.sleep(poll_s)
        seconds = time.perf_counter() - start
        if proc.returncode != 0:
            stderr.seek(0)
            raise RuntimeError(f"{what} failed ({' '.join(args)}): {stderr.read()[-2000:]}")
    return seconds, peak


def _sweep_stage_seconds(store: str) -> dict[str, float]:
    """Where a sweep's time went: each stage node's computing seconds (its jobs' `seconds.<node>`
    metrics) summed over the Table 2 jobs of the store's MLflow store, largest first."""
    from pipeline.report import latest_runs
    from pipeline.tracking import default_tracking_uri

    frame = latest_runs(default_tracking_uri(store), "table2")
    prefix = "metrics.seconds."
    totals = {c.removeprefix(prefix): float(frame[c].sum()) for c in frame.columns if c.startswith(prefix)}
    return dict(sorted(totals.items(), key=lambda kv: -kv[1]))


def _table2_line(result: dict) -> str:
    t = result.get("table2")
    if t is None:
        return "Table 2 sweep: not timed (bench.table2.enabled=true times it, about 13 minutes on 2 cores)"
    stages = ", ".join(f"{name} {sec:.0f}" for name, sec in t["cold_stages_s"].items() if sec >= 0.5)
    return (f"Table 2 sweep: {t['cold_s']:.0f} s from an empty cache (renders included), {t['cached_s']:.1f} s fully "
            f"cached; the cold sweep's stage seconds summed over its jobs: {stages}")


def default_run_line(result: dict) -> str:
    """The report's line on the default run from an empty store (or how to measure it)."""
    run = result.get("default_run")
    if run is None:
        return ("default run from an empty store: not measured (bench.default_run.enabled=true runs it, about 4 minutes "
                "on 2 cores)")
    peak = "not readable here (no /proc)" if run["peak_rss_mb"] is None else f"{run['peak_rss_mb']:.0f} MiB"
    return f"default run from an empty store (renders included): {run['cold_s']:.0f} s, peak RSS of its process {peak}"


def _bfloat16_line(result: dict) -> str:
    bf = result.get("bfloat16")
    if bf is None:
        return "bfloat16 autocast: not measured (the backbone is not float32, or the device has no native bfloat16)"
    return (f"bfloat16 autocast at batch {max(map(int, result['step']))} (`backbone.dtype=bfloat16`, not the default: "
            f"samples move): guided step {bf['guided_s']:.4f} s ({bf['speedup_guided']:.2f}x faster than float32), "
            f"unguided {bf['unguided_s']:.4f} s ({bf['speedup_unguided']:.2f}x)")


def to_markdown(result: dict) -> str:
    """The benchmark as Markdown tables."""
    lines = [f"Machine: {result['machine']}", "", cpu_line(result["cpu"]), "",
             "| batch | unguided s | guided s | floor s | guided/unguided | guided/floor | guided GFLOP/s |",
             "|---|---|---|---|---|---|---|"]
    for b, s in result["step"].items():
        lines.append(f"| {b} | {s['unguided_s']:.4f} | {s['guided_s']:.4f} | {s['floor_s']:.4f} | {s['ratio']:.2f} | "
                     f"{s['overhead_vs_floor']:.2f} | {s['guided_gflop_per_s']:.0f} |")
    bound = result["batching_bound"]
    kinds = sorted({k for st in result["step"].values() for k in st["guided_op_shares"]})
    chunk = result["energy_chunk"]
    how = f"in chunks of {chunk} objects, as the step computes it" if chunk else "in one pass"
    lines += ["", f"energy share of a guided step: {result['energy_share']:.3f} (the energy alone {how}, "
              f"{result['energy_kernel']} kernel; in one pass over the batch: {result['energy_share_one_pass']:.3f}; "
              f"the PyTorch path {how}: {result['energy_share_torch']:.3f})",
              f"ray build (5 views 256x256, {result['rays']['rays']} rays): {result['rays']['build_s']:.3f} s",
              f"score per object: {result['score']['per_object_s']:.2f} s "
              f"({', '.join(f'{k} {v:.2f}' for k, v in result['score']['breakdown'].items())}); "
              f"{result['score']['kept_reference_per_object_s']:.2f} s with the GT's perceptual features kept, as in a "
              f"sweep's later rows (perceptual_s {result['score']['kept_reference_perceptual_s']:.2f})",
              f"perceptual networks per object: {result['score']['perceptual_gflop']:.0f} GFLOP, at least "
              f"{result['score']['perceptual_floor_s']:.2f} s at the matmul rate below",
              f"per-object batch-30 vs batch-1 step time: {result['batching_gain']:.3f} (best possible at the "
              f"{bound['matmul_peak_gflop_per_s']:.0f} GFLOP/s of a 2048^2 fp32 matmul: {bound['best_possible_gain']:.3f})",
              matmul_line(result["matmul_gflop_per_s"]),
              _bfloat16_line(result), _table2_line(result), default_run_line(result),
              "", "Share of a guided step's operator time by kind (torch profiler, self time of aten ops):", "",
              "| batch | " + " | ".join(kinds) + " |", "|---|" + "---|" * len(kinds)]
    lines += [f"| {b} | " + " | ".join(f"{st['guided_op_shares'].get(k, 0.0):.2f}" for k in kinds) + " |"
              for b, st in result["step"].items()]
    lines += ["",
              "| method | s / object | steps |", "|---|---|---|"]
    lines += [f"| {k} | {v['per_object_s']:.2f} | {v['steps']} |" for k, v in result["methods"].items()]
    lines += ["", f"peak RSS of the benchmark process: {result['peak_rss_mb']:.0f} MiB"]
    return "\n".join(lines) + "\n"


def check_bench(bench: DictConfig) -> None:
    """Refuse, before any measurement, settings the benchmark cannot run: batch sizes, rounds,
    objects and steps below 1, a method without a config, a switch that is not true or false."""
    from pipeline.validate import ConfigError, check_number, check_switch

    if not bench.batches:
        raise ConfigError("bench.batches=[]: give at least one batch size")
    for size in bench.batches:
        check_number("bench.batches", size, 1, integer=True)
    for key in ("repeats", "objects", "method_steps"):
        check_number(f"bench.{key}", bench[key], 1, integer=True)
    for name in bench.methods:
        method_config(name, key="bench.methods")
    for part in ("table2", "default_run"):
        check_switch(f"bench.{part}.enabled", bench[part].enabled)


@hydra.main(config_path="../conf", config_name="bench", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Run every measurement and write the report."""
    with bad_input_exits():
        check_bench(cfg.bench)
        torch.set_num_threads(cfg.threads)
        experiment = Experiment(cfg, progress=False, graph=observation_graph())
    ex = experiment.executor
    ex.run()
    bb = experiment.context.backbone
    subset = experiment.objects[: cfg.bench.objects]
    inputs = [object_inputs(cfg, o.object_id, ex.artifact(RENDER, i), bb, cfg.observability.num_views, True)
              for i, o in enumerate(subset)]
    result_rays = ray_build(experiment, inputs)
    likelihood = likelihood_of(cfg.guidance)
    for inp in inputs:
        inp.observations = likelihood.observe(likelihood_rays(inp.rays), bb.grid_resolution)
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
                         f"{cfg.threads} threads", "cpu": cpu_description()}
    result["step"] = step_costs(cfg, bb, inputs, list(cfg.bench.batches), cfg.bench.repeats)
    big = result["step"][str(max(cfg.bench.batches))]
    result["energy_share"] = big["energy_s"] / big["guided_s"]
    result["energy_share_one_pass"] = big["energy_one_pass_s"] / big["guided_s"]
    result["energy_chunk"] = cfg.backbone.energy_chunk
    result["energy_kernel"] = "compiled" if kernel_factor(likelihood, cfg) is not None else "torch"
    result["energy_share_torch"] = big["energy_torch_s"] / big["guided_s"]
    one = result["step"][str(min(cfg.bench.batches))]
    result["batching_gain"] = (big["guided_s"] / max(cfg.bench.batches)) / one["guided_s"]
    result["matmul_gflop_per_s"] = matmul_rates()
    peak = matmul_peak_gflop_per_s(result["matmul_gflop_per_s"])
    result["batching_bound"] = batching_bound(result["step"], peak)
    result["bfloat16"] = bfloat16_costs(cfg, inputs, max(cfg.bench.batches), cfg.bench.repeats, big)
    result["rays"] = result_rays
    result["score"] = score_cost(experiment, inputs, peak)
    result["methods"] = method_costs(experiment, inputs, cfg.bench.method_steps, list(cfg.bench.methods))
    result["peak_rss_mb"] = peak_memory_mib()
    result["table2"] = table2_times(cfg)
    result["default_run"] = default_run_cost(cfg)
    md = to_markdown(result)
    write_report(Path(cfg.paths.outputs) / "bench", "bench", result, md)
    print(md)


if __name__ == "__main__":
    main()
