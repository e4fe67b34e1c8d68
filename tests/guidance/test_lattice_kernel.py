"""The compiled sub-voxel energy equals the PyTorch path, and is chosen as configured."""
from __future__ import annotations

import shutil

import pytest
import torch

from stages.guidance import lattice_kernel
from stages.guidance.lattice_kernel import KernelUnavailable, lattice_energy, use_kernel
from stages.guidance.likelihoods import Rays, SubvoxelLikelihood
from stages.guidance.ray_likelihood import BatchedRayObservations, DenseRayNLL, RayObservations
from stages.guidance.upsample import upsample_trilinear
from stages.methods.guided import ray_energy
from tests.guidance.test_ray_likelihood import random_rays

pytestmark = pytest.mark.skipif(lattice_kernel.kernel_status() is not None and shutil.which("cc") is None,
                                reason="no C compiler on this machine: the PyTorch path runs instead")


def _dense(batch: int, resolution: int, factor: int, hits: int, seed: int) -> BatchedRayObservations:
    """Random dense-layout observations on the lattice: free counts on 60 % of the cells, hit
    lists padded with count-0 entries."""
    g = torch.Generator().manual_seed(seed)
    cells = (resolution * factor) ** 3
    free = (torch.rand(batch, cells, generator=g) < 0.6) * torch.randint(1, 4, (batch, cells), generator=g) / factor
    voxel = torch.randint(0, cells, (batch, hits), generator=g)
    count = torch.randint(0, 3, (batch, hits), generator=g).float()
    ones = torch.ones(batch)
    return BatchedRayObservations(None, None, None, None, ones, ones, ones, resolution * factor, free.float(),
                                  voxel, count)


def _torch_path(logits: torch.Tensor, factor: int, obs: BatchedRayObservations, w_occ: torch.Tensor,
                w_free: torch.Tensor) -> tuple[torch.Tensor, ...]:
    lg = logits.clone().requires_grad_(True)
    lattice = upsample_trilinear(lg, factor) if factor > 1 else lg
    occ, free = DenseRayNLL.apply(lattice.reshape(lg.shape[0], -1), obs.dense_free, obs.hit_voxel, obs.hit_count)
    total = w_occ * occ + w_free * free
    grad, = torch.autograd.grad(total.sum(), lg)
    return total.detach(), occ.detach(), free.detach(), grad


@pytest.mark.parametrize("factor,resolution", [(1, 7), (2, 8), (3, 5)])
def test_energy_and_gradient_equal_the_pytorch_path(factor: int, resolution: int) -> None:
    """Totals, both terms and the gradient of the weighted total, for the voxel grid itself
    (factor 1), the default half-voxel lattice and an odd factor (a phase with no neighbour)."""
    g = torch.Generator().manual_seed(factor)
    logits = torch.randn(3, resolution, resolution, resolution, generator=g) * 4
    obs = _dense(3, resolution, factor, 50, factor)
    w_occ, w_free = torch.rand(3, generator=g), torch.rand(3, generator=g)
    lg = logits.clone().requires_grad_(True)
    total, occ, free = lattice_energy(lg, factor, obs, w_occ, w_free)
    grad, = torch.autograd.grad((total * torch.tensor([1.0, -2.0, 0.5])).sum(), lg)
    ref_total, ref_occ, ref_free, _ = _torch_path(logits, factor, obs, w_occ, w_free)
    _, _, _, ref_grad = _torch_path(logits, factor, obs, w_occ * torch.tensor([1.0, -2.0, 0.5]),
                                    w_free * torch.tensor([1.0, -2.0, 0.5]))
    for got, want in ((total, ref_total), (occ, ref_occ), (free, ref_free), (grad, ref_grad)):
        torch.testing.assert_close(got.detach(), want, rtol=2e-5, atol=2e-5 * float(want.abs().max()))


