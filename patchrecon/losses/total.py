"""The unsupervised objective: L_SS per stage and L_MS = Σ_k μ_k·L_SS^(k) (PatchMVSNet Eq. 11–12).

L_SS = λ1·photo + λ2·SSIM + λ3·geometric + λ4·smooth + λ5·feature (+ λ6·pseudo on samples that
carry pseudo-labels, ``pseudo.py``), λ and μ from ``LossConfig``; a term whose weight is 0 is not
computed. Each stage's images and intrinsics are resized to the
stage's depth resolution. Stage graphs stay separate: every term of stage k depends only on stage
k's depth (the network detaches between stages); the multi-scale merged patch term uses the coarser
stage's *images*, not its depth (see ``multiscale.py``), so nothing crosses stages.

Single-scale backbones (``model_conf.backbone == 'mvsnet'``) use L_SS on their first (native 1/4
resolution) stage with weight 1. The geometric term needs ``out_best`` and the best-source sample;
without them it is skipped. The photometric terms apply to the reference depth only; ``best_k``
selects sources for the photometric term (SSIM averages all valid sources). Smoothness weights and
the geometric term use the same normalised loss images as the photometric terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..config import LossConfig, ModelConfig
from ..models.warping import scale_intrinsics
from .common import normalize_images, resize
from .feature import FeatureLoss, load_feature_net
from .geometric import geometric_loss
from .multiscale import merge, render_coarse
from .photometric import Rendered, render, rendered_loss
from .pseudo import pseudo_loss, pseudo_volume_loss
from .smooth import smooth_loss
from .ssim import ssim_loss


@dataclass
class StageInputs:
    """One view set at one stage's resolution."""

    images: torch.Tensor
    """(B, V, 3, h, w) loss images (normalised as ``LossConfig.image_norm``)."""
    K: torch.Tensor
    """(B, V, 3, 3) at (h, w)."""
    E: torch.Tensor
    """(B, V, 4, 4) cam_from_world."""


def stage_inputs(images: torch.Tensor, K: torch.Tensor, E: torch.Tensor,
                 size: tuple[int, int]) -> StageInputs:
    """Images (B, V, 3, H, W) and K (B, V, 3, 3) resized to ``size`` (h, w)."""
    H, W = images.shape[-2:]
    return StageInputs(resize(images, size), scale_intrinsics(K, size[1] / W, size[0] / H), E)


def _stages(out: dict) -> list[dict]:
    return out.get("stages") or [{"depth": out["depth"]}]


