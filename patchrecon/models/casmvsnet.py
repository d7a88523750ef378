"""CascadeMVSNet backbone (the paper's default, PatchMVSNet-MS): FPN features, coarse→fine sweeps.

Stage k (scale 1/4, 1/2, 1 for three stages) sweeps ``num_depths[k]`` hypotheses. Stage 1 samples
[depth_min, depth_max] uniformly; stage k > 1 samples per pixel around the up-sampled, detached
previous depth: [d − n_k·γ_k/2, d + n_k·γ_k/2] (n_k samples, ends included), γ_k = ratio_k ×
interval_scale × base interval, the window shifted up where it would reach below a positive floor.
A sample whose range is wide (``spacing``) sweeps stage 1 evenly in inverse depth — fine near the
camera, coarse far away — and the finer stages search around it as above, in depth: their steps
(and so the final precision) are those of an evenly spaced sweep.
Inputs / outputs: see ``mvsnet`` (any H, W; padded to 32 inside and cropped back).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig
from ..errors import PatchreconError
from . import spacing
from .modules import FPN, CostRegNet, to_channels_last
from .mvsnet import MVSBase, prepare_inputs
from .warping import scale_intrinsics

MIN_DEPTH_FRACTION = 0.5
"""Cascade hypotheses stay above this fraction of depth_min (positive depth, window shifted up)."""


def base_interval(depth_min: torch.Tensor, depth_max: torch.Tensor, n1: int, ratio1: float) -> torch.Tensor:
    """(B,) base hypothesis interval of the cascade.

    Choice (DTU convention: 192 × 2.5 mm ≈ the 425–935 mm range, stage 1 = 48 × 4 intervals): the
    base interval is range / (n_1 · ratio_1), so stage 1's nominal spacing ratio_1 × base equals
    its uniform spacing over the range and interval_scale (1.06) widens the finer stages only.
    """
    return (depth_max - depth_min) / (n1 * ratio1)  # range = n_1 · ratio_1 · base (DTU: 48·4·2.5 mm)


def cascade_hypotheses(
    prev: torch.Tensor, n: int, interval: torch.Tensor, floor: torch.Tensor
) -> torch.Tensor:
    """Per-pixel hypotheses centred on ``prev``: n samples spanning n·interval, kept ≥ floor.

    Args:
        prev: (B, h, w) up-sampled previous depth (detached by the caller); interval, floor: (B, h, w)
            per pixel, or (B, 1, 1).
    Returns:
        (B, n, h, w) increasing along n; mean = prev wherever the window is not shifted.

    Example:
        >>> one = torch.ones(1, 1, 1)
        >>> h = cascade_hypotheses(5 * one, 4, one, 0.1 * one)
        >>> [round(x, 4) for x in h.flatten().tolist()]
        [3.0, 4.3333, 5.6667, 7.0]
    """
    span = (n * interval).expand_as(prev)
    low = torch.maximum(prev - span / 2, floor.expand_as(prev))
    t = torch.linspace(0.0, 1.0, n, device=prev.device, dtype=torch.float32)
    return low.unsqueeze(1) + span.unsqueeze(1) * t.view(1, n, 1, 1)


class CascadeMVSNet(MVSBase):
    """CasMVSNet: FPN (feature_channels coarse→fine), one 3D U-Net per stage, full-res output."""

    def __init__(self, conf: ModelConfig):
        super().__init__(conf)
        n = len(conf.num_depths)
        if not (len(conf.feature_channels) == n == len(conf.interval_ratios)) or not 1 <= n <= 3:
            raise PatchreconError(
                "casmvsnet needs 1–3 stages with one entry each in "
                f"feature_channels {conf.feature_channels}, num_depths {conf.num_depths} "
                f"and interval_ratios {conf.interval_ratios}"
            )
        self.features = FPN(tuple(conf.feature_channels))
        self.regs = nn.ModuleList(CostRegNet(c, conf.reg_channels) for c in conf.feature_channels)
        self.scales = [0.25 * 2**k for k in range(n)]
        if self.channels_last:
            to_channels_last(self)

    def forward(self, images, K, cam_from_world, depth_min, depth_max, view_keys: tuple | None = None
                ) -> dict:
        """See the module docstring (``view_keys``: ``MVSBase.view_features``). Returns depth /
        confidence (B, H, W) and the stages coarse→fine."""
        conf = self.conf
        inp = prepare_inputs(images, K, cam_from_world, depth_min, depth_max)
        feats = self.view_features(self.features, inp.images, view_keys)
        inverse = spacing.inverse_mask(conf, inp.depth_min, inp.depth_max)
        stages, prev = [], None
        for k, scale in enumerate(self.scales):
            h, w = feats[k][0].shape[-2:]
            hyps = self.hypotheses(k, prev, inp, (h, w), inverse)
            Ks = scale_intrinsics(inp.K, scale)
            out = self.stage(feats[k], Ks[:, 0], [Ks[:, v] for v in range(1, Ks.shape[1])], inp.src_from_ref,
                             hyps, self.regs[k], inverse if k == 0 else torch.zeros_like(inverse))
            prev = out["depth"]
            stages.append(self.stage_record(out, inp.size, scale))
        depth, confidence = prev, out["confidence"]
        if self.scales[-1] != 1.0:
            up = 1.0 / self.scales[-1]
            depth, confidence = (F.interpolate(x[:, None], scale_factor=up, mode="bilinear",
                                               align_corners=False)[:, 0] for x in (depth, confidence))
        return {"depth": self.crop(depth, inp.size, 1.0), "confidence": self.crop(confidence, inp.size, 1.0),
                "stages": stages}

    def hypotheses(self, k, prev, inp, size, inverse) -> torch.Tensor:
        """(B, n_k, h, w): planes over the range for stage 0 (in inverse depth where ``inverse`` (B,)),
        else around the detached up-sampled ``prev``; with per-pixel ranges, each pixel's own
        range, base interval and floor (``Inputs.range_at``)."""
        conf = self.conf
        n = conf.num_depths[k]
        lo, hi = inp.range_at(size)
        if k == 0:
            return spacing.sweep_planes(lo, hi, n, inverse).expand(-1, -1, *size)
        up = F.interpolate(prev.detach()[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]
        interval = base_interval(lo, hi, conf.num_depths[0], conf.interval_ratios[0])
        gamma = conf.interval_ratios[k] * conf.interval_scale * interval
        return cascade_hypotheses(up, n, gamma, MIN_DEPTH_FRACTION * lo)
