"""Building blocks shared by the backbones: conv blocks, FeatureNet, FPN, 3D U-Net, depth regression.

Layout notes for the CPU: 2D feature maps and 3D cost volumes run channels-last
(``torch.channels_last`` / ``torch.channels_last_3d``), which is what oneDNN's fast AVX-512 / AMX
convolution kernels want; under bf16 autocast the convolutions run in bf16, everything geometric and
the softmax over depth stay float32.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .cpu_conv import conv3d_bf16


def pad_to_multiple(x: torch.Tensor, multiple: int = 32) -> tuple[torch.Tensor, tuple[int, int]]:
    """Pad the last two dims at the bottom / right (replicate) up to a multiple; K stays valid.

    Args:
        x: (..., H, W).
    Returns:
        padded (..., H', W') and (pad_h, pad_w); crop back with ``x[..., :H, :W]``.

    Example:
        >>> y, pad = pad_to_multiple(torch.zeros(1, 3, 30, 33), 32)
        >>> tuple(y.shape), pad
        ((1, 3, 32, 64), (2, 31))
    """
    H, W = x.shape[-2:]
    ph, pw = (-H) % multiple, (-W) % multiple
    if ph == 0 and pw == 0:
        return x, (0, 0)
    lead = x.shape[:-2]
    y = F.pad(x.reshape(-1, 1, H, W), (0, pw, 0, ph), mode="replicate")
    return y.reshape(*lead, H + ph, W + pw), (ph, pw)


def standardize_images(images: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Per-image, per-channel (x − mean) / std (MVSNet convention), so exposure does not matter.

    Args:
        images: (B, V, 3, H, W) in [0, 1].
    """
    mean = images.mean(dim=(-2, -1), keepdim=True)
    std = images.std(dim=(-2, -1), keepdim=True)
    return (images - mean) / (std + eps)


