"""Geometric-consistency fusion of per-view depth maps into one coloured point cloud with normals.

MVSNet/CasMVSNet convention (METHOD.md "Fusion"). For each reference pixel p with depth d:
back-project, project into source s, sample s's depth bilinearly (all four neighbours must be
valid), back-project that, project into the reference → (p', d'). The source agrees when
``|p' − p| < max_reproj_error`` px and ``|d' − d| / d < max_depth_error``. A pixel is kept when its
confidence is above ``conf_threshold`` and at least ``min_consistent_views`` sources agree; its fused
depth is the mean of d and the agreeing d'. Colour comes from the reference image (resized to the
depth map), the normal from the reference depth map (``patchrecon.normals``, rotated to the world,
facing the camera; the reversed viewing ray where the depth map gives none).

Intrinsics are PINHOLE matrices (no skew in the second row, last row 0 0 1), OpenCV pixel centres.
Memory stays bounded: one reference at a time, its sources' depth maps in a small LRU cache, pixels
in chunks, and the points streamed to disk (``io.ply.PlyWriter``).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
from rich.progress import Progress

from .config import FusionConfig
from .errors import PatchreconError
from .io.pfm import read_pfm
from .io.ply import PlyWriter
from .log import console, logger
from .normals import normals_from_depth
from .scene import Scene, View
from .utils import timed
from .workspace import Workspace

CHUNK = 1 << 20
"""Reference pixels processed at once (bounds the temporaries to ~100 MB)."""


def relative_pose(E_to: np.ndarray, E_from: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of ``to_from_from`` for 3x4 world→camera matrices: X_to = R·X_from + t.

    Example:
        >>> E = np.c_[np.eye(3), [1.0, 0, 0]]
        >>> relative_pose(E, np.c_[np.eye(3), [0, 0, 0.]])[1].tolist()
        [1.0, 0.0, 0.0]
    """
    R_to, t_to = E_to[:, :3], E_to[:, 3]
    R_from, t_from = E_from[:, :3], E_from[:, 3]
    R = R_to @ R_from.T
    return R, t_to - R @ t_from


