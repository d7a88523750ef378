"""Dark-backdrop carving: objects shot on a black cloth (turntable captures such as templeSR and
dinoSR) have a silhouette in every photo, and a fused point that lands on the backdrop in some photo
that sees it is not on the object — a depth that bled across the object's edge, or the cloth itself.
The visual-hull test of silhouette-based MVS (PMVS's optional silhouettes) applied to the photos'
own underexposed pixels; nothing is carved where the photos have no such backdrop.

``detect`` decides from the photos (``FusionConfig.backdrop`` 'auto'); ``Backdrop`` reads each view's
mask once (kept as packed bits: a cluster-by-cluster fusion carves every cluster against every view
without reading the photos again) and carves the points.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..evaluation.masks import project_pixels
from ..utils import brightest
from .merge import Cloud
from .store import MapStore

SAMPLE_VIEWS = 24
"""Views whose photos ``detect`` reads (spread over the scene); large scenes are not read twice."""


def dark_share(store: MapStore, i: int, level: float) -> float:
    """Share of view ``i``'s pixels whose brightest channel is at most ``level`` grey levels."""
    return float((brightest(store.colors(i)) <= level).mean())


def detect(store: MapStore, views: list[int], level: float, share: float) -> tuple[bool, float]:
    """(backdrop?, median dark share of the sampled photos): a backdrop when the median photo has
    at least ``share`` of its pixels at or below ``level``."""
    if not views or level <= 0:
        return False, 0.0
    pick = np.linspace(0, len(views) - 1, min(SAMPLE_VIEWS, len(views))).round().astype(int)
    median = float(np.median([dark_share(store, views[k], level) for k in sorted(set(pick.tolist()))]))
    return median >= share, median


def backdrop_mask(store: MapStore, i: int, level: float, margin: int) -> np.ndarray:
    """(H, W) bool at the depth map's size: pixels at or below ``level`` whose whole
    (2·margin+1)² neighbourhood is too (the silhouette's edge, ``margin`` px wide, is not backdrop)."""
    h, w = store.depth(i).shape
    dark = (brightest(store.colors(i)) <= level).reshape(h, w).astype(np.uint8)
    if margin > 0:
        dark = cv2.erode(dark, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
    return dark > 0


class Backdrop:
    """The backdrop masks of ``views`` (``backdrop_mask``), read once, and the carving against them."""

    def __init__(self, store: MapStore, views: list[int], level: float, margin: int):
        self.scene = store.scene
        self.masks: dict[int, tuple[np.ndarray, tuple[int, int]]] = {}
        for i in views:
            mask = backdrop_mask(store, i, level, margin)
            self.masks[i] = (np.packbits(mask, axis=None), mask.shape)

    def mask(self, i: int) -> np.ndarray:
        """(H, W) bool backdrop of view ``i`` at its depth map's size."""
        bits, shape = self.masks[i]
        return np.unpackbits(bits, count=shape[0] * shape[1]).reshape(shape).astype(bool)

    def carve(self, cloud: Cloud) -> tuple[Cloud, int]:
        """Remove the points that land on the backdrop of any view (in front of the camera, inside the
        image) → (kept cloud, points removed)."""
        if len(cloud) == 0:
            return cloud, 0
        keep = np.ones(len(cloud), bool)
        for i in self.masks:
            mask = self.mask(i)
            inside, row, col, _ = project_pixels(cloud.xyz, self.scene.views[i], *mask.shape)
            hit = np.flatnonzero(inside & keep)
            keep[hit[mask[row[hit].astype(np.int64), col[hit].astype(np.int64)]]] = False
        return cloud.take(keep), int((~keep).sum())