class _ConvBnReLU(nn.Module):
    """Conv (no bias) + BatchNorm + ReLU. In eval mode without autograd on the CPU, the BatchNorm is
    folded into the weights and the ReLU fused into oneDNN's convolution (one pass over memory)."""

    transposed = False

    def __init__(self, conv: nn.Module, bn: nn.Module):
        super().__init__()
        self.conv, self.bn = conv, bn

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training or torch.is_grad_enabled() or x.device.type != "cpu" or not _FUSED_OK[0]:
            return F.relu(self.bn(run_conv(self.conv, x)), inplace=True)
        try:
            return _fused_conv_relu(self, x)
        except RuntimeError:  # private oneDNN op missing or unsupported here: the plain path from now on
            _FUSED_OK[0] = False
            return F.relu(self.bn(self.conv(x)), inplace=True)

    def folded(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """Conv weight and bias with the BatchNorm (running statistics) folded in."""
        bn, w = self.bn, self.conv.weight
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        shape = [1, -1] + [1] * (w.dim() - 2) if self.transposed else [-1] + [1] * (w.dim() - 1)
        w = w * scale.view(shape)
        b = bn.bias - bn.running_mean * scale
        fmt = torch.channels_last_3d if w.dim() == 5 else torch.channels_last
        return w.to(dtype).contiguous(memory_format=fmt), b.to(dtype)


_FUSED_OK = [hasattr(torch.ops, "mkldnn") and torch.backends.mkldnn.is_available()]


def _fused_conv_relu(block: _ConvBnReLU, x: torch.Tensor) -> torch.Tensor:
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    w, b = block.folded(dtype)
    c = block.conv
    fmt = torch.channels_last_3d if x.dim() == 5 else torch.channels_last
    x = x.to(dtype).contiguous(memory_format=fmt)
    if block.transposed:
        return torch.ops.mkldnn._convolution_transpose_pointwise(
            x, w, b, list(c.padding), list(c.output_padding), list(c.stride), list(c.dilation), c.groups,
            "relu", [], "")
    return torch.ops.mkldnn._convolution_pointwise(
        x, w, b, list(c.padding), list(c.stride), list(c.dilation), c.groups, "relu", [], "")


class ConvBnReLU(_ConvBnReLU):
    """Conv2d (no bias) + BatchNorm2d + ReLU."""

    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1):
        super().__init__(nn.Conv2d(cin, cout, k, stride, padding=k // 2, bias=False), nn.BatchNorm2d(cout))


class ConvBnReLU3D(_ConvBnReLU):
    """Conv3d (no bias) + BatchNorm3d + ReLU."""

    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1):
        super().__init__(nn.Conv3d(cin, cout, k, stride, padding=k // 2, bias=False), nn.BatchNorm3d(cout))


class DeconvBnReLU3D(_ConvBnReLU):
    """ConvTranspose3d ×2 up-sampling + BatchNorm3d + ReLU."""

    transposed = True

    def __init__(self, cin: int, cout: int):
        super().__init__(nn.ConvTranspose3d(cin, cout, 3, 2, padding=1, output_padding=1, bias=False),
                         nn.BatchNorm3d(cout))


def run_conv(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)``; 3D convolutions recorded for autograd under CPU bf16 autocast go through
    ``cpu_conv.conv3d_bf16`` (oneDNN's bf16 3D weight gradient fails on large inputs)."""
    if (x.dim() == 5 and x.device.type == "cpu" and torch.is_grad_enabled() and conv.bias is None
            and torch.is_autocast_enabled("cpu")):
        return conv3d_bf16(conv, x, torch.get_autocast_dtype("cpu"))
    return conv(x)


def skip_add(skip: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """skip + y, in place into ``y`` when no autograd graph is being recorded."""
    if torch.is_grad_enabled():
        return skip + y
    return y.add_(skip)


class FeatureNet(nn.Module):
    """MVSNet's 2D feature extractor: (N, 3, H, W) → (N, C, H/4, W/4), C = ``channels`` (32)."""

    def __init__(self, channels: int = 32):
        super().__init__()
        c1, c2 = max(channels // 4, 1), max(channels // 2, 1)
        self.body = nn.Sequential(
            ConvBnReLU(3, c1), ConvBnReLU(c1, c1),
            ConvBnReLU(c1, c2, 5, 2), ConvBnReLU(c2, c2), ConvBnReLU(c2, c2),
            ConvBnReLU(c2, channels, 5, 2), ConvBnReLU(channels, channels),
        )  # fmt: skip
        self.out = nn.Conv2d(channels, channels, 3, 1, 1)
        self.channels = (channels,)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return [self.out(self.body(x))]


class FPN(nn.Module):
    """CasMVSNet's feature pyramid: (N, 3, H, W) → [(N, c0, H/4, W/4), (N, c1, H/2, W/2), (N, c2, H, W)].

    ``channels`` (c0, c1, c2) = (32, 16, 8) by default; the encoder widths are (c2, c1, c0) at
    (1, 1/2, 1/4), the lateral / top-down width is c0. Fewer channels mean fewer stages (≥ 1).
    """

    def __init__(self, channels: tuple[int, ...] = (32, 16, 8)):
        super().__init__()
        c = tuple(channels) + (channels[-1],) * (3 - len(channels))
        self.channels = tuple(channels)
        self.conv0 = nn.Sequential(ConvBnReLU(3, c[2]), ConvBnReLU(c[2], c[2]))
        self.conv1 = nn.Sequential(ConvBnReLU(c[2], c[1], 5, 2), ConvBnReLU(c[1], c[1]),
                                   ConvBnReLU(c[1], c[1]))
        self.conv2 = nn.Sequential(ConvBnReLU(c[1], c[0], 5, 2), ConvBnReLU(c[0], c[0]),
                                   ConvBnReLU(c[0], c[0]))
        self.out1 = nn.Conv2d(c[0], c[0], 1, bias=False)
        if len(channels) > 1:
            self.inner1 = nn.Conv2d(c[1], c[0], 1, bias=True)
            self.out2 = nn.Conv2d(c[0], c[1], 3, padding=1, bias=False)
        if len(channels) > 2:
            self.inner2 = nn.Conv2d(c[2], c[0], 1, bias=True)
            self.out3 = nn.Conv2d(c[0], c[2], 3, padding=1, bias=False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f0 = self.conv0(x)
        f1 = self.conv1(f0)
        f2 = self.conv2(f1)
        outs = [self.out1(f2)]
        if len(self.channels) > 1:
            top = F.interpolate(f2, scale_factor=2.0, mode="nearest") + self.inner1(f1)
            outs.append(self.out2(top))
        if len(self.channels) > 2:
            top = F.interpolate(top, scale_factor=2.0, mode="nearest") + self.inner2(f0)
            outs.append(self.out3(top))
        return outs


class CostRegNet(nn.Module):
    """3D U-Net cost regulariser: (B, C, D, H, W) → (B, D, H, W) logits; base width ``base`` (8).

    Three ×2 down-samplings: D, H, W are padded (replicate) to multiples of 8 and cropped back.
    """

    def __init__(self, cin: int, base: int = 8):
        super().__init__()
        b = base
        self.conv0 = ConvBnReLU3D(cin, b)
        self.conv1, self.conv2 = ConvBnReLU3D(b, 2 * b, stride=2), ConvBnReLU3D(2 * b, 2 * b)
        self.conv3, self.conv4 = ConvBnReLU3D(2 * b, 4 * b, stride=2), ConvBnReLU3D(4 * b, 4 * b)
        self.conv5, self.conv6 = ConvBnReLU3D(4 * b, 8 * b, stride=2), ConvBnReLU3D(8 * b, 8 * b)
        self.up7, self.up9, self.up11 = DeconvBnReLU3D(8 * b, 4 * b), DeconvBnReLU3D(4 * b, 2 * b), \
            DeconvBnReLU3D(2 * b, b)  # fmt: skip
        self.prob = nn.Conv3d(b, 1, 3, 1, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        D, H, W = x.shape[-3:]
        pads = [(-n) % 8 for n in (W, H, D)]
        if any(pads):
            x = F.pad(x, (0, pads[0], 0, pads[1], 0, pads[2]), mode="replicate")
        c0 = self.conv0(x)
        c2 = self.conv2(self.conv1(c0))
        c4 = self.conv4(self.conv3(c2))
        y = self.conv6(self.conv5(c4))
        y = skip_add(c4, self.up7(y))
        y = skip_add(c2, self.up9(y))
        y = skip_add(c0, self.up11(y))
        return run_conv(self.prob, y)[:, 0, :D, :H, :W]


def confidence_sum4(prob: torch.Tensor) -> torch.Tensor:
    """MVSNet photometric confidence: P summed over the 4 hypotheses around the expected index.

    The window is {i−1, i, i+1, i+2} for i = floor(Σ_d P(d)·d) (MVSNet's convention), clipped to
    the volume; computed by gathering those 4 slices (not pooling the whole volume).
    Args:
        prob: (B, D, H, W). Returns: (B, H, W) in [0, 1].

    Example:
        >>> p = torch.zeros(1, 6, 1, 1); p[0, 2:4] = 0.5
        >>> confidence_sum4(p).item()
        1.0
    """
    B, D, H, W = prob.shape
    with torch.no_grad():
        idx = torch.arange(D, device=prob.device, dtype=prob.dtype).view(1, D, 1, 1)
        index = (prob * idx).sum(1, keepdim=True).long().clamp(0, D - 1)
        window = index + torch.arange(-1, 3, device=prob.device).view(1, 4, 1, 1)
        inside = (window >= 0) & (window < D)
    taps = torch.gather(prob, 1, window.clamp(0, D - 1)) * inside
    return taps.sum(1).clamp(0.0, 1.0)


def to_channels_last(model: nn.Module) -> nn.Module:
    """Convert 4-D conv weights to channels_last and 5-D ones to channels_last_3d (in place)."""
    for p in model.parameters():
        fmt = {4: torch.channels_last, 5: torch.channels_last_3d}.get(p.dim())
        if fmt is not None:
            p.data = p.data.contiguous(memory_format=fmt)
    return model
