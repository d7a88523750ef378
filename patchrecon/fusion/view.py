"""Fusion of one reference view, separable from the others (a task of ``patchrecon.executor``).

``view_part`` checks every candidate pixel of the reference against its sources and returns all the
points that pass, with the source pixels each would merge (``Mark``), *without* knowing which of
its pixels earlier references have merged already. The driver applies that afterwards, reference
by reference in the plan's order (``parts.Merging``): a pixel's verdict depends on nothing but its
own round trips, so this gives exactly the points the one-pass sequential loop gave.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..config import FusionConfig
from ..scene import Scene, View
from ..workspace import Workspace
from .geometry import Source, reference_points, relative_pose, reproj_limit, round_trip, sample_colors
from .merge import Cloud
from .rules import get_rule
from .store import MapStore, view_K

CHUNK = 1 << 19
"""Reference pixels processed at once (bounds the temporaries to ~100 MB with ten sources)."""


@dataclass
class Mark:
    """Pixels of source view ``view`` (``size`` = H·W of its map) merged into points of a part."""

    view: int
    size: int
    points: np.ndarray
    """(M,) int64 indices into the part's cloud."""
    pixels: np.ndarray
    """(M,) int64 flat pixels of the source's depth map."""


@dataclass
class ViewPart:
    """Reference ``index``'s points before the merging with the references fused earlier."""

    index: int
    size: int
    """H·W of its depth map."""
    cloud: Cloud
    pixels: np.ndarray
    """(N,) int64 flat reference pixel of each point."""
    marks: list[Mark] = field(default_factory=list)
    no_confidence: list[str] = field(default_factory=list)
    no_image: list[str] = field(default_factory=list)


def view_part(store: MapStore, i: int, sources: list[int], conf: FusionConfig,
              attributes: bool = True, pixels: np.ndarray | None = None) -> ViewPart:
    """Every point of reference ``i`` that passes the rule against ``sources`` (no pixel skipped);
    marks only when ``conf.merge``. ``attributes`` False: the points' depths and view counts alone
    (colours 0, normals the reversed rays, no marks; ``validated_depth``), for a third less time.
    ``pixels`` (H, W) bool: only these reference pixels are tested (a pixel's verdict depends on
    its own round trips alone, so theirs are the same as in the whole view's)."""
    view, depth = store.scene.views[i], store.depth(i)
    K = view_K(view, depth)
    candidates = (depth > 0) & (store.confidence(i, depth.shape) > conf.conf_threshold)
    if pixels is not None:
        candidates &= pixels
    candidates = candidates.reshape(-1) & store.has_signal(i, conf.min_signal)
    src = [_source(store, s, view) for s in sources]
    idx_all = np.flatnonzero(candidates)
    chunks = [_fuse_chunk(store, i, K, depth, idx_all[a:a + CHUNK], src, conf, attributes)
              for a in range(0, len(idx_all), CHUNK)]
    return _concat(i, depth.size, chunks)


def _concat(i: int, size: int, chunks: list[tuple[Cloud, np.ndarray, list[Mark]]]) -> ViewPart:
    marks, offset = [], 0
    for cloud, _, chunk_marks in chunks:
        marks += [Mark(m.view, m.size, m.points + offset, m.pixels) for m in chunk_marks]
        offset += len(cloud)
    pixels = np.concatenate([c[1] for c in chunks]) if chunks else np.zeros(0, np.int64)
    return ViewPart(i, size, Cloud.concat([c[0] for c in chunks]), pixels.astype(np.int64), marks)


def _source(store: MapStore, s: int, ref: View) -> Source:
    v, d = store.scene.views[s], store.depth(s)
    lo, hi = v.depth_min or 0.0, v.depth_max or float("inf")
    return Source(d, view_K(v, d), relative_pose(v.cam_from_world, ref.cam_from_world), (lo, hi), s)


