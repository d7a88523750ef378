"""Robust regression on pseudo-labels: weighted smooth-L1 of the log-depth residual.

Pseudo-labels (``patchrecon.pseudo``) are depths that fusion confirmed in several views and SfM
track points, each with a confidence weight in [0, 1] (0 = no label). For one cascade stage::

    r = log D↑(p) − log L(p)        D↑: the stage's depth, bilinearly upsampled to the label grid
    L_pseudo = Σ_p w(p)·ρ_β(r) / Σ_p w(p)          ρ_β(r) = r²/(2β) if |r| < β else |r| − β/2

so every stage is supervised at the label pixels themselves (sparse SfM labels survive at the
coarse stages, where a downsampled label map would drop them). The log makes the term the same in
any scene unit (a residual of 0.01 is a 1 % depth error); β sets where the quadratic part ends. No
label in the batch gives an exact 0 that still carries the graph.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .common import resize_depth


def smooth_l1(r: torch.Tensor, beta: float) -> torch.Tensor:
    """ρ_β(r) elementwise (Huber scaled by 1/β; β ≤ 0: |r|).

    Example:
        >>> [round(x, 5) for x in smooth_l1(torch.tensor([0.0, 0.005, 0.02]), 0.01).tolist()]
        [0.0, 0.00125, 0.015]
    """
    if beta <= 0:
        return r.abs()
    return F.smooth_l1_loss(r, torch.zeros_like(r), reduction="none", beta=beta)


def pseudo_loss(depth: torch.Tensor, label: torch.Tensor, weight: torch.Tensor,
                beta: float = 0.01) -> torch.Tensor:
    """Weighted robust log-depth regression of one stage → scalar.

    Args:
        depth: (B, h, w) the stage's depth (> 0 where predicted).
        label: (B, H, W) pseudo-label depth, 0 where there is none.
        weight: (B, H, W) confidence in [0, 1], 0 where there is no label.
        beta: where ρ turns from quadratic to linear (log-depth units).
    """
    if label.shape != weight.shape or label.dim() != 3 or depth.dim() != 3:
        raise ValueError(f"depth (B, h, w), label and weight (B, H, W); got {tuple(depth.shape)}, "
                         f"{tuple(label.shape)}, {tuple(weight.shape)}")
    up = resize_depth(depth, tuple(label.shape[-2:]))
    valid = (weight > 0) & (label > 0) & (up > 0)
    w = torch.where(valid, weight, torch.zeros_like(weight))
    total = w.sum()
    if not bool(total > 0):
        return depth.sum() * 0.0
    r = torch.log(up.clamp_min(1e-12)) - torch.log(label.clamp_min(1e-12))
    rho = torch.where(valid, smooth_l1(r, beta), torch.zeros_like(r))
    return (w * rho).sum() / total