def test_hit_lists_longer_than_a_block_equal_the_pytorch_path() -> None:
    """The kernel gathers hits in blocks: several full blocks, a partial one, count-0 entries
    inside the list and a padded end give the PyTorch path's occupancy term and gradient."""
    g = torch.Generator().manual_seed(7)
    logits = torch.randn(2, 6, 6, 6, generator=g) * 4
    obs = _dense(2, 6, 2, 150, 7)
    obs.hit_count[0, 100:] = 0.0
    w_occ, w_free = torch.rand(2, generator=g) + 0.5, torch.zeros(2)
    lg = logits.clone().requires_grad_(True)
    total, occ, _ = lattice_energy(lg, 2, obs, w_occ, w_free)
    grad, = torch.autograd.grad(total.sum(), lg)
    ref_total, ref_occ, _, ref_grad = _torch_path(logits, 2, obs, w_occ, w_free)
    for got, want in ((total, ref_total), (occ, ref_occ), (grad, ref_grad)):
        torch.testing.assert_close(got.detach(), want, rtol=2e-5, atol=2e-5 * float(want.abs().max()))


def test_results_do_not_depend_on_the_number_of_threads() -> None:
    logits = torch.randn(4, 8, 8, 8, generator=torch.Generator().manual_seed(3)) * 3
    obs = _dense(4, 8, 2, 40, 3)
    threads = torch.get_num_threads()
    try:
        runs = []
        for n in (1, max(2, threads)):
            torch.set_num_threads(n)
            runs.append(lattice_kernel.lattice_sums(logits, 2, obs, torch.ones(4), torch.full((4,), 0.5)))
    finally:
        torch.set_num_threads(threads)
    for one, many in zip(*runs):
        assert torch.equal(one, many)


def test_a_non_finite_logit_gives_that_sample_a_non_finite_energy() -> None:
    """So the guided sampler's fallback to the unguided velocity still sees it."""
    logits = torch.randn(2, 6, 6, 6, generator=torch.Generator().manual_seed(4))
    logits[1, 2, 3, 4] = float("nan")
    obs = _dense(2, 6, 2, 20, 4)
    obs.dense_free[1].fill_(1.0)
    total, _, _ = lattice_energy(logits, 2, obs, torch.ones(2), torch.ones(2))
    assert torch.isfinite(total[0]) and not torch.isfinite(total[1])


@pytest.mark.parametrize("chunk", [0, 2])
@pytest.mark.parametrize("terms", ["both", "free", "occupancy"])
def test_ray_energy_with_the_kernel_equals_the_pytorch_path(chunk: int, terms: str) -> None:
    """Through a decoder, on real rays, per-ray reduction: energies, terms and the gradient in the latents."""
    torch.manual_seed(0)
    decoder = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(8, 512), torch.nn.Unflatten(1, (8, 8, 8)))
    likelihood = SubvoxelLikelihood(upsample=2)
    obs = BatchedRayObservations.from_list([likelihood.observe(Rays.make(*random_rays(60, 90 + b)), 8) for b in range(3)], layout="dense")
    x = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(5))
    results = []
    for factor in (None, likelihood.lattice_factor):
        energy = ray_energy(decoder, obs, 0.7, "per_ray", terms, likelihood.grid_logits, chunk, factor)
        xs = x.clone().requires_grad_(True)
        total, parts = energy(xs * 3)
        grad, = torch.autograd.grad(total.sum(), xs)
        results.append((total.detach(), parts["occupancy"], parts["free"], grad))
    for torch_path, compiled in zip(*results):
        torch.testing.assert_close(compiled, torch_path, rtol=1e-4, atol=1e-5)


def test_sparse_observations_take_the_pytorch_path() -> None:
    obs = BatchedRayObservations.from_list([RayObservations.from_points(*random_rays(5, 7), 16)], layout="sparse")
    assert not lattice_kernel.applies(torch.zeros(1, 8, 8, 8), obs)
    assert not lattice_kernel.applies(torch.zeros(1, 8, 8, 8, dtype=torch.float64), _dense(1, 8, 2, 4, 0))
    assert lattice_kernel.applies(torch.zeros(1, 8, 8, 8), _dense(1, 8, 2, 4, 0))


