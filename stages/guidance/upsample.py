"""Trilinear upsampling of logit grids by an integer factor, with a closed-form backward.

The sub-voxel likelihood reads the decoder's (B, R, R, R) logits on a lattice ``s`` times finer
(``F.interpolate(..., mode="trilinear", align_corners=False)``) at every guided step, forward
and backward. On CPU, PyTorch's backward of that interpolation scatters every fine cell's
gradient to its eight coarse neighbours and was the largest single operator of the energy
(0.19 s of 0.49 s at batch 30, five views, on a 2-core AMD EPYC), and its forward the next
(0.045-0.055 s). The interpolation is separable and, along one axis, fine cell ``s i + a``
reads coarse cells ``i`` and ``i - 1`` or ``i + 1`` with fixed weights that depend only on
the phase ``a``; both the interpolation and its adjoint are therefore a few strided passes per
axis: each phase of the forward is one ``torch.lerp`` written into its strided view (0.015 s
at batch 30 on the same machine with a product and an addition per phase, about 0.6 times that
with the lerp), and the adjoint starts from one lerp of its first phase. The lattice logits
equal PyTorch's ``F.interpolate`` to float rounding (the products are summed axis by axis
instead of in one expression), the gradient equals autograd's of ``F.interpolate`` to float
rounding (``tests/guidance/test_upsample.py``).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from torch.autograd.function import FunctionCtx


def upsample_trilinear(logits: torch.Tensor, factor: int) -> torch.Tensor:
    """(B, R, R, R) -> (B, sR, sR, sR): trilinear interpolation at the fine cell centres
    (align_corners=False), differentiable with the separable adjoint of this module."""
    return _TrilinearUpsample.apply(logits, factor)


def phase_offsets(factor: int) -> list[float]:
    """Where fine cell ``factor * i + a`` sits relative to coarse cell ``i``, in coarse cells,
    for each phase ``a``: ``(a + 0.5) / factor - 0.5``, in (-0.5, 0.5)."""
    return [(a + 0.5) / factor - 0.5 for a in range(factor)]


def axis_interpolate(values: torch.Tensor, dim: int, factor: int) -> torch.Tensor:
    """Linear interpolation by ``factor`` along ``dim`` (size n -> factor * n) at the fine cell
    centres, source indices clamped at both ends (``align_corners=False``).

    Phase a with offset d < 0 is lerp(x[i], x[i - 1], -d) = (1 + d) x[i] + (-d) x[i - 1], with
    d > 0 lerp(x[i], x[i + 1], d): one pass written into the phase's strided view; the first
    (last) cell, whose neighbour is clamped to itself, is a copy.
    """
    n = values.shape[dim]
    out = values.new_empty(values.shape[:dim] + (n, factor) + values.shape[dim + 1:])
    for a, offset in enumerate(phase_offsets(factor)):
        phase = out.select(dim + 1, a)
        if offset == 0:
            phase.copy_(values)
            continue
        edge, inner, neighbour = (0, 1, 0) if offset < 0 else (n - 1, 0, 1)
        torch.lerp(values.narrow(dim, inner, n - 1), values.narrow(dim, neighbour, n - 1), abs(offset),
                   out=phase.narrow(dim, inner, n - 1))
        phase.narrow(dim, edge, 1).copy_(values.narrow(dim, edge, 1))
    return out.reshape(values.shape[:dim] + (n * factor,) + values.shape[dim + 1:])


def axis_adjoint(grad: torch.Tensor, dim: int, factor: int) -> torch.Tensor:
    """The transpose of linear interpolation by ``factor`` along ``dim`` (size factor * n -> n).

    Phase a with offset d < 0 reads (1 + d) x[i] + (-d) x[i - 1] (x[0] alone at i = 0: the
    source index is clamped), with d > 0 (1 - d) x[i] + d x[i + 1] (x[n - 1] alone at the end);
    the transpose sends each weight back to the cell it came from. The first phase is written
    with one lerp (cell i takes (1 - w) g[i] + w g[i + 1]), the others are added to it.
    """
    n = grad.shape[dim] // factor
    phases = grad.reshape(grad.shape[:dim] + (n, factor) + grad.shape[dim + 1:])
    out = None
    for a, offset in enumerate(phase_offsets(factor)):
        g, w = phases.select(dim + 1, a), abs(offset)
        if out is None and offset < 0:
            out = _lerp_first_phase(g, dim, w)
            continue
        out = g * (1 - w) if out is None else out.add_(g, alpha=1 - w)
        if offset:
            _add_neighbour(out, g, dim, w, reads_previous=offset > 0, edge=0 if offset < 0 else n - 1)
    return out


def _lerp_first_phase(g: torch.Tensor, dim: int, weight: float) -> torch.Tensor:
    """The adjoint of a phase that reads its previous cell (offset -weight), in one pass: cell i
    gets (1 - weight) g[i] + weight g[i + 1], the last cell (1 - weight) g[n - 1], and the first
    also weight g[0] (its clamped read of itself)."""
    n = g.shape[dim]
    out = torch.empty_like(g)
    torch.lerp(g.narrow(dim, 0, n - 1), g.narrow(dim, 1, n - 1), weight, out=out.narrow(dim, 0, n - 1))
    torch.mul(g.narrow(dim, n - 1, 1), 1 - weight, out=out.narrow(dim, n - 1, 1))
    out.narrow(dim, 0, 1).add_(g.narrow(dim, 0, 1), alpha=weight)
    return out


def _add_neighbour(target: torch.Tensor, source: torch.Tensor, dim: int, weight: float, reads_previous: bool,
                   edge: int) -> None:
    """target[i] += weight * source[i - 1] (``reads_previous``) or source[i + 1] along ``dim``, in
    place; the edge cell ``edge`` the shift leaves out gets weight * source[edge] (the clamped index)."""
    n = target.shape[dim]
    if reads_previous:
        target.narrow(dim, 1, n - 1).add_(source.narrow(dim, 0, n - 1), alpha=weight)
    else:
        target.narrow(dim, 0, n - 1).add_(source.narrow(dim, 1, n - 1), alpha=weight)
    target.narrow(dim, edge, 1).add_(source.narrow(dim, edge, 1), alpha=weight)


class _TrilinearUpsample(torch.autograd.Function):
    """axis_interpolate on each axis forward, axis_adjoint on each axis backward."""

    @staticmethod
    def forward(ctx: FunctionCtx, logits: torch.Tensor, factor: int) -> torch.Tensor:
        """The separable interpolation, last axis first (each pass reads the smallest tensor)."""
        ctx.factor = factor
        for dim in (3, 2, 1):
            logits = axis_interpolate(logits, dim, factor)
        return logits

    @staticmethod
    def backward(ctx: FunctionCtx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        """The separable adjoint, last axis first (each pass halves the tensor it reads)."""
        grad = grad.contiguous()
        for dim in (3, 2, 1):
            grad = axis_adjoint(grad, dim, ctx.factor)
        return grad, None
