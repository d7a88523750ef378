"""bf16 3D convolutions for training on the CPU, working around a oneDNN weight-gradient failure.

With torch 2.13 (oneDNN 3.12) the bf16 weight gradient of ``conv3d`` hangs or segfaults once the
input is wide (e.g. (1, 8, 8, 224, 288) or (1, 16, 2, 120, 160)); the forward pass and the input
gradient are fine. ``conv3d_bf16`` runs the forward and the input gradient in one oneDNN call each
and sums the weight gradient over small tiles of rows × columns (it is additive over positions).
ConvTranspose3d's weight gradient is the plain convolution's with the roles of input and output
swapped, so the same tiled routine serves both.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

TILE_COLUMNS = 64
"""Output columns per weight-gradient call."""
TILE_PLANE_ELEMENTS = 2**17
"""Largest channels × rows × columns of an input tile per weight-gradient call. Failures were seen
from 3·10⁵ on (e.g. (16, 2, 120, 160), (8, 8, 224, 288)); every tile up to 2.5·10⁵ passed."""


class _Conv3d(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, w, stride, padding, output_padding, transposed):
        ctx.save_for_backward(x, w)
        ctx.conf = (stride, padding, output_padding, transposed)
        if transposed:
            return F.conv_transpose3d(x, w, None, stride, padding, output_padding)
        return F.conv3d(x, w, None, stride, padding)

    @staticmethod
    def backward(ctx, g):
        x, w = ctx.saved_tensors
        stride, padding, output_padding, transposed = ctx.conf
        g = g.contiguous(memory_format=_fmt(x))
        gx = gw = None
        if ctx.needs_input_grad[0]:
            gx = torch.ops.aten.convolution_backward(
                g, x, w, None, stride, padding, [1, 1, 1], transposed, output_padding, 1, [True, False, False]
            )[0]
        if ctx.needs_input_grad[1]:
            # transposed: y = convT(x, w) is the adjoint of conv(·, w): dW = conv_wgrad(input=g, grad=x)
            gw = banded_weight_grad(g, x, w, stride, padding) if transposed else \
                banded_weight_grad(x, g, w, stride, padding)  # fmt: skip
        return gx, gw, None, None, None, None


def _fmt(x: torch.Tensor) -> torch.memory_format:
    return torch.channels_last_3d if x.is_contiguous(memory_format=torch.channels_last_3d) and \
        not x.is_contiguous() else torch.contiguous_format  # fmt: skip


def banded_weight_grad(x, g, w, stride, padding) -> torch.Tensor:
    """Weight gradient of y = conv3d(x, w, stride, padding) given g = dL/dy, summed over (row, column)
    tiles of the output (it is additive over output positions); each tile's input is small.

    Args:
        x: (B, I, D, H, W); g: (B, O, Do, Ho, Wo); w: (O, I, kd, kh, kw).
    Returns:
        (O, I, kd, kh, kw) in w's dtype (float32 accumulation).
    """
    (kh, kw), (sh, sw), (ph, pw) = w.shape[3:], stride[1:], padding[1:]
    xp = F.pad(x, (pw, pw, ph, ph)) if ph or pw else x
    Ho, Wo = g.shape[3:]
    cols = min(Wo, TILE_COLUMNS)
    rows = max(1, min(Ho, (TILE_PLANE_ELEMENTS // (x.shape[1] * ((cols - 1) * sw + kw)) - kh) // sh + 1))
    total = torch.zeros(w.shape, dtype=torch.float32, device=w.device)
    fmt = _fmt(x)
    for r0 in range(0, Ho, rows):
        r1 = min(r0 + rows, Ho)
        for c0 in range(0, Wo, cols):
            c1 = min(c0 + cols, Wo)
            xs = xp[..., r0 * sh : (r1 - 1) * sh + kh, c0 * sw : (c1 - 1) * sw + kw]
            xs = xs.contiguous(memory_format=fmt)
            gs = g[..., r0:r1, c0:c1].contiguous(memory_format=fmt)
            total += torch.ops.aten.convolution_backward(
                gs, xs, w, None, list(stride), [padding[0], 0, 0], [1, 1, 1], False, [0, 0, 0], 1,
                [False, True, False],
            )[1].float()
    return total.to(w.dtype)


def conv3d_bf16(conv: torch.nn.Module, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Differentiable bf16 Conv3d / ConvTranspose3d (no bias) with the banded weight gradient."""
    transposed = isinstance(conv, torch.nn.ConvTranspose3d)
    fmt = torch.channels_last_3d
    xb = x.to(dtype).contiguous(memory_format=fmt)
    wb = conv.weight.to(dtype).contiguous(memory_format=fmt)
    op = list(conv.output_padding) if transposed else [0, 0, 0]
    with torch.autocast(x.device.type, enabled=False):
        return _Conv3d.apply(xb, wb, list(conv.stride), list(conv.padding), op, transposed)