@pytest.mark.parametrize("compiler,reason", [("/bin/false", "failed"), ("/nonexistent/cc", "nonexistent")])
def test_the_choice_of_kernel(monkeypatch, tmp_path, compiler: str, reason: str) -> None:
    """``torch`` never builds; an unknown name is refused; with a compiler that fails or does
    not exist ``compiled`` raises the reason and ``auto`` falls back."""
    assert use_kernel("torch") is False
    with pytest.raises(ValueError, match="energy_kernel"):
        use_kernel("fast")
    assert use_kernel("compiled") is True
    monkeypatch.setenv("CC", compiler)
    monkeypatch.setenv("OBSGUIDE_KERNEL_DIR", str(tmp_path))
    lattice_kernel._loaded.cache_clear()
    try:
        with pytest.raises(KernelUnavailable, match=reason):
            use_kernel("compiled")
        assert use_kernel("auto") is False
        assert list(tmp_path.iterdir()) == []
    finally:
        monkeypatch.undo()
        lattice_kernel._loaded.cache_clear()


def test_the_library_is_built_once_into_the_kernel_folder(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("OBSGUIDE_KERNEL_DIR", str(tmp_path))
    lattice_kernel._loaded.cache_clear()
    try:
        lattice_kernel.load_library()
        built = sorted(tmp_path.iterdir())
        assert len(built) == 1 and built[0].suffix == ".so"
        stamp = built[0].stat().st_mtime_ns
        lattice_kernel._loaded.cache_clear()
        lattice_kernel.load_library()
        assert sorted(tmp_path.iterdir()) == built and built[0].stat().st_mtime_ns == stamp
    finally:
        monkeypatch.undo()
        lattice_kernel._loaded.cache_clear()


def test_off_the_cpu_nothing_is_built(monkeypatch, tmp_path) -> None:
    """A backbone on CUDA never builds the kernel under ``auto`` and refuses ``compiled``."""
    monkeypatch.setenv("CC", "/bin/false")
    monkeypatch.setenv("OBSGUIDE_KERNEL_DIR", str(tmp_path))
    lattice_kernel._loaded.cache_clear()
    try:
        assert use_kernel("auto", "cuda") is False
        with pytest.raises(KernelUnavailable, match="CPU"):
            use_kernel("compiled", "cuda:0")
        assert list(tmp_path.iterdir()) == [] and lattice_kernel._loaded.cache_info().misses == 0
    finally:
        monkeypatch.undo()
        lattice_kernel._loaded.cache_clear()


@pytest.mark.parametrize("capability,first", [("AVX512", "-mavx512f"), ("AVX2", "-mavx2"), ("DEFAULT", None)])
def test_the_build_tries_the_widest_vector_instructions_first(monkeypatch, capability: str, first: str | None) -> None:
    """Where PyTorch dispatches to AVX-512 the kernel is built for it first, then for AVX2, then
    plain; on AVX2 for AVX2, then plain; elsewhere plain only (each build falls back to the next
    when the compiler or the libraries refuse it)."""
    monkeypatch.setattr(lattice_kernel.platform, "system", lambda: "Linux")
    monkeypatch.setattr(lattice_kernel.torch.backends.cpu, "get_cpu_capability", lambda: capability)
    sets = lattice_kernel._flag_sets()
    assert sets[-1] == (list(lattice_kernel.BASE_FLAGS), ["-lm"])
    vector = [flags for flags, _ in sets[:-1]]
    assert len(vector) == {"AVX512": 2, "AVX2": 1, "DEFAULT": 0}[capability]
    if first is not None:
        assert first in vector[0] and all("-DOBSGUIDE_LIBMVEC" in flags for flags in vector)
    if capability == "AVX512":
        assert "-mavx2" in vector[1] and "-mavx512f" not in vector[1]
