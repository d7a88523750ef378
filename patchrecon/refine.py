"""Photometric refinement of a depth map around its current values, PatchMatch-like (``depth.refine``,
RefineConfig; run by the depth stage's last pass, ``patchrecon.planes``).

The network's last stage steps about 1 % of the depth and is sometimes wrong by more; on textured
pixels the photos say more. A depth is scored by the normalised cross-correlation of a ``window``²
patch of the grey photo with the best ``sources`` sources sampled there (each pixel of the patch at
its own depth; the mean of the two best sources, so one occluded source does not decide). Each of
``rounds`` rounds:

- **propagation**: every pixel tries the depths of its neighbours ``propagate`` pixels away (left,
  right, up, down; on maps wider than ``propagate_width`` the offsets grow with the width) and keeps
  the one that scores best, which mends a wrong patch from a right one next to it (the network's
  errors beyond the search's reach);
- **search**: the depths d·(1 + k·step), k = −steps … steps; the best k refined by a parabola
  through its neighbours.

A pixel keeps its depth where the photo is flat (patch variance below ``min_variance``), the best
cost is above ``max_cost`` (1 − NCC), or the best k is an end of the search. Plane-filled pixels
are refined too (seed 951, 12 views 480×360, leaving them alone: depth within 1 % +0.003 but F@2
facade_weak 0.268 → 0.265, weak 0.376 → 0.374). Large maps get fewer rounds (``budget``). Costs are
kept as running minima (memory O(H·W), not a cost volume), and computed only on the pixels being
refined, from the sources sampled on their patches alone (``Scorer``: on templeSR that is 37 % and
48 % of the pixels; the pass took 0.78 of its former CPU time, ``pipelines/bench_planes.py``, with
the same maps within float rounding).
"""

from __future__ import annotations

import cv2
import numpy as np

from .config import RefineConfig
from .planes import seen_at, turned_rays


def _box(x: np.ndarray, window: int) -> np.ndarray:
    return cv2.boxFilter(x, -1, (window, window), borderType=cv2.BORDER_REFLECT)


