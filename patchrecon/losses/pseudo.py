"""Robust regression on pseudo-labels: weighted smooth-L1 of the log-depth residual.

Pseudo-labels (``patchrecon.pseudo``) are depths that fusion confirmed in several views and SfM
track points, each with a confidence weight in [0, 1] (0 = no label). For one cascade stage::

    r = log D↑(p) − log L(p)        D↑: the stage's depth, bilinearly upsampled to the label grid
    L_pseudo = Σ_p w(p)·ρ_β(r) / Σ_p w(p)          ρ_β(r) = r²/(2β) if |r| < β else |r| − β/2

so every stage is supervised at the label pixels themselves (sparse SfM labels survive at the
coarse stages, where a downsampled label map would drop them). The log makes the term the same in
any scene unit (a residual of 0.01 is a 1 % depth error); β sets where the quadratic part ends. No
label in the batch gives an exact 0 that still carries the graph.

The volume target (``loss.pseudo_target`` 'volume' or 'both'; KD-MVS's probabilistic transfer,
ECCV 2022) supervises the stage's probability volume instead: at each label pixel, the stage's
hypotheses h_0 < … < h_{D−1} there (nearest stage pixel) and the label's two neighbours among them,
h_j ≤ L < h_{j+1}, give a two-hot target t (t_j = (h_{j+1} − L)/(h_{j+1} − h_j), t_{j+1} = 1 − t_j;
a label outside the window goes to its nearer end), and::

    L_volume = Σ_p w(p)·(−Σ_d t_d(p) log P_d(p)) / Σ_p w(p)

which asks for the mass where the label is (the regression only asks for its mean there), so the
confidence that sums P near the estimate learns from the labels too.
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


def label_pixels(label: torch.Tensor, weight: torch.Tensor, size: tuple[int, int]):
    """The labelled pixels of (B, H, W) maps and their nearest pixels on a (h, w) grid
    (align_corners=False) → (b, y, x) indices on that grid (N,) each, the labels (N,), the weights (N,)."""
    _, H, W = label.shape
    h, w = size
    b, i, j = torch.nonzero((weight > 0) & (label > 0), as_tuple=True)
    y = ((i.to(torch.float32) + 0.5) * (h / H)).long().clamp_(0, h - 1)
    x = ((j.to(torch.float32) + 0.5) * (w / W)).long().clamp_(0, w - 1)
    return b, y, x, label[b, i, j], weight[b, i, j]


def two_hot(hyps: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """(N, D) target over increasing hypotheses (N, D) for depths (N,): the two neighbours of each
    depth weighted linearly, a depth beyond the ends at its nearer end.

    Example:
        >>> two_hot(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([2.25])).tolist()
        [[0.0, 0.75, 0.25]]
    """
    N, D = hyps.shape
    d = torch.minimum(torch.maximum(depth, hyps[:, 0]), hyps[:, -1])
    j = torch.searchsorted(hyps.contiguous(), d[:, None], right=True)[:, 0].clamp(1, D - 1) - 1
    lo, hi = hyps.gather(1, j[:, None])[:, 0], hyps.gather(1, (j + 1)[:, None])[:, 0]
    frac = ((d - lo) / (hi - lo).clamp_min(1e-12)).clamp(0.0, 1.0)
    t = torch.zeros_like(hyps)
    t.scatter_(1, j[:, None], (1.0 - frac)[:, None])
    t.scatter_add_(1, (j + 1)[:, None], frac[:, None])
    return t


def pseudo_volume_loss(prob: torch.Tensor, hyps: torch.Tensor, label: torch.Tensor,
                       weight: torch.Tensor) -> torch.Tensor:
    """Weighted cross-entropy of one stage's probability volume against the labels' two-hot targets
    → scalar (see the module docstring).

    Args:
        prob: (B, D, h, w) the stage's softmax over its hypotheses.
        hyps: (B, D, h, w) the hypotheses, increasing along D.
        label: (B, H, W) pseudo-label depth, 0 where there is none.
        weight: (B, H, W) confidence in [0, 1], 0 where there is no label.
    """
    if prob.shape != hyps.shape or prob.dim() != 4 or label.shape != weight.shape or label.dim() != 3:
        raise ValueError(f"prob and hyps (B, D, h, w), label and weight (B, H, W); got "
                         f"{tuple(prob.shape)}, {tuple(hyps.shape)}, {tuple(label.shape)}, "
                         f"{tuple(weight.shape)}")
    b, y, x, lab, w = label_pixels(label, weight, tuple(prob.shape[-2:]))
    if len(lab) == 0:
        return prob.sum() * 0.0
    p = prob.permute(0, 2, 3, 1)[b, y, x].float()
    target = two_hot(hyps.detach().permute(0, 2, 3, 1)[b, y, x].float(), lab.float())
    ce = -(target * torch.log(p.clamp_min(1e-8))).sum(1)
    return (w * ce).sum() / w.sum()
