"""ST-LPIPS' first layer computed at a quarter of its cost, to float rounding.

ST-LPIPS (AlexNet, shift-tolerant) opens with an 11 x 11 convolution at stride 1 and,
before any non-linearity, its anti-aliased subsampling: reflect padding of 2, the
separable blur (1, 2, 1) / 4 and stride 2. Both are linear, so every subsampled output
is one convolution of the input with the two kernels combined (13 x 13), evaluated at
stride 2: a quarter of the output positions and no full-resolution intermediate. On a
256 x 256 view that is 1.0 instead of 2.9 GFLOP, and the layer pair took 7 ms instead of
18 ms on a 2-core AVX2 CPU.

Only the reflect padding needs care, and only at the last output of each axis:

- the first output reads the stride-1 rows (2, 1, 0) with weights (1, 2, 1) / 4, which is
  the second output (rows 0, 1, 2) because the blur is symmetric, so it is copied;
- when the stride-1 output has an odd length the last output mirrors the one before it
  in the same way; when it is even, it reads its last two rows with weights (1/2, 1/2),
  another combined kernel evaluated on a strip one output wide.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def _combined(weight: torch.Tensor, vertical: torch.Tensor, horizontal: torch.Tensor) -> torch.Tensor:
    """The kernel of ``weight`` (O, C, k, k) followed by the separable taps ``vertical`` x
    ``horizontal`` on its output: their full 2D convolution, (O, C, k + a - 1, k + b - 1)."""
    out_channels, in_channels, k, _ = weight.shape
    taps = torch.outer(vertical, horizontal)
    a, b = taps.shape
    flat = F.pad(weight.reshape(out_channels * in_channels, 1, k, k), (b - 1, b - 1, a - 1, a - 1))
    return F.conv2d(flat, taps.flip(0, 1)[None, None]).reshape(out_channels, in_channels, k + a - 1, k + b - 1)


def foldable(conv: torch.nn.Module, down: torch.nn.Module) -> bool:
    """Whether ``conv`` then ``down`` is the pattern :class:`BlurFoldedConv` computes: a square,
    stride-1, ungrouped convolution, then a reflect-padded (2 on every side) symmetric 3-tap
    separable blur at stride 2 (ST-LPIPS' ``Downsample(filt_size=3, pad_more=True)``)."""
    if not isinstance(conv, torch.nn.Conv2d) or type(down).__name__ != "Downsample":
        return False
    if conv.stride != (1, 1) or conv.dilation != (1, 1) or conv.groups != 1 or conv.padding_mode != "zeros":
        return False
    if conv.kernel_size[0] != conv.kernel_size[1] or conv.padding[0] != conv.padding[1]:
        return False
    if getattr(down, "filt_size", None) != 3 or down.stride != 2 or list(down.pad_sizes) != [2, 2, 2, 2]:
        return False
    if not isinstance(down.pad, torch.nn.ReflectionPad2d):
        return False
    taps = down.filt[0, 0, 1] / down.filt[0, 0, 1].sum()
    separable = torch.allclose(down.filt, torch.outer(taps, taps).expand_as(down.filt), atol=1e-7)
    return separable and bool(taps[0] == taps[2])


class BlurFoldedConv(torch.nn.Module):
    """``down(conv(x))`` for a pair that :func:`foldable` accepts, as one stride-2 convolution
    with the combined kernel (module docstring); equal to the pair to float rounding."""

    def __init__(self, conv: torch.nn.Conv2d, down: torch.nn.Module) -> None:
        super().__init__()
        if not foldable(conv, down):
            raise ValueError("BlurFoldedConv needs a stride-1 square convolution followed by a reflect-padded "
                             "3-tap blur at stride 2")
        self.kernel, self.padding = conv.kernel_size[0], conv.padding[0]
        self.out_channels = conv.out_channels
        mid = (down.filt[0, 0, 1] / down.filt[0, 0, 1].sum()).detach()
        last = torch.stack([mid[0] + mid[2], mid[1], torch.zeros_like(mid[1])])
        taps = {"mid": mid, "last": last}
        weight = conv.weight.detach()
        for v in taps:
            for h in taps:
                kernel = _combined(weight, taps[v], taps[h]).contiguous(memory_format=torch.channels_last)
                self.register_buffer(f"kernel_{v}_{h}", kernel)
        self.register_buffer("bias", None if conv.bias is None else conv.bias.detach().clone())

    def _conv(self, x: torch.Tensor, v: str, h: str) -> torch.Tensor:
        return F.conv2d(x, getattr(self, f"kernel_{v}_{h}"), self.bias, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> the pair's (B, O, (n + 1) // 2 + 1, (n' + 1) // 2 + 1), n and n' the
        stride-1 convolution's output height and width."""
        rows, cols = (size + 2 * self.padding - self.kernel + 1 for size in x.shape[-2:])  # the stride-1 output
        last_row, last_col = (rows + 1) // 2, (cols + 1) // 2
        out = x.new_empty(x.shape[0], self.out_channels, last_row + 1, last_col + 1)
        out = out.contiguous(memory_format=torch.channels_last)
        p = self.padding
        # one more zero row / column than the convolution's padding: the 'last' taps read the
        # stride-1 row n (weight 0)
        padded = F.pad(x, (p, p + 1, p, p + 1))
        out[:, :, 1:last_row, 1:last_col] = self._conv(padded, "mid", "mid")[:, :, :last_row - 1, :last_col - 1]
        size = self.kernel + 2
        r0, c0 = 2 * last_row - 2, 2 * last_col - 2
        even_rows, even_cols = rows % 2 == 0, cols % 2 == 0
        if even_rows:
            out[:, :, last_row:, 1:last_col] = self._conv(padded[:, :, r0:r0 + size], "last", "mid")[..., :last_col - 1]
        if even_cols:
            out[:, :, 1:last_row, last_col:] = self._conv(padded[..., c0:c0 + size], "mid", "last")[:, :, :last_row - 1]
        if even_rows and even_cols:
            out[:, :, last_row:, last_col:] = self._conv(padded[:, :, r0:r0 + size, c0:c0 + size], "last", "last")
        if not even_rows:
            out[:, :, last_row] = out[:, :, last_row - 1]
        if not even_cols:
            out[:, :, :, last_col] = out[:, :, :, last_col - 1]
        out[:, :, 0] = out[:, :, 1]
        out[:, :, :, 0] = out[:, :, :, 1]
        return out


def fold_blur_subsampling(features: torch.nn.Module) -> int:
    """Replace, in place, every foldable (convolution, blur subsampling) pair that follows
    each other inside one ``torch.nn.Sequential`` of ``features`` by a :class:`BlurFoldedConv`
    (the second slot becomes an identity, so slice boundaries and indices stay). Returns how
    many pairs were folded (1 for ST-LPIPS AlexNet, 0 for its VGG)."""
    folded = 0
    for block in [m for m in features.modules() if isinstance(m, torch.nn.Sequential)]:
        names = list(block._modules)
        for first, second in zip(names, names[1:]):
            if foldable(block._modules[first], block._modules[second]):
                block._modules[first] = BlurFoldedConv(block._modules[first], block._modules[second])
                block._modules[second] = torch.nn.Identity()
                folded += 1
    return folded
