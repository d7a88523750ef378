"""bf16 3D convolutions for training on the CPU, working around a oneDNN weight-gradient failure.

With torch 2.13 (oneDNN 3.12) the bf16 weight gradient of ``conv3d`` aborts, segfaults or returns
NaN once the input is wide (re-checked: (1, 8, 8, 224, 288) aborts, (1, 16, 2, 120, 160) segfaults,
(2, 8, 8, 512, 640) returns a NaN gradient; an earlier tiling of the call into ≤ 2¹⁷-element
row × column tiles still segfaulted on the 1-channel probability conv of a 160×128 training step,
whose tiles were (2, 8, 8, 130, 66)); the forward pass and the input gradient are fine.
``conv3d_bf16`` therefore runs the forward and the input gradient in bf16 (one oneDNN call each)
and the weight gradient in float32 from the same bf16 activations and output gradients (oneDNN's
float32 kernel, the one the default float32 training uses), returned in float32 to the float32
master weight. ConvTranspose3d goes through the same routine (``transposed``).
"""

from __future__ import annotations

import torch


class _Conv3d(torch.autograd.Function):
    """y = conv3d / conv_transpose3d(x, w) with x in bf16, w the float32 parameter (cast inside)."""

    @staticmethod
    def forward(ctx, x, w, dtype, stride, padding, output_padding, transposed):
        wb = w.to(dtype).contiguous(memory_format=torch.channels_last_3d)
        ctx.save_for_backward(x, w)
        ctx.conf = (dtype, stride, padding, output_padding, transposed)
        return torch.ops.aten.convolution(x, wb, None, stride, padding, [1, 1, 1], transposed,
                                          output_padding, 1)

    @staticmethod
    def backward(ctx, g):
        x, w = ctx.saved_tensors
        dtype, stride, padding, output_padding, transposed = ctx.conf
        g = g.to(dtype).contiguous(memory_format=_fmt(x))
        gx = gw = None
        args = (stride, padding, [1, 1, 1], transposed, output_padding, 1)
        if ctx.needs_input_grad[0]:
            wb = w.to(dtype).contiguous(memory_format=torch.channels_last_3d)
            gx = torch.ops.aten.convolution_backward(g, x, wb, None, *args, [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            gw = weight_grad_fp32(x, g, w, *args)
        return gx, gw, None, None, None, None, None


def _fmt(x: torch.Tensor) -> torch.memory_format:
    return torch.channels_last_3d if x.is_contiguous(memory_format=torch.channels_last_3d) and \
        not x.is_contiguous() else torch.contiguous_format  # fmt: skip


def weight_grad_fp32(x, g, w, stride, padding, dilation, transposed, output_padding, groups) -> torch.Tensor:
    """Weight gradient of y = conv(x, w) (or conv_transpose) given g = dL/dy, computed in float32.

    Args:
        x: (B, I, D, H, W) input (any float dtype); g: dL/dy; w: the float32 weight.
    Returns:
        float32, w's shape.
    """
    fmt = _fmt(x)
    x32, g32 = x.float().contiguous(memory_format=fmt), g.float().contiguous(memory_format=fmt)
    return torch.ops.aten.convolution_backward(
        g32, x32, w.float(), None, stride, padding, dilation, transposed, output_padding, groups,
        [False, True, False],
    )[1]


def conv3d_bf16(conv: torch.nn.Module, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Differentiable bf16 Conv3d / ConvTranspose3d (no bias), float32 weight gradient."""
    transposed = isinstance(conv, torch.nn.ConvTranspose3d)
    xb = x.to(dtype).contiguous(memory_format=torch.channels_last_3d)
    op = list(conv.output_padding) if transposed else [0, 0, 0]
    with torch.autocast(x.device.type, enabled=False):
        return _Conv3d.apply(xb, conv.weight, dtype, list(conv.stride), list(conv.padding), op, transposed)
