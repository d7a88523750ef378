"""Where the depth hypotheses lie: evenly in depth, or evenly in inverse depth for wide ranges.

A sweep over [depth_min, depth_max] with D planes spaced evenly in depth gives every depth the same
step (range / D); spaced evenly in inverse depth, the step grows with depth² — fine near the
camera, coarse far away — which is what a wide range (an outdoor view from the ground at a few
metres to a facade behind it) needs: the disparity a step makes between two views is then the
same at every depth. MVS networks for open scenes (R-MVSNet, Vis-MVSNet on Tanks and Temples)
sample in inverse depth for this reason. ``ModelConfig.depth_spacing`` picks 'linear' (default:
its docstring has the measurements), 'inverse' or 'auto' (inverse where depth_max ≥
``inverse_depth_ratio`` × depth_min, per sample).

In both spacings the hypotheses increase in depth along D (index 0 = nearest), so the confidence
window and everything reading the probability volume are unchanged; the soft-argmax of an
inverse sweep is taken in inverse depth (the quantity that is evenly sampled). The cascade sweeps
only its first stage this way: finer stages searching in inverse depth around a far surface step
coarser than 1 % of its depth (fusion's relative threshold) — measured on Sceaux with the ground in
its ranges (near 7.3 → 4.5, far/near ≈ 4): 1.34M points covering 0.38 of the photos' lower third
when every stage was linear, 0.75M / 0.28 when every stage was in inverse depth.
"""

from __future__ import annotations

import torch

from ..config import ModelConfig
from ..errors import PatchreconError

SPACINGS = ("linear", "inverse", "auto")


def inverse_mask(conf: ModelConfig, depth_min: torch.Tensor, depth_max: torch.Tensor) -> torch.Tensor:
    """(B,) bool: which samples sweep in inverse depth.

    Example:
        >>> from patchrecon.config import ModelConfig
        >>> auto = ModelConfig(depth_spacing="auto")
        >>> inverse_mask(auto, torch.tensor([1.0, 1.0]), torch.tensor([2.0, 5.0])).tolist()
        [False, True]
    """
    if conf.depth_spacing == "linear":
        return torch.zeros_like(depth_min, dtype=torch.bool)
    if conf.depth_spacing == "inverse":
        return torch.ones_like(depth_min, dtype=torch.bool)
    if conf.depth_spacing == "auto":
        return depth_max >= conf.inverse_depth_ratio * depth_min
    raise PatchreconError(f"model.depth_spacing must be one of {', '.join(SPACINGS)}, "
                          f"got '{conf.depth_spacing}'")


def sweep_planes(depth_min: torch.Tensor, depth_max: torch.Tensor, n: int,
                 inverse: torch.Tensor) -> torch.Tensor:
    """(B, n, h, w) hypotheses from depth_min to depth_max (both included), increasing; evenly spaced
    in depth, or in inverse depth where ``inverse`` (B,) is set. depth_min / depth_max: (B, h, w)
    per-pixel ranges, or (B, 1, 1) for fronto-parallel planes (then h = w = 1).

    Example:
        >>> one = torch.ones(1, 1, 1)
        >>> sweep_planes(one, 4 * one, 3, torch.tensor([True])).flatten().tolist()
        [1.0, 1.600000023841858, 4.0]
    """
    t = torch.linspace(0.0, 1.0, n, device=depth_min.device, dtype=torch.float32).view(1, n, 1, 1)
    lo, hi = depth_min.unsqueeze(1), depth_max.unsqueeze(1)
    linear = lo + (hi - lo) * t
    if not bool(inverse.any()):
        return linear
    inv = 1.0 / (1.0 / lo + (1.0 / hi - 1.0 / lo) * t)
    return torch.where(inverse.view(-1, 1, 1, 1), inv, linear)


def regress(prob: torch.Tensor, hyps: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """Soft-argmax depth (B, H, W): Σ P·d, or 1 / Σ P·(1/d) where ``inverse`` (B,).

    Args:
        prob: (B, D, H, W) softmax over D; hyps: (B, D, H, W) or (B, D).
    """
    if hyps.dim() == 2:
        hyps = hyps[:, :, None, None]
    depth = (prob * hyps).sum(1)
    if not bool(inverse.any()):
        return depth
    inv = 1.0 / (prob / hyps).sum(1)
    return torch.where(inverse[:, None, None], inv, depth)
