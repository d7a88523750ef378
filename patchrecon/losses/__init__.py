"""Unsupervised losses of PatchMVSNet: photometric (pixel / patch, multi-scale merge), SSIM, robust
geometric consistency, edge-aware smoothness, VGG-16 feature alignment, and the robust regression on
pseudo-labels of self-training (or their probability-volume target); ``total.UnsupervisedLoss``
assembles them from ``LossConfig``. ``LOSSES`` maps a term's name to its function / module."""

from __future__ import annotations

from .feature import FeatureLoss
from .geometric import geometric_loss
from .photometric import patch_loss, pixel_loss
from .pseudo import pseudo_loss, pseudo_volume_loss
from .smooth import smooth_loss
from .ssim import ssim_loss

LOSSES = {
    "pixel": pixel_loss,
    "patch": patch_loss,
    "ssim": ssim_loss,
    "geometric": geometric_loss,
    "smooth": smooth_loss,
    "feature": FeatureLoss,
    "pseudo": pseudo_loss,
    "pseudo_volume": pseudo_volume_loss,
}

__all__ = ["LOSSES"]
