"""SSIM between the reference and the rendered (patch) images, as a masked loss.

3×3 average-pool windows (reflection padding, so the map keeps the image size), C1 = 0.01²,
C2 = 0.03², loss = clamp((1 − SSIM) / 2, 0, 1) averaged over the valid pixels and the sources.
Computed per channel on 2-D maps (never on a flattened pixel list, a known peer-code mistake).

The window means are separable sums of shifted slices (three along the rows, then three along the
columns), equal to ``F.avg_pool2d(kernel_size=3, stride=1)`` up to float rounding (≤ 2e-7 on [0, 1]
images): on the CPU ``avg_pool2d`` of channels-first maps does not vectorise, and at a 640×512
training step (8 rendered sources × 3 channels) one window mean took 124 ms forward and 137 ms
backward against 12 ms and 52 ms here; a step computes 15 of them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .common import masked_mean

C1 = 0.01**2
C2 = 0.03**2


def _pool(x: torch.Tensor) -> torch.Tensor:
    """3×3 window means of (B, C, H, W) maps with reflection padding → (B, C, H, W)."""
    p = F.pad(x, (1, 1, 1, 1), mode="reflect")
    rows = p[..., :-2].add(p[..., 1:-1]).add_(p[..., 2:])
    return rows[..., :-2, :].add(rows[..., 1:-1, :]).add_(rows[..., 2:, :]).mul_(1.0 / 9.0)


def _moments(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Window mean, its square and variance of (B, C, H, W) maps."""
    mu = _pool(x)
    mu2 = mu * mu
    return mu, mu2, _pool(x * x) - mu2


def _ssim_map(x: torch.Tensor, y: torch.Tensor, mx, mx2, vx, my, my2, vy) -> torch.Tensor:
    """SSIM from both maps' moments; x, y and their moments broadcast against each other."""
    mxy = mx * my
    cov = _pool((x * y).flatten(0, -4)).view(mxy.shape) - mxy
    return (2 * mxy + C1) * (2 * cov + C2) / ((mx2 + my2 + C1) * (vx + vy + C2))


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM map of two images ``(B, C, H, W)`` → ``(B, C, H, W)`` (1 where identical).

    Example:
        >>> x = torch.rand(1, 3, 8, 8)
        >>> round(ssim(x, x).min().item(), 5)
        1.0
    """
    return _ssim_map(x, y, *_moments(x), *_moments(y))


def ssim_loss(ref: torch.Tensor, warped: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Masked SSIM loss: ref (B, C, H, W), warped (B, N, C, H, W), valid (B, N, 1, H, W) → scalar.

    The reference's window moments are computed once and broadcast over its N sources."""
    ref_moments = [m[:, None] for m in _moments(ref)]
    warped_moments = [m.view(warped.shape) for m in _moments(warped.flatten(0, 1))]
    s = _ssim_map(ref[:, None], warped, *ref_moments, *warped_moments)
    loss = ((1.0 - s) / 2).clamp(0.0, 1.0).mean(dim=2)
    return masked_mean(loss, valid[:, :, 0])
