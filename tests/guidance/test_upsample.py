"""The trilinear upsampling of the sub-voxel likelihood: separable forward and adjoint."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from stages.guidance.upsample import axis_adjoint, axis_interpolate, phase_offsets, upsample_trilinear


def _reference(logits: torch.Tensor, factor: int) -> torch.Tensor:
    return F.interpolate(logits.unsqueeze(1), scale_factor=factor, mode="trilinear", align_corners=False).squeeze(1)


@pytest.mark.parametrize("factor", [2, 3, 4])
def test_forward_and_gradient_equal_autograd_of_interpolate(factor: int) -> None:
    """Lattice values and the closed-form backward equal F.interpolate and its autograd to float64 rounding."""
    gen = torch.Generator().manual_seed(factor)
    logits = torch.randn(2, 4, 5, 6, dtype=torch.float64, generator=gen, requires_grad=True)
    upstream = torch.randn(2, 4 * factor, 5 * factor, 6 * factor, dtype=torch.float64, generator=gen)
    ours = upsample_trilinear(logits, factor)
    torch.testing.assert_close(ours, _reference(logits, factor), rtol=1e-12, atol=1e-12)
    (expected,) = torch.autograd.grad(_reference(logits, factor), logits, upstream)
    (got,) = torch.autograd.grad(ours, logits, upstream)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


def test_float32_lattice_matches_interpolate_to_rounding() -> None:
    """At the decoder's dtype and a 32^3 grid the separable sums differ from PyTorch's by rounding only."""
    logits = 10 * torch.randn(2, 32, 32, 32, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(upsample_trilinear(logits, 2), _reference(logits, 2), rtol=1e-6, atol=1e-5)


def test_gradcheck() -> None:
    logits = torch.randn(1, 3, 3, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: upsample_trilinear(x, 2), (logits,))


def test_axis_passes_are_a_brute_force_interpolation_matrix_and_its_transpose() -> None:
    """Plain loops build the 1-D interpolation matrix from the source-index rule (clamped at
    both ends); applied to a vector it is axis_interpolate's result, its transpose axis_adjoint's."""
    n, factor = 5, 2
    matrix = torch.zeros(n * factor, n, dtype=torch.float64)
    for j in range(n * factor):
        source = max((j + 0.5) / factor - 0.5, 0.0)
        low = int(source)
        high = min(low + 1, n - 1)
        matrix[j, low] += 1 - (source - low)
        matrix[j, high] += source - low
    coarse, fine = torch.randn(n, dtype=torch.float64), torch.randn(n * factor, dtype=torch.float64)
    torch.testing.assert_close(axis_interpolate(coarse[None], 1, factor)[0], matrix @ coarse)
    torch.testing.assert_close(axis_adjoint(fine[None], 1, factor)[0], matrix.T @ fine)
    assert phase_offsets(2) == [-0.25, 0.25]
