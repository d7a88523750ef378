"""SSIM between the reference and the rendered (patch) images, as a masked loss.

3×3 average-pool windows (reflection padding, so the map keeps the image size), C1 = 0.01²,
C2 = 0.03², loss = clamp((1 − SSIM) / 2, 0, 1) averaged over the valid pixels and the sources.
Computed per channel on 2-D maps (never on a flattened pixel list, a known peer-code mistake).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .common import masked_mean

C1 = 0.01**2
C2 = 0.03**2


def _pool(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), kernel_size=3, stride=1)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM map of two images ``(B, C, H, W)`` → ``(B, C, H, W)`` (1 where identical).

    Example:
        >>> x = torch.rand(1, 3, 8, 8)
        >>> round(ssim(x, x).min().item(), 5)
        1.0
    """
    mu_x, mu_y = _pool(x), _pool(y)
    sigma_x = _pool(x * x) - mu_x**2
    sigma_y = _pool(y * y) - mu_y**2
    sigma_xy = _pool(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + C1) * (2 * sigma_xy + C2)
    den = (mu_x**2 + mu_y**2 + C1) * (sigma_x + sigma_y + C2)
    return num / den


def ssim_loss(ref: torch.Tensor, warped: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Masked SSIM loss: ref (B, C, H, W), warped (B, N, C, H, W), valid (B, N, 1, H, W) → scalar."""
    B, N = warped.shape[:2]
    ref_rep = ref[:, None].expand_as(warped).flatten(0, 1)
    s = ssim(ref_rep, warped.flatten(0, 1)).reshape(warped.shape)
    loss = ((1.0 - s) / 2).clamp(0.0, 1.0).mean(dim=2)
    return masked_mean(loss, valid[:, :, 0])