def patch_stats(grey: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (H, W) of the ``window``² patches of a grey photo (H, W)."""
    mean = _box(grey, window)
    return mean, _box(grey * grey, window) - mean * mean


def _ncc_cost(ref_mean, ref_var, mean, sq, cross, inside) -> np.ndarray:
    """1 − NCC from the patch means (any shape, all alike): the reference's mean and variance, the
    source's mean and mean square, the mean of their product; 2 where ``inside`` is False."""
    var = sq - mean * mean
    cov = cross - ref_mean * mean
    ncc = cov / np.sqrt(np.maximum(ref_var * var, 1e-6))
    return np.where(inside, 1 - ncc, 2.0).astype(np.float32)


def _shifted(d: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """``d`` (H, W) moved by (dx, dy) pixels, 0 where nothing moved in."""
    out = np.zeros_like(d)
    h, w = d.shape
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = \
        d[max(-dy, 0):h + min(-dy, 0), max(-dx, 0):w + min(-dx, 0)]
    return out


MAP_WIDTH = 4096
"""Row length of the sampling maps handed to ``cv2.remap`` (it takes fewer than 32767 columns)."""


class Scorer:
    """The cost of depths of view ``i`` on the pixels being refined (``todo`` (H, W) bool): the mean of
    the two best of ``sources`` (the first ``conf.sources``) of 1 − NCC of a ``window``² patch of the
    grey photos (2 where the source does not see the pixel), the same figure as on the whole map,
    computed only where it is read. A source is sampled only on the patches of those pixels
    (``support``: ``todo`` grown by half a window); every other pixel reads 0, which no patch of a
    refined pixel reaches. The patch sums are taken on the whole map (OpenCV's box filter) and read
    at the refined pixels. Each source's turned rays are computed once, for every depth."""

    def __init__(self, store, i: int, sources: list[int], todo: np.ndarray, conf: RefineConfig,
                 ref_stats: tuple[np.ndarray, np.ndarray]):
        """``ref_stats``: the reference grey photo's patch mean and variance (H, W) (``patch_stats``)."""
        from .normals import pixel_rays

        self.shape, self.window = todo.shape, conf.window
        self.ref = store.grey(i)
        ref_mean, ref_var = ref_stats
        grown = cv2.dilate(todo.astype(np.uint8), np.ones((conf.window, conf.window), np.uint8))
        self.support = np.flatnonzero(grown)
        self.todo = np.flatnonzero(todo)
        self.todo_in_support = np.searchsorted(self.support, self.todo)
        self.ref_mean, self.ref_var = ref_mean.ravel()[self.todo], ref_var.ravel()[self.todo]
        h, w = self.shape
        rays = pixel_rays(store.scene.views[i].scaled_K(w, h), h, w).reshape(-1, 3)[self.support]
        self.sources = [self._source(store, i, j, rays) for j in sources[:conf.sources]]
        n = len(self.support)
        self.rows = -(-n // MAP_WIDTH)
        self.pad = self.rows * MAP_WIDTH - n
        self.sampled = np.zeros(h * w, np.float32)  # only the support's entries are ever written

    @staticmethod
    def _source(store, i: int, j: int, rays: np.ndarray) -> tuple:
        """Source ``j`` for the support's ``rays`` (S, 3): (its ``planes.turned_rays``, K, grey photo)."""
        hj, wj = store.depth(j).shape
        return turned_rays(store, i, j, rays), store.scene.views[j].scaled_K(wj, hj), store.grey(j)

    def at_support(self, depth: np.ndarray) -> np.ndarray:
        """A depth map (H, W) → its values on the support (S,)."""
        return depth.ravel()[self.support]

    def at_todo(self, depth: np.ndarray) -> np.ndarray:
        """A depth map (H, W) → its values on the refined pixels (T,)."""
        return depth.ravel()[self.todo]

    def sample(self, source: tuple, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Source ``source``'s grey photo at the support's pixels seen at ``depth`` (S,) → (values (S,)
        float32, inside (S,) bool); ``planes.warp_source`` on the support."""
        turned, K, grey = source
        u, v, inside = seen_at(turned, depth, K, grey.shape)
        pad = np.full(self.pad, -1, np.float32)
        maps = [np.concatenate([x, pad]).reshape(self.rows, MAP_WIDTH) for x in (u, v)]
        return cv2.remap(grey, *maps, cv2.INTER_LINEAR).ravel()[:len(inside)], inside

    def per_source(self, source: tuple, depth: np.ndarray) -> np.ndarray:
        """1 − NCC (T,) of one source at ``depth`` (S,)."""
        values, inside = self.sample(source, depth)
        src = self.sampled
        src[self.support] = values
        src = src.reshape(self.shape)
        at = self.todo
        mean = _box(src, self.window).ravel()[at]
        sq = _box(src * src, self.window).ravel()[at]
        cross = _box(self.ref * src, self.window).ravel()[at]
        return _ncc_cost(self.ref_mean, self.ref_var, mean, sq, cross, inside[self.todo_in_support])

    def cost(self, depth: np.ndarray) -> np.ndarray:
        """(T,): the mean of the two best sources' costs at ``depth`` (S,) on the support."""
        per = np.stack([self.per_source(s, depth) for s in self.sources])
        if len(per) <= 2:
            return per.mean(axis=0)
        if len(per) == 3:
            return 0.5 * (per.sum(axis=0) - per.max(axis=0))
        return np.partition(per, 1, axis=0)[:2].mean(axis=0)


def propagate(scorer: Scorer, d: np.ndarray, conf: RefineConfig) -> np.ndarray:
    """PatchMatch-like propagation: every refined pixel tries its neighbours' depths in ``d`` (H, W) at
    the ``conf.propagate`` offsets and keeps the best where it matches and lowers its cost by
    ``min_gain`` → depth (H, W)."""
    start = scorer.at_todo(d)
    best = start.copy()
    best_c = scorer.cost(scorer.at_support(d))
    start_c = best_c.copy()
    for off in offsets(conf, d.shape[1]):
        for dx, dy in ((off, 0), (-off, 0), (0, off), (0, -off)):
            cand = _shifted(d, dx, dy)
            c = scorer.cost(scorer.at_support(cand))
            here = scorer.at_todo(cand)
            better = (c < best_c) & (here > 0)
            best[better], best_c[better] = here[better], c[better]
    use = (start_c - best_c > conf.min_gain) & (best_c < conf.max_cost)
    return _put(d, scorer, np.where(use, best, start))


def offsets(conf: RefineConfig, width: int) -> list[int]:
    """The propagation offsets (pixels) on a map ``width`` px wide: ``conf.propagate``, scaled by
    width / ``conf.propagate_width`` on wider maps (0: as given).

    Example:
        >>> [offsets(RefineConfig(propagate=(4, 12), propagate_width=640), w) for w in (320, 640, 2000)]
        [[4, 12], [4, 12], [12, 38]]
    """
    scale = max(1.0, width / conf.propagate_width) if conf.propagate_width > 0 else 1.0
    return [max(1, int(round(o * scale))) for o in conf.propagate]


def _put(d: np.ndarray, scorer: Scorer, values: np.ndarray) -> np.ndarray:
    """``d`` (H, W) with the refined pixels set to ``values`` (T,)."""
    out = d.copy()
    out.ravel()[scorer.todo] = values
    return out


def refine_view(store, i: int, sources: list[int], depth: np.ndarray, fixed: np.ndarray,
                conf: RefineConfig) -> tuple[np.ndarray, int, np.ndarray | None]:
    """``depth`` (H, W) of view ``i`` refined where the photos allow (``fixed`` (H, W) bool: pixels
    left alone) → (depth (H, W) float32, refined pixels, photometric confidence (H, W) float32: 1 −
    cost / 2 at the final depth on the textured pixels, 1 elsewhere; None unless
    ``conf.confidence``). ``store``: the workspace's maps."""
    ref_mean, ref_var = patch_stats(store.grey(i), conf.window)
    todo = (depth > 0) & ~fixed & (ref_var > conf.min_variance)
    if not todo.any() or not sources:
        return depth.astype(np.float32), 0, np.ones(depth.shape, np.float32) if conf.confidence else None
    d = depth.astype(np.float64)
    scorer = Scorer(store, i, sources, todo, conf, (ref_mean, ref_var))
    for _ in range(rounds(conf, depth.size)):
        if conf.propagate:
            d = propagate(scorer, d, conf)
        d = search(scorer, d, conf)
    changed = todo & (np.abs(d - depth) > 1e-6 * depth)
    if not conf.confidence:
        return d.astype(np.float32), int(changed.sum()), None
    cost = scorer.cost(scorer.at_support(d))  # one more evaluation, at the final depth
    photometric = np.ones(depth.shape, np.float32)
    photometric.ravel()[scorer.todo] = np.clip(1 - 0.5 * cost, 0, 1)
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


def search(scorer: Scorer, d: np.ndarray, conf: RefineConfig) -> np.ndarray:
    """The depths d·(1 + k·step), |k| ≤ steps, around ``d`` (H, W): the best of them, refined by a
    parabola, where it matches and beats the current depth by ``min_gain`` → depth (H, W)."""
    n = len(scorer.todo)
    best_c = np.full(n, np.inf, np.float32)
    best_k = np.zeros(n, np.int32)
    left, right, prev = (np.full(n, np.inf, np.float32) for _ in range(3))
    around = scorer.at_support(d)
    for k in range(-conf.steps, conf.steps + 1):
        # every pixel of the support moves: the patches of the refined ones stay whole
        cost = scorer.cost(around * (1 + k * conf.step))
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
    use = inner & (best_c < conf.max_cost) & (start_c - best_c > conf.min_gain)
    k = best_k + np.clip(np.nan_to_num(offset), -0.5, 0.5)
    start = scorer.at_todo(d)
    return _put(d, scorer, np.where(use, start * (1 + k * conf.step), start))