def sample_bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of a depth map (H, W) at float pixels (N,) u, v (OpenCV centres).

    Returns (values (N,) float32, valid (N,) bool); valid needs all four neighbours inside and > 0
    (NaN coordinates are invalid).

    Example:
        >>> img = np.array([[1., 2.], [3., 4.]], np.float32)
        >>> sample_bilinear(img, np.array([0.5, 1.5]), np.array([0.5, 0.]))[0].tolist()
        [2.5, 0.0]
    """
    h, w = image.shape
    if h < 2 or w < 2:
        raise ValueError(f"depth map too small for bilinear sampling: {image.shape}")
    with np.errstate(invalid="ignore"):
        inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    u = np.where(inside, u, np.float32(0)).astype(np.float32, copy=False)
    v = np.where(inside, v, np.float32(0)).astype(np.float32, copy=False)
    x0 = np.minimum(u.astype(np.int32), w - 2)  # u ≥ 0: truncation is floor
    y0 = np.minimum(v.astype(np.int32), h - 2)
    fx, fy = u - x0.astype(np.float32), v - y0.astype(np.float32)
    i = y0 * np.int32(w) + x0 if h * w < 2**31 else y0.astype(np.int64) * w + x0
    flat = image.reshape(-1)
    a, b = np.take(flat, i), np.take(flat, i + 1)
    c, d = np.take(flat, i + w), np.take(flat, i + w + 1)
    valid = inside & (a > 0) & (b > 0) & (c > 0) & (d > 0)
    top = a + fx * (b - a)
    val = top + fy * (c + fx * (d - c) - top)
    val[~valid] = 0
    return val, valid


def _rigid(R: np.ndarray, t: np.ndarray, P: np.ndarray) -> np.ndarray:
    """R·P + t for points P (3, N) float32 → (3, N)."""
    Q = np.asarray(R, np.float32) @ P
    for k in range(3):
        Q[k] += np.float32(t[k])
    return Q


def _project(P: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera points (3, N) → (u (N,), v (N,), 1/z (N,)); NaN for points not in front (z ≤ 1e-8)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.float32(1) / P[2]
    inv_z[~(P[2] > 1e-8)] = np.nan
    u = (np.float32(K[0, 0]) * P[0] + np.float32(K[0, 1]) * P[1]) * inv_z + np.float32(K[0, 2])
    v = np.float32(K[1, 1]) * P[1] * inv_z + np.float32(K[1, 2])
    return u, v, inv_z


def check_source(P_ref: np.ndarray, u_ref: np.ndarray, v_ref: np.ndarray, depth_src: np.ndarray,
                 K_ref: np.ndarray, K_src: np.ndarray, src_from_ref: tuple, max_reproj_error: float,
                 max_depth_error: float) -> tuple[np.ndarray, np.ndarray]:
    """Round trip reference → source → reference for N reference points.

    P_ref (3, N) float32 camera points of the reference, u_ref, v_ref (N,) their pixels,
    depth_src (Hs, Ws), K at each map's size, src_from_ref (R, t).
    Returns (consistent (N,) bool, d' (N,) float32, 0 where not consistent).
    """
    R, t = src_from_ref
    Q = _rigid(R, t, P_ref)
    us, vs, inv_z = _project(Q, K_src)
    ds, ok = sample_bilinear(depth_src, us, vs)
    Q *= np.nan_to_num(ds * inv_z)  # the source pixel's ray at the sampled depth
    for k in range(3):
        Q[k] -= np.float32(t[k])
    B = np.ascontiguousarray(np.asarray(R, np.float32).T) @ Q  # back in the reference frame
    with np.errstate(invalid="ignore"):
        ub, vb, _ = _project(B, K_ref)
        err2 = (ub - u_ref) ** 2 + (vb - v_ref) ** 2
        d_back = B[2]
        good = ok & (err2 < max_reproj_error ** 2) & (np.abs(d_back - P_ref[2]) < max_depth_error * P_ref[2])
    d_back[~good] = 0
    return good, d_back


def fuse_depths(depth: np.ndarray, K: np.ndarray, sources: list[tuple], conf: FusionConfig,
                candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Consistency check of one reference depth map (H, W) against its sources.

    sources: [(depth_src (Hs, Ws), K_src, src_from_ref (R, t))]; candidates: (H, W) bool pixels to
    test (valid depth, confidence passed). Returns (kept (H, W) bool, fused depth (H, W) float32).
    """
    h, w = depth.shape
    kept = np.zeros(h * w, bool)
    fused = np.zeros(h * w, np.float32)
    idx_all = np.flatnonzero(candidates.reshape(-1))
    for start in range(0, len(idx_all), CHUNK):
        idx = idx_all[start:start + CHUNK]
        u, v, P = _reference_points(depth, K, idx)
        count = np.zeros(len(idx), np.int32)
        total = P[2].copy()
        for depth_src, K_src, pose in sources:
            good, d_back = check_source(P, u, v, depth_src, K, K_src, pose,
                                        conf.max_reproj_error, conf.max_depth_error)
            count += good
            total += d_back
        keep = count >= conf.min_consistent_views
        kept[idx] = keep
        fused[idx] = np.where(keep, total / (count + 1), 0)
    return kept.reshape(h, w), fused.reshape(h, w)


def _reference_points(depth: np.ndarray, K: np.ndarray, idx: np.ndarray) -> tuple:
    """Pixels u, v (N,) float32 and camera points (3, N) float32 of flat pixel indices idx (N,)."""
    w = depth.shape[1]
    u = (idx % w).astype(np.float32)
    v = (idx // w).astype(np.float32)
    d = depth.reshape(-1)[idx]
    Ki = np.linalg.inv(np.asarray(K, np.float64)).astype(np.float32)
    P = np.empty((3, len(idx)), np.float32)
    P[0] = (Ki[0, 0] * u + Ki[0, 1] * v + Ki[0, 2]) * d
    P[1] = (Ki[1, 1] * v + Ki[1, 2]) * d
    P[2] = d
    return u, v, P


class MapStore:
    """Depth maps, confidences and images of a workspace, depth maps cached LRU (``capacity`` maps)."""

    def __init__(self, ws: Workspace, scene: Scene, capacity: int = 12):
        self.ws, self.scene, self.capacity = ws, scene, max(capacity, 2)
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self.no_confidence: list[str] = []
        self.no_image: list[str] = []

    def has_depth(self, i: int) -> bool:
        return self.ws.depth_path(self.scene.views[i].stem).exists()

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32, non-finite and negative values set to 0 (invalid)."""
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        d = read_pfm(self.ws.depth_path(self.scene.views[i].stem))
        d = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
        self._cache[i] = d
        while len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return d

    def confidence(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) float32 at the depth map's size; all ones when the map is missing."""
        view = self.scene.views[i]
        path = self.ws.conf_path(view.stem)
        if not path.exists():
            self.no_confidence.append(view.stem)
            return np.ones(shape, np.float32)
        c = read_pfm(path)
        if c.shape != shape:
            c = cv2.resize(c, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
        return np.nan_to_num(c, nan=0.0)

    def colors(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the view's image resized to ``shape``; grey when unreadable."""
        view = self.scene.views[i]
        img = cv2.imread(str(self.ws.images / view.name), cv2.IMREAD_COLOR)
        if img is None:
            self.no_image.append(view.name)
            return np.full((*shape, 3), 128, np.uint8)
        if img.shape[:2] != shape:
            img = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _view_K(view: View, depth: np.ndarray) -> np.ndarray:
    h, w = depth.shape
    return view.scaled_K(w, h)


def fuse_reference(store: MapStore, i: int, sources: list[int],
                   conf: FusionConfig) -> tuple[dict, float]:
    """Fused points of reference view ``i``: ({"xyz","normals","colors"} each (N, 3)), kept share."""
    view = store.scene.views[i]
    depth = store.depth(i)
    K = _view_K(view, depth)
    candidates = (depth > 0) & (store.confidence(i, depth.shape) > conf.conf_threshold)
    src = []
    for s in sources:
        d_s = store.depth(s)
        src.append((d_s, _view_K(store.scene.views[s], d_s),
                    relative_pose(store.scene.views[s].cam_from_world, view.cam_from_world)))
    kept, fused = fuse_depths(depth, K, src, conf, candidates)
    return _points(view, K, depth, kept, fused, store.colors(i, depth.shape), conf), float(kept.mean())


def _points(view: View, K: np.ndarray, depth: np.ndarray, kept: np.ndarray, fused: np.ndarray,
            rgb: np.ndarray, conf: FusionConfig) -> dict:
    """World points, world normals (facing the camera) and colours of the kept pixels."""
    idx = np.flatnonzero(kept.reshape(-1))
    _, _, P = _reference_points(fused, K, idx)
    R = view.R
    world = R.T @ (P.astype(np.float64) - view.t[:, None])  # float64: scenes far from the origin
    r = conf.normal_radius
    n_cam = normals_from_depth(depth, K, step=r, smooth=r).reshape(-1, 3)[idx]
    missing = ~np.any(n_cam != 0, axis=1)
    ray = P[:, missing].T
    n_cam[missing] = -ray / np.linalg.norm(ray, axis=1, keepdims=True)
    return {"xyz": world.T, "normals": n_cam @ R.astype(np.float32), "colors": rgb.reshape(-1, 3)[idx]}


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
    short = [scene.views[i].stem for i, s in plan.items() if len(s) < conf.min_consistent_views]
    if short:
        logger.warning("%d views have fewer than %d usable sources and contribute no points: %s",
                       len(short), conf.min_consistent_views, ", ".join(short))
    return plan, missing


def fuse_scene(scene: Scene, ws: Workspace, conf: FusionConfig, out: Path) -> dict:
    """Fuse every view with a depth map into the PLY ``out``; returns counts for the summary."""
    store = MapStore(ws, scene, capacity=conf.num_sources + 2)
    plan, missing = plan_views(scene, store, conf)
    shares: dict[str, float] = {}
    with PlyWriter(out) as writer, Progress(console=console, transient=True) as bar:
        task = bar.add_task("fusing", total=len(plan))
        for i, sources in plan.items():
            pts, share = fuse_reference(store, i, sources, conf)
            shares[scene.views[i].stem] = round(share, 4)
            writer.append(pts["xyz"], pts["normals"], pts["colors"])
            bar.advance(task)
    _warn_fallbacks(store)
    return {"points": writer.count, "views_fused": len(plan), "views_missing": missing,
            "views_without_confidence": store.no_confidence, "kept_share": shares}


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
    logger.info("fused %d points from %d views (mean kept share %.2f) in %.1f s",
                stats["points"], stats["views_fused"], float(np.mean(shares)), info["seconds"])
    hint = sparse_hint(shares, conf.min_consistent_views)
    if hint:
        logger.warning(hint)
    ws.update_summary("fuse", {**stats, **info, "output": ws.fused_ply,
                                 "thresholds": _thresholds(conf)})
    ws.mark_done("fuse")
    return ws.fused_ply


def _thresholds(conf: FusionConfig) -> dict:
    return {"min_consistent_views": conf.min_consistent_views, "max_reproj_error": conf.max_reproj_error,
            "max_depth_error": conf.max_depth_error, "conf_threshold": conf.conf_threshold,
            "num_sources": conf.num_sources}
