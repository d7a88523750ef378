"""Geometric-consistency fusion of per-view depth maps into one coloured point cloud with normals.

MVSNet/CasMVSNet convention (METHOD.md "Fusion"). For each reference pixel p with depth d:
back-project, project into source s, sample s's depth bilinearly (all four neighbours must be
valid), back-project that, project into the reference → (p', d'). The source agrees when
``|p' − p| < max_reproj_error`` px and ``|d' − d| / d < max_depth_error``. A pixel is kept when its
confidence is above ``conf_threshold`` and enough sources agree: the paper's fixed N2
(``min_consistent_views``) or, by default, an N2 that follows how many sources see the point
(``fusion.rules``). Its fused depth is the mean of d and the agreeing d'.

One point per surface element (``merge``): the source pixels that agree with a kept pixel are
merged into its point — depth, colour (from each view's image) and normal (from each view's depth
map, ``patchrecon.normals``, in the world, facing the cameras) averaged, the number of views kept as
the PLY property ``views`` — and are not fused again when their own view is the reference. Then
optional voxel merging and statistical outlier removal (``fusion.merge``).

Memory stays bounded per view: one reference at a time, its sources' maps in a small LRU cache,
pixels in chunks; the cloud itself (one point per surface element) is held until it is written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.progress import Progress

from ..config import FusionConfig
from ..errors import PatchreconError
from ..log import console, logger
from ..scene import Scene
from ..utils import timed
from ..workspace import Workspace
from .geometry import (
    Source,
    reference_points,
    relative_pose,
    round_trip,
    sample_bilinear,
    sample_colors,
)
from .merge import Cloud, remove_outliers, voxel_merge, write_cloud
from .rules import get_rule, min_views
from .store import MapStore, view_K

__all__ = ["MapStore", "fuse_scene", "fuse_view", "main", "relative_pose",
           "sample_bilinear", "sparse_hint", "validated_depth"]

CHUNK = 1 << 19
"""Reference pixels processed at once (bounds the temporaries to ~100 MB with ten sources)."""


def fuse_view(store: MapStore, i: int, sources: list[int], conf: FusionConfig,
              consumed: dict[int, np.ndarray] | None = None) -> tuple[Cloud, np.ndarray]:
    """Points of reference view ``i`` checked against ``sources`` → (Cloud, kept (H·W,) bool).

    ``consumed``: view index → (H·W,) bool of pixels already merged into a point (a view gets its
    entry when first marked); the reference's consumed pixels are skipped, and the source pixels
    that agree with a kept pixel are marked.
    """
    view, depth = store.scene.views[i], store.depth(i)
    K = view_K(view, depth)
    candidates = (depth > 0) & (store.confidence(i, depth.shape) > conf.conf_threshold)
    candidates = candidates.reshape(-1) & store.has_signal(i, conf.min_signal)
    if consumed is not None and i in consumed:
        candidates &= ~consumed[i]
    src = [_source(store, s, view) for s in sources]
    kept = np.zeros(depth.size, bool)
    parts = []
    idx_all = np.flatnonzero(candidates)
    for start in range(0, len(idx_all), CHUNK):
        part, keep_idx = _fuse_chunk(store, i, K, depth, idx_all[start:start + CHUNK], src, conf, consumed)
        kept[keep_idx] = True
        parts.append(part)
    return Cloud.concat(parts), kept


def validated_depth(store: MapStore, i: int, sources: list[int],
                    conf: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Fusion's verdict on view ``i`` as maps: (fused depth (H, W) float32, 0 where not kept;
    supporting views (H, W) int32, the reference included, 0 where not kept). No merging: every
    pixel that passes the rule is in it (pseudo-labels for self-training)."""
    view, depth = store.scene.views[i], store.depth(i)
    cloud, kept = fuse_view(store, i, sources, conf, consumed=None)
    out_d = np.zeros(depth.size, np.float32)
    out_v = np.zeros(depth.size, np.int32)
    z = (cloud.xyz @ view.R.T + view.t)[:, 2]
    out_d[kept] = z
    out_v[kept] = cloud.views
    return out_d.reshape(depth.shape), out_v.reshape(depth.shape)


def _source(store: MapStore, s: int, ref) -> Source:
    v, d = store.scene.views[s], store.depth(s)
    lo, hi = v.depth_min or 0.0, v.depth_max or float("inf")
    return Source(d, view_K(v, d), relative_pose(v.cam_from_world, ref.cam_from_world), (lo, hi), s)


