"""Photometric refinement of a depth map around its current values, PatchMatch-like (``depth.refine``,
RefineConfig; run by the depth stage's last pass, ``patchrecon.planes``).

The network's last stage steps about 1 % of the depth and is sometimes wrong by more; on textured
pixels the photos say more. A depth is scored by the normalised cross-correlation of a ``window``²
patch of the grey photo with the best ``sources`` sources sampled there (each pixel of the patch at
its own depth; the mean of the two best sources, so one occluded source does not decide). Each of
``rounds`` rounds:

- **propagation**: every pixel tries the depths of its neighbours ``propagate`` pixels away (left,
  right, up, down) and keeps the one that scores best, which mends a wrong patch from a right one
  next to it (the network's errors beyond the search's reach);
- **search**: the depths d·(1 + k·step), k = −steps … steps; the best k refined by a parabola
  through its neighbours.

A pixel keeps its depth where the photo is flat (patch variance below ``min_variance``), the best
cost is above ``max_cost`` (1 − NCC), or the best k is an end of the search. Plane-filled pixels
are refined too (seed 951, 12 views 480×360, leaving them alone: depth within 1 % +0.003 but F@2
facade_weak 0.268 → 0.265, weak 0.376 → 0.374). Large maps get fewer rounds (``budget``). Costs are
kept as running minima (memory O(H·W), not a cost volume).
"""

from __future__ import annotations

import cv2
import numpy as np

from .config import RefineConfig
from .planes import turned_rays, warp_source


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


def _shifted(d: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """``d`` (H, W) moved by (dx, dy) pixels, 0 where nothing moved in."""
    out = np.zeros_like(d)
    h, w = d.shape
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = \
        d[max(-dy, 0):h + min(-dy, 0), max(-dx, 0):w + min(-dx, 0)]
    return out


def _cost(store, i, sources, dk, rays, ref, ref_mean, ref_var, conf) -> np.ndarray:
    """(H, W): the mean of the two best sources' ``patch_cost`` at depth ``dk`` (H, W); ``rays``:
    {source: ``planes.turned_rays``}."""
    per = np.stack([patch_cost(ref, ref_mean, ref_var, *warp_source(store, i, j, dk, rays[j]), conf.window)
                    for j in sources[:conf.sources]])
    if len(per) <= 2:
        return per.mean(axis=0)
    if len(per) == 3:
        return 0.5 * (per.sum(axis=0) - per.max(axis=0))
    return np.partition(per, 1, axis=0)[:2].mean(axis=0)


def propagate(store, i: int, sources: list[int], d: np.ndarray, todo: np.ndarray, rays, ref, ref_mean,
              ref_var, conf: RefineConfig) -> np.ndarray:
    """PatchMatch-like propagation: every pixel of ``todo`` (H, W) tries its neighbours' depths in
    ``d`` (H, W) at the ``conf.propagate`` offsets and keeps the best where it matches and lowers its
    cost by ``min_gain`` → depth (H, W)."""
    best = d.copy()
    best_c = _cost(store, i, sources, d, rays, ref, ref_mean, ref_var, conf)
    start_c = best_c.copy()
    for off in conf.propagate:
        for dx, dy in ((off, 0), (-off, 0), (0, off), (0, -off)):
            cand = _shifted(d, dx, dy)
            c = _cost(store, i, sources, cand, rays, ref, ref_mean, ref_var, conf)
            better = (c < best_c) & (cand > 0)
            best[better], best_c[better] = cand[better], c[better]
    use = todo & (start_c - best_c > conf.min_gain) & (best_c < conf.max_cost)
    return np.where(use, best, d)


def refine_view(store, i: int, sources: list[int], depth: np.ndarray, fixed: np.ndarray,
                conf: RefineConfig) -> tuple[np.ndarray, int, np.ndarray | None]:
    """``depth`` (H, W) of view ``i`` refined where the photos allow (``fixed`` (H, W) bool: pixels
    left alone) → (depth (H, W) float32, refined pixels, photometric confidence (H, W) float32: 1 −
    cost / 2 at the final depth on the textured pixels, 1 elsewhere; None unless
    ``conf.confidence``). ``store``: the workspace's maps."""
    from .normals import pixel_rays

    ref = store.grey(i)
    ref_mean = _box(ref, conf.window)
    ref_var = _box(ref * ref, conf.window) - ref_mean * ref_mean
    todo = (depth > 0) & ~fixed & (ref_var > conf.min_variance)
    if not todo.any() or not sources:
        return depth.astype(np.float32), 0, np.ones(depth.shape, np.float32) if conf.confidence else None
    d = depth.astype(np.float64)
    shape = depth.shape
    rays = pixel_rays(store.scene.views[i].scaled_K(shape[1], shape[0]), *shape)
    turned = {j: turned_rays(store, i, j, rays) for j in sources[:conf.sources]}  # once, for every depth
    photo = (turned, ref, ref_mean, ref_var, conf)
    for _ in range(rounds(conf, depth.size)):
        if conf.propagate:
            d = propagate(store, i, sources, d, todo, *photo)
        d = search(store, i, sources, d, todo, *photo)
    changed = todo & (np.abs(d - depth) > 1e-6 * depth)
    if not conf.confidence:
        return d.astype(np.float32), int(changed.sum()), None
    cost = _cost(store, i, sources, d, *photo)  # one more evaluation, at the final depth
    photometric = np.where(todo, np.clip(1 - 0.5 * cost, 0, 1), 1).astype(np.float32)
    return d.astype(np.float32), int(changed.sum()), photometric


def rounds(conf: RefineConfig, pixels: int) -> int:
    """Rounds for a map of ``pixels``: ``conf.rounds``, fewer where they would pass ``conf.budget``
    megapixel-rounds, at least one.

    Example:
        >>> [rounds(RefineConfig(rounds=6, budget=2.0), n) for n in (320 * 240, 1000 * 750, 2000 * 1500)]
        [6, 2, 1]
    """
    if conf.budget <= 0:
        return conf.rounds
    return min(conf.rounds, max(1, int(conf.budget * 1e6 // pixels)))


def search(store, i: int, sources: list[int], d: np.ndarray, todo: np.ndarray, rays, ref, ref_mean,
           ref_var, conf: RefineConfig) -> np.ndarray:
    """The depths d·(1 + k·step), |k| ≤ steps, around ``d`` (H, W): the best of them, refined by a
    parabola, where it matches and beats the current depth by ``min_gain`` → depth (H, W)."""
    shape = d.shape
    best_c = np.full(shape, np.inf, np.float32)
    best_k = np.zeros(shape, np.int32)
    left, right, prev = (np.full(shape, np.inf, np.float32) for _ in range(3))
    for k in range(-conf.steps, conf.steps + 1):
        dk = d * (1 + k * conf.step)  # every pixel moves: the patches of the refined ones stay whole
        cost = _cost(store, i, sources, dk, rays, ref, ref_mean, ref_var, conf)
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
    return np.where(use, d * (1 + k * conf.step), d)
