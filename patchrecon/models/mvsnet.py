"""MVSNet backbone (one stage at 1/4 resolution) and the input handling shared with the cascade.

Inputs of every backbone (INTERFACES.md)::

    images (B, V, 3, H, W) in [0, 1], view 0 = reference; K (B, V, 3, 3) at (H, W), OpenCV centres;
    cam_from_world (B, V, 4, 4); depth_min, depth_max (B,), or (B, H, W) per-pixel ranges (the
    first sweep then spans each pixel's own range, the finer stages use its own step)

Any H, W: the model pads bottom / right (replicate) to a multiple of 32 — which leaves K unchanged —
and crops every output back: the stage at scale s returns ceil(H·s) × ceil(W·s) pixels whose
intrinsics are ``warping.scale_intrinsics(K, s)`` with s = ``stage["scale"]`` exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig
from ..errors import PatchreconError
from . import spacing
from .costvolume import rows_for_budget, variance_volume
from .modules import (
    CostRegNet,
    FeatureNet,
    confidence_sum4,
    pad_to_multiple,
    standardize_images,
    to_channels_last,
)
from .warping import feature_table, homography_taps, relative_pose, scale_intrinsics

PAD_MULTIPLE = 32
"""Images are padded to this multiple (three ×2 down-samplings in the 2D net, three in the 3D U-Net)."""


@dataclass
class Inputs:
    """Validated, padded network inputs."""

    images: torch.Tensor
    """(B, V, 3, Hp, Wp) standardised, padded."""
    K: torch.Tensor
    """(B, V, 3, 3) float32 at (Hp, Wp) (= at (H, W): padding is bottom / right)."""
    src_from_ref: list[torch.Tensor]
    """V−1 tensors (B, 4, 4)."""
    depth_min: torch.Tensor
    """(B,) the nearest of the range (of every pixel's range when they are per pixel)."""
    depth_max: torch.Tensor
    size: tuple[int, int]
    """Original (H, W)."""
    pixel_range: tuple[torch.Tensor, torch.Tensor] | None = None
    """Per-pixel (near, far), each (B, Hp, Wp) padded, or None for one range per sample."""

    def range_at(self, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(near, far) at a stage of ``size`` (h, w) = Hp / s: (B, h, w) (the nearest / farthest of
        the pixels each covers), or (B, 1, 1) without per-pixel ranges."""
        if self.pixel_range is None:
            return self.depth_min[:, None, None], self.depth_max[:, None, None]
        lo, hi = self.pixel_range
        k = lo.shape[-1] // size[1]
        if k == 1:
            return lo, hi
        return -F.max_pool2d(-lo[:, None], k)[:, 0], F.max_pool2d(hi[:, None], k)[:, 0]


def check_inputs(images, K, cam_from_world, depth_min, depth_max) -> None:
    """Shape checks at the public entry point (raise PatchreconError with the offending shape)."""
    if images.dim() != 5 or images.shape[2] != 3:
        raise PatchreconError(f"images must be (B, V, 3, H, W), got {tuple(images.shape)}")
    B, V = images.shape[:2]
    if V < 2:
        raise PatchreconError(f"need a reference and at least one source view, got V={V}")
    if tuple(K.shape) != (B, V, 3, 3) or tuple(cam_from_world.shape) != (B, V, 4, 4):
        raise PatchreconError(f"K {tuple(K.shape)} / cam_from_world {tuple(cam_from_world.shape)} "
                              f"do not match images {tuple(images.shape)}")
    H, W = images.shape[-2:]
    if depth_min.shape != depth_max.shape or tuple(depth_min.shape) not in ((B,), (B, H, W)):
        raise PatchreconError(f"depth_min/max must be (B,)=({B},) or (B, H, W)=({B}, {H}, {W}), got "
                              f"{tuple(depth_min.shape)} / {tuple(depth_max.shape)}")


def prepare_inputs(images, K, cam_from_world, depth_min, depth_max) -> Inputs:
    """Check, standardise and pad the inputs; relative poses of the sources (fp32 geometry)."""
    check_inputs(images, K, cam_from_world, depth_min, depth_max)
    H, W = images.shape[-2:]
    x = standardize_images(images.float())
    x, _ = pad_to_multiple(x, PAD_MULTIPLE)
    E = cam_from_world.float()
    T = [relative_pose(E[:, 0], E[:, v]) for v in range(1, E.shape[1])]
    lo, hi = depth_min.float(), depth_max.float()
    if lo.dim() == 1:
        return Inputs(x, K.float(), T, lo, hi, (H, W))
    pixel = tuple(pad_to_multiple(r, PAD_MULTIPLE)[0] for r in (lo, hi))
    return Inputs(x, K.float(), T, lo.flatten(1).amin(1), hi.flatten(1).amax(1), (H, W), pixel)


class FeatureCache:
    """The 2D features of the views a depth job has seen, kept for the next references that use them
    as sources (each view is the source of several): least recently used dropped first, at most
    ``budget_mb`` MiB held. Only in inference (``MVSBase.view_features`` with ``view_keys``): the
    features of an image do not depend on the other views, so the maps are the same bit for bit."""

    def __init__(self, budget_mb: float):
        self.budget = int(budget_mb * 2**20)
        self._held: dict = {}
        self.hits = self.misses = 0

    def get(self, key) -> list[torch.Tensor] | None:
        feats = self._held.pop(key, None)
        if feats is None:
            self.misses += 1
            return None
        self.hits += 1
        self._held[key] = feats
        return feats

    def put(self, key, feats: list[torch.Tensor]) -> None:
        self._held[key] = feats
        while self._held and self.nbytes() > self.budget:
            self._held.pop(next(iter(self._held)))

    def nbytes(self) -> int:
        return sum(f.numel() * f.element_size() for feats in self._held.values() for f in feats)


class MVSBase(nn.Module):
    """Shared machinery: per-view features, one cost-volume stage, output assembly."""

    def __init__(self, conf: ModelConfig):
        super().__init__()
        self.conf = conf
        self.channels_last = conf.channels_last
        self.feature_cache: FeatureCache | None = None
        """Set by the depth stage (``depth.DepthJob``); forward's ``view_keys`` then name the views."""

    def view_features(self, feature_net: nn.Module, images: torch.Tensor,
                      view_keys: tuple | None = None) -> list[list[torch.Tensor]]:
        """Run the 2D net view by view (bounded memory): [stage][view] → (B, C_k, h_k, w_k). With
        ``view_keys`` (one hashable per view: it must name the image as it is before the padding,
        e.g. view and size), a ``feature_cache`` and no autograd, a view's features come from the
        cache when it holds them under that key, shape and precision."""
        cache = self.feature_cache if view_keys is not None and not torch.is_grad_enabled() else None
        per_view = []
        for v in range(images.shape[1]):
            x = images[:, v]
            key = None if cache is None else (view_keys[v], tuple(x.shape), torch.is_autocast_enabled("cpu"))
            feats = None if cache is None else cache.get(key)
            if feats is None:
                if self.channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
                feats = list(feature_net(x))
                if cache is not None:
                    cache.put(key, feats)
            per_view.append(feats)
        return [list(stage) for stage in zip(*per_view, strict=True)]

    def stage(self, feats, K_ref, K_src, T, hyps, reg: nn.Module, inverse: torch.Tensor) -> dict:
        """One plane sweep: variance volume → 3D U-Net → softmax → depth and confidence.

        Args:
            feats: V tensors (B, C, h, w), reference first; K_ref / K_src[i] (B, 3, 3) at (h, w).
            T: V−1 src_from_ref (B, 4, 4); hyps: (B, D, h, w), increasing in depth along D;
            inverse: (B,) bool, the samples whose hypotheses are spaced in inverse depth (their
            soft-argmax is taken in inverse depth, ``spacing.regress``).
        Returns:
            {"depth" (B, h, w), "confidence" (B, h, w), "prob" (B, D, h, w), "hyps"}.
        """
        B, C, h, w = feats[0].shape
        D = hyps.shape[1]
        dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else torch.float32
        # float32 tables: the samples go straight into float32 sums (mixed-dtype in-place ops copy)
        tables = [feature_table(f, torch.float32) for f in feats[1:]]

        def taps(i, hyps_rows, r0):
            K_rows = K_ref.clone()
            K_rows[:, 1, 2] -= r0  # the band starts at row r0 of the reference
            return homography_taps((h, w), K_rows, K_src[i], T[i], hyps_rows)

        held = 0 if torch.is_grad_enabled() else len(tables)  # inference keeps all samples of a band
        rows = rows_for_budget(C, D, w, self.conf.cost_chunk_mb, held)
        volume = variance_volume(feats[0], tables, taps, hyps.detach(), rows, out_dtype=dtype)
        if not self.channels_last:
            volume = volume.contiguous()
        logits = reg(volume).float()
        del volume
        prob = torch.softmax(logits, dim=1)
        depth = spacing.regress(prob, hyps, inverse)
        return {"depth": depth, "confidence": confidence_sum4(prob), "prob": prob, "hyps": hyps}

    @staticmethod
    def crop(x: torch.Tensor, size: tuple[int, int], scale: float) -> torch.Tensor:
        """Crop a padded (…, h, w) map or volume back to ceil(H·s) × ceil(W·s)."""
        return x[..., : math.ceil(size[0] * scale), : math.ceil(size[1] * scale)]

    def stage_record(self, out: dict, size: tuple[int, int], scale: float) -> dict:
        """One stage as the losses see it: depth / confidence (B, h, w) cropped, its scale, and while
        gradients are on (training) its probability volume and hypotheses (B, D, h, w) for the
        pseudo-labels' volume target (``losses.pseudo.pseudo_volume_loss``)."""
        rec = {"depth": self.crop(out["depth"], size, scale),
               "confidence": self.crop(out["confidence"], size, scale), "scale": scale}
        if torch.is_grad_enabled():
            rec["prob"] = self.crop(out["prob"], size, scale)
            rec["hyps"] = self.crop(out["hyps"], size, scale)
        return rec


class MVSNet(MVSBase):
    """MVSNet: FeatureNet (C = feature_channels[0]) at 1/4, num_depths[0] planes, one 3D U-Net."""

    def __init__(self, conf: ModelConfig):
        super().__init__(conf)
        c = conf.feature_channels[0]
        self.features = FeatureNet(c)
        self.reg = CostRegNet(c, conf.reg_channels)
        self.num_depths = conf.num_depths[0]
        if self.channels_last:
            to_channels_last(self)

    def forward(self, images, K, cam_from_world, depth_min, depth_max, view_keys: tuple | None = None
                ) -> dict:
        """See the module docstring (``view_keys``: ``view_features``); returns depth / confidence
        (B, H, W) and one stage at 1/4."""
        inp = prepare_inputs(images, K, cam_from_world, depth_min, depth_max)
        feats = self.view_features(self.features, inp.images, view_keys)[0]
        h, w = feats[0].shape[-2:]
        Ks = scale_intrinsics(inp.K, 0.25)
        inverse = spacing.inverse_mask(self.conf, inp.depth_min, inp.depth_max)
        hyps = spacing.sweep_planes(*inp.range_at((h, w)), self.num_depths, inverse).expand(-1, -1, h, w)
        out = self.stage(feats, Ks[:, 0], [Ks[:, v] for v in range(1, Ks.shape[1])], inp.src_from_ref, hyps,
                         self.reg, inverse)
        stage = self.stage_record(out, inp.size, 0.25)
        full = [F.interpolate(out[k][:, None], scale_factor=4.0, mode="bilinear", align_corners=False)[:, 0]
                for k in ("depth", "confidence")]
        return {"depth": self.crop(full[0], inp.size, 1.0), "confidence": self.crop(full[1], inp.size, 1.0),
                "stages": [stage]}