def _fuse_chunk(store: MapStore, i: int, K: np.ndarray, depth: np.ndarray, idx: np.ndarray,
                sources: list[Source], conf: FusionConfig, consumed: dict | None) -> tuple[Cloud, np.ndarray]:
    """The kept points among the reference pixels ``idx`` (N,) and their flat indices."""
    u, v, P = reference_points(depth, K, idx)
    trips = [round_trip(P, u, v, K, s, conf.max_reproj_error, conf.max_depth_error, conf.occlusion_margin)
             for s in sources]
    if trips:
        keep, agree = get_rule(conf)(trips, conf)
    else:
        keep, agree = np.zeros(len(idx), bool), np.zeros((0, len(idx)), bool)
    agree = agree[:, keep]
    ref_idx, P = idx[keep], P[:, keep]
    ref_footprint = P[2] / np.float32(np.sqrt(abs(K[0, 0] * K[1, 1])))
    trips_k = [(s, t.depth[keep], t.pixel[keep], t.uv[:, keep],
                t.footprint[keep] >= conf.merge_finer * ref_footprint)
               for s, t in zip(sources, trips, strict=True)]
    count = np.ones(len(ref_idx), np.int32)
    depth_sum = P[2].astype(np.float64)
    colors = store.colors(i)[ref_idx].astype(np.float32)
    normals = store.normals(i)[ref_idx].copy()
    for (s, d_back, pix, uv, coarser), a in zip(trips_k, agree, strict=True):
        if not a.any():
            continue
        count += a
        depth_sum += np.where(a, d_back, 0)
        colors[a] += sample_colors(store.colors(s.index), s.depth.shape, uv[0, a], uv[1, a])
        normals[a] += store.normals(s.index)[pix[a]]
        if consumed is not None:  # a source that sees the surface finer keeps its own, denser points
            consumed.setdefault(s.index, np.zeros(s.depth.size, bool))[pix[a & coarser]] = True
    fused = (depth_sum / count).astype(np.float32)
    P = P * (fused / np.maximum(P[2], 1e-12))[None]
    return _to_world(store.scene.views[i], P, normals, colors / count[:, None], count), ref_idx


def _to_world(view, P: np.ndarray, normals: np.ndarray, colors: np.ndarray, count: np.ndarray) -> Cloud:
    """Camera points (3, N) of ``view`` → a world Cloud; normals (N, 3) renormalised, the reversed
    viewing ray where the depth maps gave none."""
    world = view.R.T @ (P.astype(np.float64) - view.t[:, None])  # float64: scenes far from the origin
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    ray = (view.center[None] - world.T).astype(np.float32)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    normals = np.where(norm > 1e-6, normals / np.maximum(norm, 1e-12), ray).astype(np.float32)
    return Cloud(world.T, normals, colors.astype(np.float32), count)


def plan_views(scene: Scene, store: MapStore, conf: FusionConfig) -> tuple[dict[int, list[int]], list[str]]:
    """References with a depth map → their usable sources (best first); stems without depth maps."""
    have = [store.has_depth(i) for i in range(len(scene.views))]
    missing = [v.stem for v, h in zip(scene.views, have, strict=True) if not h]
    plan = {i: [s for s in v.sources[:conf.num_sources] if 0 <= s < len(have) and have[s] and s != i]
            for i, v in enumerate(scene.views) if have[i]}
    if not plan:
        raise PatchreconError(f"no depth maps in {store.ws.depth}: run `patchrecon depth` first")
    if missing:
        logger.warning("depth maps missing for %d of %d views, fusing the others: %s",
                       len(missing), len(scene.views), ", ".join(missing))
    short = [scene.views[i].stem for i, s in plan.items() if len(s) < min_views(conf)]
    if short:
        logger.warning("%d views have fewer than %d usable sources and contribute no points: %s",
                       len(short), min_views(conf), ", ".join(short))
    return plan, missing