def _fuse_chunk(store: MapStore, i: int, K: np.ndarray, depth: np.ndarray, idx: np.ndarray,
                sources: list[Source], conf: FusionConfig,
                attributes: bool = True) -> tuple[Cloud, np.ndarray, list[Mark]]:
    """The kept points among the reference pixels ``idx`` (N,), their flat indices, their marks
    (``attributes``: see ``view_part``)."""
    u, v, P = reference_points(depth, K, idx)
    limit = reproj_limit(conf.max_reproj_error, K, depth.shape[1], conf.reproj_focal_scale)
    trips = [round_trip(P, u, v, K, s, limit, conf.max_depth_error, conf.occlusion_margin) for s in sources]
    if trips:
        keep, agree = get_rule(conf)(trips, replace(conf, max_reproj_error=limit))
    else:
        keep, agree = np.zeros(len(idx), bool), np.zeros((0, len(idx)), bool)
    agree = agree[:, keep]
    ref_idx, P = idx[keep], P[:, keep]
    ref_footprint = P[2] / np.float32(np.sqrt(abs(K[0, 0] * K[1, 1])))
    count = np.ones(len(ref_idx), np.int32)
    depth_sum = P[2].astype(np.float64)
    n = len(ref_idx)
    colors = store.colors(i)[ref_idx].astype(np.float32) if attributes else np.zeros((n, 3), np.float32)
    normals = store.normals(i)[ref_idx].copy() if attributes else np.zeros((n, 3), np.float32)
    marks = []
    for s, t, a in zip(sources, trips, agree, strict=True):
        if not a.any():
            continue
        count += a
        depth_sum += np.where(a, t.depth[keep], 0)
        if not attributes:
            continue
        uv, pix = t.uv[:, keep], t.pixel[keep]
        colors[a] += sample_colors(store.colors(s.index), s.depth.shape, uv[0, a], uv[1, a])
        normals[a] += store.normals(s.index)[pix[a]]
        if conf.merge:  # a source that sees the surface finer keeps its own, denser points
            merged = np.flatnonzero(a & (t.footprint[keep] >= conf.merge_finer * ref_footprint))
            marks.append(Mark(s.index, s.depth.size, merged, pix[merged].astype(np.int64)))
    fused = (depth_sum / count).astype(np.float32)
    P = P * (fused / np.maximum(P[2], 1e-12))[None]
    return _to_world(store.scene.views[i], P, normals, colors / count[:, None], count), ref_idx, marks


def _to_world(view: View, P: np.ndarray, normals: np.ndarray, colors: np.ndarray, count: np.ndarray) -> Cloud:
    """Camera points (3, N) of ``view`` → a world Cloud; normals (N, 3) renormalised, the reversed
    viewing ray where the depth maps gave none."""
    world = view.R.T @ (P.astype(np.float64) - view.t[:, None])  # float64: scenes far from the origin
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    ray = (view.center[None] - world.T).astype(np.float32)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    normals = np.where(norm > 1e-6, normals / np.maximum(norm, 1e-12), ray).astype(np.float32)
    return Cloud(world.T, normals, colors.astype(np.float32), count)


class FusionJob:
    """What every fusion task needs (sent to the workers once); each process keeps its own MapStore."""

    def __init__(self, ws: Workspace, scene: Scene, conf: FusionConfig):
        self.ws, self.scene, self.conf = ws, scene, conf
        self._store: MapStore | None = None

    def store(self) -> MapStore:
        if self._store is None:
            self._store = MapStore(self.ws, self.scene, capacity=self.conf.num_sources + 2,
                                   normal_radius=self.conf.normal_radius)
        return self._store

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_store": None}


def fuse_task(job: FusionJob, item: tuple[int, list[int]]) -> ViewPart:
    """``view_part`` of reference ``item[0]`` with sources ``item[1]``, with the maps it lacked."""
    store = job.store()
    n_conf, n_img = len(store.no_confidence), len(store.no_image)
    part = view_part(store, item[0], item[1], job.conf)
    part.no_confidence, part.no_image = store.no_confidence[n_conf:], store.no_image[n_img:]
    return part
