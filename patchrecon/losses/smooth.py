"""Edge-aware depth smoothness, first and second order (PatchMVSNet Eq. 9, with e^{−|∇I|}).

L = mean e^{−|∂I|}·|∂D| + mean e^{−|∂²I|}·|∂²D| over x and y; |∂I| is the mean over the image
channels. A constant depth costs 0; a planar (linear) depth costs 0 in the second-order term.
"""

from __future__ import annotations

import torch


def _d1(x: torch.Tensor, dim: int) -> torch.Tensor:
    n = x.shape[dim]
    return x.narrow(dim, 1, n - 1) - x.narrow(dim, 0, n - 1)


def _d2(x: torch.Tensor, dim: int) -> torch.Tensor:
    n = x.shape[dim]
    return x.narrow(dim, 2, n - 2) - 2 * x.narrow(dim, 1, n - 2) + x.narrow(dim, 0, n - 2)


def _edge_aware(depth: torch.Tensor, image: torch.Tensor, diff) -> torch.Tensor:
    total = depth.new_zeros(())
    for dim in (-1, -2):
        weight = torch.exp(-diff(image, dim).abs().mean(dim=1))
        total = total + (weight * diff(depth, dim).abs()).mean()
    return total


def smooth_first(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """First-order term: depth (B, H, W), image (B, C, H, W) → scalar."""
    return _edge_aware(depth, image, _d1)


def smooth_second(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Second-order term: depth (B, H, W), image (B, C, H, W) → scalar."""
    return _edge_aware(depth, image, _d2)


def smooth_loss(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """First + second order edge-aware smoothness of depth (B, H, W) given image (B, C, H, W)."""
    return smooth_first(depth, image) + smooth_second(depth, image)