def fuse_scene(scene: Scene, ws: Workspace, conf: FusionConfig, out: Path) -> dict:
    """Fuse every view with a depth map into the PLY ``out``; returns counts for the summary."""
    store = MapStore(ws, scene, capacity=conf.num_sources + 2, normal_radius=conf.normal_radius)
    plan, missing = plan_views(scene, store, conf)
    consumed: dict[int, np.ndarray] | None = {} if conf.merge else None
    shares: dict[str, float] = {}
    parts = []
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("fusing", total=len(plan))
        for i, sources in plan.items():
            part, kept = fuse_view(store, i, sources, conf, consumed)
            covered = kept | consumed[i] if consumed is not None and i in consumed else kept
            shares[scene.views[i].stem] = round(float(covered.mean()), 4)
            parts.append(part)
            bar.advance(task)
    cloud, stats = finish_cloud(Cloud.concat(parts), conf)
    write_cloud(cloud, out)
    _warn_fallbacks(store)
    return {"points": len(cloud), **stats, "views_fused": len(plan), "views_missing": missing,
            "views_without_confidence": store.no_confidence, "kept_share": shares}


def finish_cloud(cloud: Cloud, conf: FusionConfig) -> tuple[Cloud, dict]:
    """Voxel merging and outlier removal of the fused points → (cloud, counts for the summary)."""
    fused = len(cloud)
    cloud = voxel_merge(cloud, conf.voxel_size)
    merged = len(cloud)
    cloud, outliers = remove_outliers(cloud, conf.outlier_neighbors, conf.outlier_std)
    views = cloud.views if len(cloud) else np.zeros(1)
    return cloud, {"points_fused": fused, "points_after_voxel": merged, "outliers_removed": outliers,
                   "mean_views_per_point": round(float(np.mean(views)), 2)}


def _warn_fallbacks(store: MapStore) -> None:
    if store.no_confidence:
        logger.warning("no confidence map for %d views (%s): confidence taken as 1",
                       len(store.no_confidence), ", ".join(store.no_confidence))
    if store.no_image:
        logger.warning("cannot read %d images (%s): their points are grey",
                       len(store.no_image), ", ".join(store.no_image))


SPARSE_SHARE = 0.01
"""Below this mean share of kept pixels per view, fusion suggests a smaller N2."""


def sparse_hint(shares: list[float], n2: int) -> str:
    """A one-line suggestion when fusion kept almost nothing because N2 sources must agree.

    Example:
        >>> sparse_hint([0.002, 0.004], 4)[:40]
        'fusion kept 0.3 % of the pixels with N2 '
        >>> sparse_hint([0.2], 4)
        ''
    """
    mean = float(np.mean(shares)) if shares else 0.0
    if not shares or mean >= SPARSE_SHARE or n2 <= 2:
        return ""
    return (f"fusion kept {100 * mean:.1f} % of the pixels with N2 = {n2}: where each surface is seen by "
            f"few views (a sparse ring of photos) try --min-consistent-views {max(2, n2 - 2)}")


def main(conf: FusionConfig, ws: Path, overwrite: bool = False) -> Path:
    """Fuse the workspace's depth maps into ``ws/fused.ply`` (xyz + normals + rgb); returns its path."""
    ws = Workspace(ws)
    if ws.fused_ply.exists() and not overwrite:
        logger.info("%s exists: skipping fusion (--overwrite to redo)", ws.fused_ply)
        return ws.fused_ply
    scene = Scene.from_json(ws.scene_json)
    with timed() as info:
        stats = fuse_scene(scene, ws, conf, ws.fused_ply)
    shares = list(stats["kept_share"].values())
    logger.info("fused %d points from %d views (mean covered share %.2f, %d outliers removed) in %.1f s",
                stats["points"], stats["views_fused"], float(np.mean(shares)), stats["outliers_removed"],
                info["seconds"])
    hint = sparse_hint(shares, min_views(conf))
    if hint:
        logger.warning(hint)
    ws.update_summary("fuse", {**stats, **info, "output": ws.fused_ply,
                                 "thresholds": _thresholds(conf)})
    ws.mark_done("fuse")
    return ws.fused_ply


def _thresholds(conf: FusionConfig) -> dict:
    rule = "fixed" if conf.min_consistent_views > 0 else conf.rule
    return {"rule": rule, "min_consistent_views": conf.min_consistent_views,
            "adaptive": [conf.adaptive_share, conf.adaptive_min, conf.adaptive_max],
            "max_reproj_error": conf.max_reproj_error, "max_depth_error": conf.max_depth_error,
            "conf_threshold": conf.conf_threshold, "num_sources": conf.num_sources, "merge": conf.merge,
            "voxel_size": conf.voxel_size, "outliers": [conf.outlier_neighbors, conf.outlier_std]}
