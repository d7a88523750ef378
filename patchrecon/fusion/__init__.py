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
optional voxel merging, the carving of points that land on a dark backdrop (``fusion.backdrop``:
objects shot on a black cloth) and statistical outlier removal (``fusion.merge``).

Each reference is fused on its own (``fusion.view``, a task of ``patchrecon.executor``: local or
Ray); the merging of the references' points into one point per surface runs on the driver in the
plan's order (``fusion.parts``), with the same result as one pass. Memory stays bounded: a worker
holds one reference and its sources' maps (small LRU cache), pixels in chunks; the driver holds the
points of one co-visibility cluster of views (``patchrecon.clusters``, ``cluster_views``) until they
are finished and appended to the PLY.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from rich.progress import Progress

from ..clusters import cluster_views
from ..config import ExecutorConfig, FusionConfig
from ..errors import PatchreconError
from ..executor import Executor, Outcome, open_executor
from ..log import console, logger
from ..scene import Scene
from ..utils import timed
from ..workspace import Workspace
from . import backdrop
from .geometry import relative_pose, sample_bilinear
from .merge import Cloud, cloud_writer, remove_outliers, voxel_merge
from .parts import Merging
from .rules import min_views
from .store import MapStore
from .view import FusionJob, ViewPart, fuse_task, view_part

__all__ = ["MapStore", "fuse_scene", "fuse_view", "main", "relative_pose",
           "sample_bilinear", "sparse_hint", "validated_depth", "view_part"]


def fuse_view(store: MapStore, i: int, sources: list[int], conf: FusionConfig) -> tuple[Cloud, np.ndarray]:
    """Points of reference view ``i`` checked against ``sources``, no merging with other references
    → (Cloud, kept (H·W,) bool)."""
    part = view_part(store, i, sources, conf)
    kept = np.zeros(part.size, bool)
    kept[part.pixels] = True
    return part.cloud, kept


def validated_depth(store: MapStore, i: int, sources: list[int], conf: FusionConfig,
                    pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fusion's verdict on view ``i`` as maps: (fused depth (H, W) float32, 0 where not kept;
    supporting views (H, W) int32, the reference included, 0 where not kept). No merging: every
    pixel that passes the rule is in it (pseudo-labels for self-training). ``pixels`` (H, W) bool:
    only these are tested, the others read 0 (``view_part``)."""
    view, depth = store.scene.views[i], store.depth(i)
    part = view_part(store, i, sources, conf, attributes=False, pixels=pixels)
    cloud, kept = part.cloud, np.zeros(part.size, bool)
    kept[part.pixels] = True
    out_d = np.zeros(depth.size, np.float32)
    out_v = np.zeros(depth.size, np.int32)
    z = (cloud.xyz @ view.R.T + view.t)[:, 2]
    out_d[kept] = z
    out_v[kept] = cloud.views
    return out_d.reshape(depth.shape), out_v.reshape(depth.shape)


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


def fuse_scene(scene: Scene, ws: Workspace, conf: FusionConfig, out: Path,
               executor: ExecutorConfig | Executor | None = None) -> dict:
    """Fuse every view with a depth map into the PLY ``out``; returns counts for the summary.

    The references run as tasks of ``executor`` (``view.fuse_task``); their parts are merged here in
    the plan's order, cluster by cluster (``FusionConfig.cluster_views``), each cluster finished and
    appended to ``out`` before the next. A part whose worker died is recomputed here."""
    store = MapStore(ws, scene, capacity=2)
    plan, missing = plan_views(scene, store, conf)
    clusters = cluster_views(plan, conf.cluster_views)
    job, merging, totals = FusionJob(ws, scene, conf), Merging(conf.merge), _Totals()
    carving = _backdrop(store, sorted(plan), conf, totals)
    items = [(i, plan[i]) for cluster in clusters for i in cluster]
    with open_executor(executor) as ex, cloud_writer(out) as writer, \
            Progress(console=console, transient=True) as bar:
        task = bar.add_task("fusing", total=len(items))
        outcomes = ex.map(fuse_task, items, shared=job, ordered=True)
        for cluster in clusters:
            parts = []
            for _ in cluster:
                part = _part(next(outcomes), job)
                cloud, share = merging.apply(part)
                totals.shares[scene.views[part.index].stem] = share
                totals.note(part)
                parts.append(cloud)
                bar.advance(task)
            cloud, stats = finish_cloud(Cloud.concat(parts), conf, carving)
            totals.add(stats, cloud)
            writer.append_cloud(cloud)
    _warn_fallbacks(totals)
    return {**totals.summary(), "backdrop": totals.backdrop, "views_fused": len(plan),
            "views_missing": missing, "clusters": len(clusters), "executor": ex.name,
            "views_without_confidence": totals.no_confidence, "kept_share": totals.shares}


def _part(out: Outcome, job: FusionJob) -> ViewPart:
    """The outcome's part; recomputed here when its worker died (fusion is deterministic)."""
    if not out.lost:
        return out.result
    logger.warning(f"fusion of {job.scene.views[out.item[0]].stem} lost ({out.lost}): fusing it here")
    return fuse_task(job, out.item)


