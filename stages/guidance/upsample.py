"""Trilinear upsampling of logit grids by an integer factor, with a closed-form backward.

The sub-voxel likelihood reads the decoder's (B, R, R, R) logits on a lattice ``s`` times finer
(``F.interpolate(..., mode="trilinear", align_corners=False)``) at every guided step, forward
and backward. On CPU, PyTorch's backward of that interpolation scatters every fine cell's
gradient to its eight coarse neighbours and was the largest single operator of the energy
(0.19 s of 0.49 s at batch 30, five views, on a 2-core AMD EPYC). The interpolation is
separable and, along one axis, fine cell ``s i + a`` reads coarse cells ``i`` and ``i - 1``
or ``i + 1`` with fixed weights that depend only on the phase ``a``; its adjoint is therefore
a few strided in-place additions per axis. The forward stays PyTorch's own, so the lattice
logits are bit-identical; the gradient equals autograd's to float rounding
(``tests/guidance/test_upsample.py``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def upsample_trilinear(logits: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, R, R, R) -> (B, sR, sR, sR): trilinear interpolation at the fine cell centres
    (align_corners=False), differentiable with the separable adjoint of this module."""
    return _TrilinearUpsample.apply(logits, factor)


def phase_offsets(factor: int) -> list[float]:
    """Where fine cell ``factor * i + a`` sits relative to coarse cell ``i``, in coarse cells,
    for each phase ``a``: ``(a + 0.5) / factor - 0.5``, in (-0.5, 0.5)."""
    return [(a + 0.5) / factor - 0.5 for a in range(factor)]


def axis_adjoint(grad: torch.Tensor, dim: int, factor: int) -> torch.Tensor:
    """The transpose of linear interpolation by ``factor`` along ``dim`` (size factor * n -> n).

    Phase a with offset d < 0 reads (1 + d) x[i] + (-d) x[i - 1] (x[0] alone at i = 0: the
    source index is clamped), with d > 0 (1 - d) x[i] + d x[i + 1] (x[n - 1] alone at the end);
    the transpose sends each weight back to the cell it came from.
    """
    n = grad.shape[dim] // factor
    phases = grad.reshape(grad.shape[:dim] + (n, factor) + grad.shape[dim + 1:])
    out = None
    for a, offset in enumerate(phase_offsets(factor)):
        g, w = phases.select(dim + 1, a), abs(offset)
        out = g * (1 - w) if out is None else out.add_(g, alpha=1 - w)
        if offset < 0:
            out.narrow(dim, 0, n - 1).add_(g.narrow(dim, 1, n - 1), alpha=w)
            out.narrow(dim, 0, 1).add_(g.narrow(dim, 0, 1), alpha=w)
        elif offset > 0:
            out.narrow(dim, 1, n - 1).add_(g.narrow(dim, 0, n - 1), alpha=w)
            out.narrow(dim, n - 1, 1).add_(g.narrow(dim, n - 1, 1), alpha=w)
    return out


class _TrilinearUpsample(torch.autograd.Function):
    """PyTorch's trilinear interpolation forward; the backward applies axis_adjoint on each axis."""

    @staticmethod
    def forward(ctx, logits: torch.Tensor, factor: int) -> torch.Tensor:
        """PyTorch's own interpolation (the lattice logits are unchanged)."""
        ctx.factor = factor
        return F.interpolate(logits.unsqueeze(1), scale_factor=factor, mode="trilinear", align_corners=False).squeeze(1)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        """The separable adjoint, last axis first (each pass halves the tensor it reads)."""
        grad = grad.contiguous()
        for dim in (3, 2, 1):
            grad = axis_adjoint(grad, dim, ctx.factor)
        return grad, None
