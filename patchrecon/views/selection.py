"""Sources and depth ranges of every view: co-visibility first, geometric fallbacks for weak texture."""

from __future__ import annotations

import numpy as np
from scipy import sparse

from ..config import ViewsConfig
from ..scene import Scene, View
from .covisibility import covisibility, ranked_row
from .geometry import (
    bounds_depth_range,
    camera_bounds,
    geometric_scores,
    geometric_sources,
    ground_near_depths,
    ground_plane,
    point_bounds,
    sparse_depth_ranges,
)
from .sparse_model import SparseModel


def tan_half_fov(K: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(N,) tangent of half the wider field of view; K (N, 3, 3), sizes (N, 2)."""
    return np.maximum(sizes[:, 0] / (2 * K[:, 0, 0]), sizes[:, 1] / (2 * K[:, 1, 1]))


def scene_bounds(model: SparseModel, conf: ViewsConfig) -> tuple[np.ndarray, str]:
    """(2, 3) scene box and how it was found: 'points' (robust box of the sparse points) or 'cameras'."""
    box = point_bounds(model.points, conf)
    if box is not None:
        return box, "points"
    axes = model.cam_from_world[:, 2, :3]
    return camera_bounds(model.centers, axes, tan_half_fov(model.K, model.sizes)), "cameras"


def fill_depth_ranges(ranges: np.ndarray, cam_from_world: np.ndarray, bounds: np.ndarray) -> list[str]:
    """Give views without a range (NaN rows of (N, 2), changed in place) the range of the scene box."""
    kinds = []
    for i in range(len(ranges)):
        if np.isfinite(ranges[i]).all():
            kinds.append("sparse")
        else:
            ranges[i] = bounds_depth_range(cam_from_world[i], bounds)
            kinds.append("scene")
    return kinds


def extend_to_ground(ranges: np.ndarray, model: SparseModel, conf: ViewsConfig) -> int:
    """Lower the near end of each range (N, 2), in place, to the nearest ground the view sees
    (``geometry.ground_near_depths``), by at most a far/near ratio of ``max_depth_ratio``; returns
    how many views changed."""
    if not conf.ground_near:
        return 0
    near = ground_near_depths(model.K, model.cam_from_world, model.sizes, model.points)
    changed = 0
    for i in np.flatnonzero(np.isfinite(near)):
        lo = max(near[i] * (1.0 - conf.depth_stretch), ranges[i, 1] / conf.max_depth_ratio)
        if lo < ranges[i, 0]:
            ranges[i, 0] = lo
            changed += 1
    return changed


def choose_sources(i: int, score: sparse.csr_matrix | None, shared: sparse.csr_matrix | None,
                   model: SparseModel, ranges: np.ndarray, conf: ViewsConfig,
                   kind: str = "covisibility") -> tuple[list[int], list[float], str]:
    """Sources (best first), their scores and their kind for view i.

    The ranked row of ``score`` is kept when at least ``min_sources`` of its sources share
    ``min_shared_points`` points (``shared`` None: every listed source counts); otherwise the view is
    ranked by the geometric score.
    """
    n = len(model.names)
    need = min(conf.min_sources, n - 1, conf.num_sources)
    if score is not None:
        cols, vals = ranked_row(score, i, conf.num_sources)
        if shared is None:
            counts = np.full(len(cols), np.inf)
        else:
            counts = np.asarray(shared[i, cols].todense()).ravel()
        if len(cols) and np.sum(counts >= conf.min_shared_points) >= need:
            return cols.tolist(), vals.tolist(), kind
    if n < 2:
        return [], [], kind
    g = geometric_scores(i, model.K, model.cam_from_world, model.sizes, ranges, conf)
    idx = geometric_sources(i, g, model.centers, conf)
    return idx.tolist(), g[idx].tolist(), "geometric"


def select_views(model: SparseModel, conf: ViewsConfig) -> Scene:
    """Scene with sources, scores, best source and depth range of every view of a sparse model."""
    n = len(model.names)
    score, shared = covisibility(model.centers, model.points, model.obs_point, model.obs_image, conf)
    covis_sources = [ranked_row(score, i, conf.num_sources)[0] for i in range(n)]
    ranges, _ = sparse_depth_ranges(model.K, model.cam_from_world, model.sizes, model.points,
                                    model.obs_point, model.obs_image, covis_sources, conf)
    bounds, bounds_kind = scene_bounds(model, conf)
    range_kinds = fill_depth_ranges(ranges, model.cam_from_world, bounds)
    grounded = extend_to_ground(ranges, model, conf)
    views = []
    for i in range(n):
        srcs, scores, kind = choose_sources(i, score, shared, model, ranges, conf)
        views.append(View(name=model.names[i], width=int(model.sizes[i, 0]), height=int(model.sizes[i, 1]),
                          K=model.K[i], cam_from_world=model.cam_from_world[i],
                          depth_min=float(ranges[i, 0]), depth_max=float(ranges[i, 1]),
                          sources=srcs, scores=scores, source_kind=kind, range_kind=range_kinds[i]))
    plane = ground_plane(model.cam_from_world, model.points)
    meta = {"points": int(len(model.points)), "bounds": bounds.tolist(), "bounds_kind": bounds_kind,
            "ground_near_views": grounded, "ground": None if plane is None else plane.tolist(),
            "mvsnet_names": list(model.names)}
    return Scene(views=views, meta=meta)
