"""The sub-voxel energy in one compiled pass on CPU (``kernels/lattice_energy.c``).

The PyTorch path of a guided step's energy upsamples the decoder's (B, R, R, R) logits onto the
lattice, then runs softplus, sigmoid, products and sums over it, forward and backward: about ten
passes over a lattice 8 times the grid, and half of the energy's time in softplus and sigmoid
alone (docs/benchmarks.md). The kernel computes each lattice row from the logits (interpolated
once along the last axis), its softplus and sigmoid from one exponential, the free term's sum
and the gradient's adjoint in the same pass, without storing the lattice; the hits' terms in
blocks whose transcendentals run as one vector loop. It gives the energy and its gradient of
:func:`stages.guidance.ray_likelihood.ray_nll_terms` over
:func:`stages.guidance.upsample.upsample_trilinear` to float rounding
(``tests/guidance/test_lattice_kernel.py``).

The library is compiled on first use with the system's C compiler into
``$OBSGUIDE_KERNEL_DIR`` (default ``~/.cache/obsguide/kernels``), under a name derived from the
source, the flags and the compiler's version, and written atomically; later processes load it.
``backbone.energy_kernel`` chooses: ``auto`` (the kernel where it applies and builds, else the
PyTorch path, said once in the log), ``compiled`` (refuse to run without it) or ``torch``. It
applies to CPU float32 logits of observations in the dense layout.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from stages.guidance.ray_likelihood import BatchedRayObservations

if TYPE_CHECKING:
    from torch.autograd.function import FunctionCtx

    from stages.guidance.ray_likelihood import Observations

ENERGY_KERNELS = ("auto", "compiled", "torch")
SOURCE = Path(__file__).with_name("kernels") / "lattice_energy.c"
BASE_FLAGS = ("-O3", "-fopenmp", "-fno-math-errno", "-fno-trapping-math", "-shared", "-fPIC")
"""No -ffast-math: NaN and inf keep their IEEE meaning, so a non-finite logit gives a
non-finite energy (the guided sampler's fallback); -fno-trapping-math lets GCC call glibc's
vector exp and log1p in the row loop."""

log = logging.getLogger(__name__)


class KernelUnavailable(RuntimeError):
    """The compiled energy cannot be built or loaded on this machine (the message says why)."""


def _compiler() -> str:
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not compiler:
        raise KernelUnavailable("no C compiler found (set CC, or install gcc)")
    return compiler


AVX512_FLAGS = ("-mavx512f", "-mavx512dq", "-mavx512vl", "-mfma", "-mprefer-vector-width=512")
"""The kernel's AVX-512 build (where PyTorch dispatches to AVX-512): 16 lanes a row step and
glibc's 16-lane exp and log1p; the energy alone 1.14x faster than the AVX2 build at batch 30
on a 2-core AMD EPYC, the same gradient to the bit (docs/benchmarks.md, 0.8.4)."""


def _flag_sets() -> list[tuple[list[str], list[str]]]:
    """(compile flags, libraries) to try in turn: with this CPU's widest vector instructions
    (what PyTorch itself dispatches to: AVX-512, else AVX2) and glibc's vector math, then
    narrower, then plain."""
    plain = (list(BASE_FLAGS), ["-lm"])
    capability = torch.backends.cpu.get_cpu_capability()
    if capability not in ("AVX2", "AVX512") or platform.system() != "Linux":
        return [plain]
    vector = {"AVX512": [*BASE_FLAGS, *AVX512_FLAGS, "-DOBSGUIDE_LIBMVEC"],
              "AVX2": [*BASE_FLAGS, "-mavx2", "-mfma", "-DOBSGUIDE_LIBMVEC"]}
    widths = ["AVX512", "AVX2"] if capability == "AVX512" else ["AVX2"]
    return [*((vector[w], ["-lmvec", "-lm"]) for w in widths), plain]


def _build(compiler: str, flags: list[str], libraries: list[str], target: Path) -> None:
    """Compile the kernel into ``target`` through a temporary file in its folder (atomic)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        done = subprocess.run([compiler, *flags, str(SOURCE), "-o", tmp, *libraries], capture_output=True, text=True)
        if done.returncode != 0:
            raise KernelUnavailable(f"{compiler} failed: {done.stderr.strip()[-400:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _library_path(compiler: str, flags: list[str]) -> Path:
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True).stdout
    key = hashlib.sha256("\0".join([SOURCE.read_text(), version, *flags]).encode()).hexdigest()[:16]
    root = Path(os.environ.get("OBSGUIDE_KERNEL_DIR", Path.home() / ".cache" / "obsguide" / "kernels"))
    return root / f"lattice_energy-{key}.so"


def load_library() -> ctypes.CDLL:
    """The compiled kernel (built on first use; see the module docstring). Raises
    KernelUnavailable with the reason when it cannot be built or loaded (tried once per process)."""
    lib, reason = _loaded()
    if lib is None:
        raise KernelUnavailable(reason)
    return lib


@lru_cache(maxsize=1)
def _loaded() -> tuple[ctypes.CDLL | None, str]:
    try:
        return _build_and_load(), ""
    except KernelUnavailable as exc:
        return None, str(exc)


def _build_and_load() -> ctypes.CDLL:
    compiler, reasons = _compiler(), []
    for flags, libraries in _flag_sets():
        try:
            path = _library_path(compiler, flags + libraries)
            if not path.exists():
                _build(compiler, flags, libraries, path)
            lib = ctypes.CDLL(str(path))
        except (KernelUnavailable, OSError) as exc:
            reasons.append(str(exc))
            continue
        lib.lattice_energy.restype = ctypes.c_int
        return lib
    raise KernelUnavailable("; ".join(reasons))


def kernel_status() -> str | None:
    """None when the compiled kernel loads, else the reason it does not."""
    lib, reason = _loaded()
    return None if lib is not None else reason


def applies(logits: torch.Tensor, obs: Observations) -> bool:
    """Whether the kernel computes this energy: CPU float32 logits, dense-layout observations."""
    return (isinstance(obs, BatchedRayObservations) and obs.dense_free is not None
            and logits.device.type == "cpu" and logits.dtype == torch.float32)


def _pointer(tensor: torch.Tensor) -> ctypes.c_void_p:
    return ctypes.c_void_p(tensor.data_ptr())


def lattice_sums(logits: torch.Tensor, factor: int, obs: BatchedRayObservations, w_occ: torch.Tensor,
                 w_free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unreduced occupancy and free sums (B,) float64 of the lattice ``factor`` times finer than
    the (B, R, R, R) logits, and the gradient (B, R, R, R) of sum_b w_occ[b] occ[b] + w_free[b] free[b]."""
    batch, r = logits.shape[0], logits.shape[-1]
    n = r * factor
    x = logits.detach().contiguous()
    free = obs.dense_free.contiguous()
    if free.dtype != torch.float32 or free.shape != (batch, n ** 3):
        raise ValueError(f"dense free counts {tuple(free.shape)} {free.dtype} do not fit a lattice of {n}^3 "
                         f"for logits {tuple(logits.shape)}")
    hit_voxel, hit_count = obs.hit_voxel.contiguous(), obs.hit_count.to(torch.float32).contiguous()
    w_occ, w_free = (w.detach().to(torch.float32).contiguous() for w in (w_occ, w_free))
    occ, free_sum = torch.zeros(batch, dtype=torch.float64), torch.zeros(batch, dtype=torch.float64)
    grad = torch.empty_like(x)
    planes = torch.empty(batch * n * r * r, dtype=torch.float32)
    partial = torch.empty(batch * n, dtype=torch.float64)
    along_last_axis = torch.empty(batch * r * r * n, dtype=torch.float32)
    status = load_library().lattice_energy(
        _pointer(x), batch, r, factor, _pointer(free), _pointer(hit_voxel), _pointer(hit_count), hit_voxel.shape[1],
        _pointer(w_occ), _pointer(w_free), _pointer(occ), _pointer(free_sum), _pointer(grad), _pointer(planes),
        _pointer(partial), _pointer(along_last_axis), torch.get_num_threads())
    if status != 0:
        raise MemoryError("lattice_energy could not allocate its axis tables or its threads' scratch")
    return occ, free_sum, grad


class LatticeEnergy(torch.autograd.Function):
    """total = w_occ * occupancy + w_free * free per sample, differentiable in the logits; the
    gradient is the kernel's, computed in the forward and scaled by the incoming gradient."""

    @staticmethod
    def forward(ctx: FunctionCtx, logits: torch.Tensor, factor: int, obs: BatchedRayObservations, w_occ: torch.Tensor,
                w_free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(total, occupancy, free), each (B,) in the logits' dtype; occupancy and free unweighted."""
        occ, free, grad = lattice_sums(logits, factor, obs, w_occ, w_free)
        occ, free = occ.to(logits.dtype), free.to(logits.dtype)
        ctx.save_for_backward(grad)
        ctx.mark_non_differentiable(occ, free)
        return w_occ * occ + w_free * free, occ, free

    @staticmethod
    def backward(ctx: FunctionCtx, grad_total: torch.Tensor, _occ: torch.Tensor, _free: torch.Tensor
                 ) -> tuple[torch.Tensor, None, None, None, None]:
        """The kernel's gradient scaled per sample."""
        grad, = ctx.saved_tensors
        return grad * grad_total.reshape(-1, 1, 1, 1), None, None, None, None


def lattice_energy(logits: torch.Tensor, factor: int, obs: BatchedRayObservations, w_occ: torch.Tensor,
                   w_free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:class:`LatticeEnergy` applied: (total, occupancy, free) per sample, total differentiable."""
    return LatticeEnergy.apply(logits, factor, obs, w_occ, w_free)


def use_kernel(choice: str, device: str = "cpu") -> bool:
    """Whether ``backbone.energy_kernel`` = choice runs the compiled kernel for a backbone on
    ``device``: never off the CPU (nothing is built there); ``compiled`` raises
    KernelUnavailable when it cannot run; ``auto`` says once why it falls back."""
    if choice not in ENERGY_KERNELS:
        raise ValueError(f"energy_kernel must be one of {ENERGY_KERNELS}, got {choice!r}")
    on_cpu = torch.device(device).type == "cpu"
    if choice == "compiled" and not on_cpu:
        raise KernelUnavailable(f"the compiled kernel runs on CPU logits only, and the backbone runs on {device}")
    if choice == "torch" or not on_cpu:
        return False
    if choice == "compiled":
        load_library()
        return True
    reason = kernel_status()
    if reason is not None:
        _say_fallback(reason)
    return reason is None


@lru_cache(maxsize=1)
def _say_fallback(reason: str) -> None:
    log.warning("energy: the compiled sub-voxel kernel is unavailable (%s); using the PyTorch path", reason)
