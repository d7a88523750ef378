"""Photometric refinement of a depth map around its current values (``depth.refine``, RefineConfig;
run by the depth stage's last pass, ``patchrecon.planes``).

The network's last stage steps about 1 % of the depth; on textured pixels the photos say more. Per
pixel the depths d·(1 + k·step), k = −steps … steps, are scored by the normalised cross-correlation
of a ``window``² patch of the grey photo with the best ``sources`` sources sampled there (per-pixel
depth, fronto-parallel patch; the mean of the two best of them, so one occluded source does not
decide); the best k is refined by a parabola through its neighbours. A pixel keeps its depth where
the photo is flat (patch variance below ``min_variance``), the best cost is above ``max_cost``
(1 − NCC), or the best k is an end of the search. Plane-filled pixels are refined too (held out,
seed 973: rich F@2 0.609 leaving them → 0.622 refining them, the weak presets +0.001).

Costs are kept as running minima (memory O(H·W), not a cost volume).
"""

from __future__ import annotations

import cv2
import numpy as np

from .config import RefineConfig


def _box(x: np.ndarray, window: int) -> np.ndarray:
    return cv2.boxFilter(x, -1, (window, window), borderType=cv2.BORDER_REFLECT)


def patch_cost(ref: np.ndarray, ref_mean: np.ndarray, ref_var: np.ndarray, src: np.ndarray,
               inside: np.ndarray, window: int) -> np.ndarray:
    """1 − NCC (H, W) of the reference grey photo with a sampled source ``src`` (H, W) over
    ``window``² patches; 2 (the worst) where the source does not see the pixel."""
    mean = _box(src, window)
    var = _box(src * src, window) - mean * mean
    cov = _box(ref * src, window) - ref_mean * mean
    ncc = cov / np.sqrt(np.maximum(ref_var * var, 1e-6))
    return np.where(inside, 1 - ncc, 2.0).astype(np.float32)


def refine_view(store, i: int, sources: list[int], depth: np.ndarray, fixed: np.ndarray,
                conf: RefineConfig) -> tuple[np.ndarray, int]:
    """``depth`` (H, W) of view ``i`` refined where the photos allow (``fixed`` (H, W) bool: pixels
    left alone) → (depth (H, W) float32, refined pixels). ``store``: the workspace's maps."""
    from .normals import pixel_rays
    from .planes import warp_source

    ref = store.grey(i)
    ref_mean = _box(ref, conf.window)
    ref_var = _box(ref * ref, conf.window) - ref_mean * ref_mean
    todo = (depth > 0) & ~fixed & (ref_var > conf.min_variance)
    if not todo.any() or not sources:
        return depth.astype(np.float32), 0
    d = depth.astype(np.float64)
    shape = depth.shape
    rays = pixel_rays(store.scene.views[i].scaled_K(shape[1], shape[0]), *shape)  # once, for every depth
    best_c = np.full(shape, np.inf, np.float32)
    best_k = np.zeros(shape, np.int32)
    left, right, prev = (np.full(shape, np.inf, np.float32) for _ in range(3))
    for k in range(-conf.steps, conf.steps + 1):
        dk = d * (1 + k * conf.step)  # every pixel moves: the patches of the refined ones stay whole
        per = [patch_cost(ref, ref_mean, ref_var, *warp_source(store, i, j, dk, rays), conf.window)
               for j in sources[:conf.sources]]
        per = np.sort(np.stack(per), axis=0)
        cost = per[:2].mean(axis=0) if len(per) > 1 else per[0]
        after_best = best_k == k - 1
        right[after_best] = cost[after_best]
        better = cost < best_c
        best_c[better], best_k[better] = cost[better], k
        left[better], right[better] = prev[better], np.inf
        prev = cost
        if k == 0:
            start_c = cost
    inner = (best_k > -conf.steps) & (best_k < conf.steps)
    curve = left - 2 * best_c + right
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.where(inner & (curve > 1e-6), 0.5 * (left - right) / curve, 0.0)
    use = todo & inner & (best_c < conf.max_cost) & (start_c - best_c > conf.min_gain)
    k = best_k + np.clip(np.nan_to_num(offset), -0.5, 0.5)
    out = np.where(use, d * (1 + k * conf.step), d).astype(np.float32)
    return out, int(use.sum())