class UnsupervisedLoss(nn.Module):
    """``loss, terms = criterion(sample, out_ref, out_best=None)`` (shapes in INTERFACES.md).

    ``notes`` lists what the loss switched off by itself (the caller copies it into ``conf.notes``).
    """

    def __init__(self, conf: LossConfig, model_conf: ModelConfig | None = None):
        super().__init__()
        self.conf = conf
        self.single_scale = model_conf is not None and model_conf.backbone == "mvsnet"
        self.notes: list[str] = []
        self.feature: FeatureLoss | None = None
        if conf.w_feature > 0:
            net, note = load_feature_net(conf.vgg_weights)
            self.feature = FeatureLoss(net) if net is not None else None
            self.notes += [note] if note else []
        self.m = conf.patch_size if conf.photometric == "patch" else 1
        if conf.photometric not in ("patch", "pixel"):
            raise ValueError(f"loss.photometric must be 'patch' or 'pixel', not {conf.photometric!r}")
        if conf.smooth_norm not in ("range", "mean"):
            raise ValueError(f"loss.smooth_norm must be 'range' or 'mean', not {conf.smooth_norm!r}")
        if conf.pseudo_target not in ("depth", "volume", "both"):
            raise ValueError(f"loss.pseudo_target must be 'depth', 'volume' or 'both', "
                             f"not {conf.pseudo_target!r}")

    def stage_weights(self, n: int) -> list[float]:
        """μ for n stages (coarse→fine): the last n of ``stage_weights``."""
        mu = list(self.conf.stage_weights)
        if n > len(mu):
            raise ValueError(f"{n} stages but only {len(mu)} loss.stage_weights")
        return mu[len(mu) - n:]

    def forward(self, sample: dict, out_ref: dict, out_best: dict | None = None):
        images = sample["images"]
        if images.dim() != 5 or images.shape[1] < 2:
            raise ValueError(f"sample['images'] must be (B, V≥2, 3, H, W), got {tuple(images.shape)}")
        stages = _stages(out_ref)[:1] if self.single_scale else _stages(out_ref)
        best = _stages(out_best) if out_best is not None and "best_images" in sample else None
        norm = normalize_images(images, self.conf.image_norm)
        feats = self.feature.features(images) if self.feature is not None else None
        total, terms, prev = images.new_zeros(()), {}, None
        weights = [1.0] if self.single_scale else self.stage_weights(len(stages))
        for k, (stage, mu) in enumerate(zip(stages, weights, strict=True)):
            depth = stage["depth"]
            cur = stage_inputs(norm, sample["K"], sample["cam_from_world"], tuple(depth.shape[-2:]))
            parts = self.stage_terms(sample, cur, prev, depth, best[k]["depth"] if best else None, feats,
                                     stage)
            loss_k = sum(self.weight(name) * v for name, v in parts.items())
            total = total + mu * loss_k
            for name, v in parts.items():
                terms[f"stage{k}/{name}"] = v.detach()
                terms[name] = terms.get(name, 0.0) + mu * v.detach()
            prev = cur
        terms["total"] = total.detach()
        return total, terms

    def weight(self, name: str) -> float:
        c = self.conf
        return {"photo": c.w_photo, "ssim": c.w_ssim, "geometric": c.w_geometric, "smooth": c.w_smooth,
                "feature": c.w_feature, "pseudo": c.w_pseudo}[name]

    def stage_terms(self, sample: dict, cur: StageInputs, prev: StageInputs | None, depth: torch.Tensor,
                    depth_best: torch.Tensor | None, feats, stage: dict | None = None
                    ) -> dict[str, torch.Tensor]:
        """The unweighted terms of one stage whose weights are non-zero (``stage``: the model's record
        of it, whose probability volume the pseudo-labels' volume target needs)."""
        c, parts = self.conf, {}
        if c.w_photo > 0 or c.w_ssim > 0:
            r = self.render(cur, depth)
            if c.w_photo > 0:
                merged = self.merge_coarser(r, cur, prev, depth)
                parts["photo"] = rendered_loss(merged, c.best_k)
            if c.w_ssim > 0:
                parts["ssim"] = ssim_loss(r.ref, r.warped, r.valid)
        if c.w_geometric > 0 and depth_best is not None:
            parts["geometric"] = self.geometric(sample, cur, depth, depth_best)
        if c.w_smooth > 0:
            parts["smooth"] = smooth_loss(self.smooth_depth(depth, sample), cur.images[:, 0])
        if c.w_feature > 0 and feats is not None:
            parts["feature"] = self.feature(feats, depth, sample["K"], sample["cam_from_world"],
                                            tuple(sample["images"].shape[-2:]))
        if c.w_pseudo > 0 and "pseudo_depth" in sample:
            parts["pseudo"] = self.pseudo(sample, depth, stage or {})
        return parts

    def pseudo(self, sample: dict, depth: torch.Tensor, stage: dict) -> torch.Tensor:
        """The pseudo-label term of one stage, as ``loss.pseudo_target`` asks."""
        c, label, weight = self.conf, sample["pseudo_depth"], sample["pseudo_weight"]
        term = depth.sum() * 0.0
        if c.pseudo_target in ("depth", "both"):
            term = term + pseudo_loss(depth, label, weight, c.pseudo_beta)
        if c.pseudo_target in ("volume", "both"):
            if "prob" not in stage:
                raise ValueError("loss.pseudo_target='volume' needs the stages' probability volumes "
                                 "(a model that returns them while training)")
            term = term + pseudo_volume_loss(stage["prob"], stage["hyps"], label, weight)
        return term

    def render(self, cur: StageInputs, depth: torch.Tensor) -> Rendered:
        return render(cur.images[:, 0], cur.images[:, 1:], depth, cur.K[:, 0], cur.K[:, 1:], cur.E[:, 0],
                      cur.E[:, 1:], self.m)

    def merge_coarser(self, r: Rendered, cur: StageInputs, prev: StageInputs | None,
                      depth: torch.Tensor) -> Rendered:
        """The stage's patches merged with the previous stage's (patch loss of a cascade only)."""
        if prev is None or not self.conf.multiscale_merge or self.m == 1:
            return r
        coarse = render_coarse(prev.images[:, 0], prev.images[:, 1:], depth, cur.K[:, 0], prev.K[:, 1:],
                               cur.E[:, 0], cur.E[:, 1:], self.m)
        return merge(r, coarse)

    def geometric(self, sample: dict, cur: StageInputs, depth: torch.Tensor, depth_best: torch.Tensor):
        images, K = sample["best_images"][:, :1], sample["best_K"][:, :1]
        H, W = images.shape[-2:]
        hb, wb = depth_best.shape[-2:]
        K_best = scale_intrinsics(K[:, 0], wb / W, hb / H)
        return geometric_loss(cur.images[:, 0], depth, depth_best, cur.K[:, 0], K_best, cur.E[:, 0],
                              sample["best_cam_from_world"][:, 0])

    def smooth_depth(self, depth: torch.Tensor, sample: dict) -> torch.Tensor:
        """Depth in the units the smoothness weight was tuned in (see ``LossConfig.smooth_depth_scale``)."""
        if self.conf.smooth_norm == "mean":
            return depth / depth.mean(dim=(-2, -1), keepdim=True).clamp_min(1e-12)
        s = self.conf.smooth_depth_scale
        if s <= 0:
            return depth
        span = (sample["depth_max"] - sample["depth_min"]).to(depth.dtype).clamp_min(1e-12)
        return depth * (s / span).view(-1, 1, 1)