class _Totals:
    """What the clusters add up to (counts for the summary, per-view shares, missing maps)."""

    def __init__(self) -> None:
        self.counts = {"points": 0, "points_fused": 0, "points_after_voxel": 0, "backdrop_carved": 0,
                       "outliers_removed": 0}
        self.backdrop: dict = {}
        self.views_sum = 0
        self.shares: dict[str, float] = {}
        self.no_confidence: list[str] = []
        self.no_image: list[str] = []

    def note(self, part: ViewPart) -> None:
        self.no_confidence += part.no_confidence
        self.no_image += [n for n in part.no_image if n not in self.no_image]

    def add(self, stats: dict, cloud: Cloud) -> None:
        for k in self.counts:
            self.counts[k] += len(cloud) if k == "points" else stats[k]
        self.views_sum += int(cloud.views.sum())

    def summary(self) -> dict:
        mean = self.views_sum / self.counts["points"] if self.counts["points"] else 0.0
        return {**self.counts, "mean_views_per_point": round(float(mean), 2)}


def finish_cloud(cloud: Cloud, conf: FusionConfig,
                 carving: Callable[[Cloud], tuple[Cloud, int]] | None = None) -> tuple[Cloud, dict]:
    """Voxel merging, backdrop carving (``carving``: cloud → (kept, removed)) and outlier removal of
    the fused points → (cloud, counts for the summary)."""
    fused = len(cloud)
    cloud = voxel_merge(cloud, conf.voxel_size)
    merged = len(cloud)
    cloud, carved = carving(cloud) if carving else (cloud, 0)
    cloud, outliers = remove_outliers(cloud, conf.outlier_neighbors, conf.outlier_std)
    return cloud, {"points_fused": fused, "points_after_voxel": merged, "backdrop_carved": carved,
                   "outliers_removed": outliers}


BACKDROP_MODES = ("auto", "carve", "keep")


def _backdrop(store: MapStore, views: list[int], conf: FusionConfig,
              totals: _Totals) -> Callable[[Cloud], tuple[Cloud, int]] | None:
    """The carving of the points on a dark backdrop when ``conf.backdrop`` asks for it (or 'auto'
    finds one in the photos); its verdict goes into the summary."""
    if conf.backdrop not in BACKDROP_MODES:
        raise PatchreconError(f"fusion.backdrop must be one of {', '.join(BACKDROP_MODES)}, "
                              f"not {conf.backdrop!r}")
    found, share = backdrop.detect(store, views, conf.min_signal, conf.backdrop_share)
    on = conf.backdrop == "carve" or (conf.backdrop == "auto" and found)
    totals.backdrop = {"mode": conf.backdrop, "dark_share": round(share, 4), "carving": on}
    if on:
        logger.info("dark backdrop in the photos (median %.0f %% of the pixels at or below %g): points "
                    "landing on it are carved", 100 * share, conf.min_signal)
        return backdrop.Backdrop(store, views, conf.min_signal, conf.backdrop_margin).carve
    return None


def _warn_fallbacks(totals: _Totals) -> None:
    if totals.no_confidence:
        logger.warning("no confidence map for %d views (%s): confidence taken as 1",
                       len(totals.no_confidence), ", ".join(totals.no_confidence))
    if totals.no_image:
        logger.warning("cannot read %d images (%s): their points are grey",
                       len(totals.no_image), ", ".join(totals.no_image))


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


def main(conf: FusionConfig, ws: Path, overwrite: bool = False,
         executor: ExecutorConfig | Executor | None = None) -> Path:
    """Fuse the workspace's depth maps into ``ws/fused.ply`` (xyz + normals + rgb); returns its path.
    ``executor``: where the references are fused (default local; the merge stays here)."""
    ws = Workspace(ws)
    if ws.fused_ply.exists() and not overwrite:
        logger.info("%s exists: skipping fusion (--overwrite to redo)", ws.fused_ply)
        return ws.fused_ply
    scene = Scene.from_json(ws.scene_json)
    with timed() as info:
        stats = fuse_scene(scene, ws, conf, ws.fused_ply, executor)
    shares = list(stats["kept_share"].values())
    logger.info("fused %d points from %d views (mean covered share %.2f, %d on the backdrop and %d outliers "
                "removed) in %.1f s", stats["points"], stats["views_fused"], float(np.mean(shares)),
                stats["backdrop_carved"], stats["outliers_removed"], info["seconds"])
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
            "angles": [conf.adaptive_angle, conf.adaptive_seen_angle],
            "max_reproj_error": conf.max_reproj_error, "max_depth_error": conf.max_depth_error,
            "conf_threshold": conf.conf_threshold, "num_sources": conf.num_sources, "merge": conf.merge,
            "voxel_size": conf.voxel_size, "outliers": [conf.outlier_neighbors, conf.outlier_std],
            "min_signal": conf.min_signal,
            "backdrop": [conf.backdrop, conf.backdrop_share, conf.backdrop_margin]}
