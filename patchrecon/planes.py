"""Planar completion and sky removal: the depth stage's last pass (``depth.planes``, PlanesConfig).

Then the other textured pixels are refined photometrically (``patchrecon.refine``, ``depth.refine``).

The network's depth is right where the photos have texture and a mottled guess on blank surfaces (a
white floor, a wall, plaster): fusion keeps little of it. Per view, after every view has its map:

1. **regions** — connected edge-free areas of the photo (Canny on the grey photo blurred by 1 px,
   edges dilated by 1 px), each at least ``min_region`` of the view: the blank surfaces;
2. **support** — the pixels fusion's own rule confirms on the network's maps
   (``fusion.validated_depth``), counted for the region within 3 px of it (texture lies on its edges);
   in a *blank* region (the photo's local spread below ``blank_std``) only those on its edge band
   and at most ``support_reach`` px inside it (0: the band alone): inside, fusion also confirms the
   network's consistent guesses, and the plane replaces those that are off it;
3. **plane** — RANSAC on the support of inverse depth affine in the pixel coordinates (exact for a
   plane: 1/d = a·x + b·y + c); accepted when it explains ``min_inliers`` of the support, spread over
   the region (``min_spread``), and the region does not reach the photo's top row (``skip_top``: the
   sky, whose far guesses the network makes consistently); the region's unconfirmed pixels take its
   depth (within the view's range). A faint region (spread between ``blank_std`` and ``band_std``)
   takes its edge band's plane first where that plane also explains its other confirmed pixels
   (``textured_support``);
4. **vote** (``depth.planes.vote``, ``patchrecon.plane_vote``) — once every view has its planes, a
   blank region takes another view's plane of the same surface where that one agrees with the other
   views' maps and its own does not (RANSAC in one view can take a wrong plane, or none);
5. **sky** — a region that reaches the photo's top row and matches its two best sources better at
   infinity (the rotation-only homography K_j R_j R_iᵀ K_i⁻¹) than at its depth, by ``sky_ratio``
   and ``sky_margin``, loses its depth (0, confidence 0): the multi-view check alone lets the
   network's consistent far guesses into the cloud.
6. **refit** (``depth.planes.refit``) — once every view is finished (sky removed, textured pixels
   refined), the blank regions' planes are fitted again (steps 2–4, blank regions only) to the edge
   bands that fusion confirms on the finished maps, and replace the first fills: the network's depth
   on a band is off where the edge is a silhouette or an occluder's, and the refinement mends part
   of it.

Files: the network's maps are kept in ``depth/network/<stem>.{depth,conf}.pfm`` (the pass reads
only those, so a rerun gives the same maps); ``depth/<stem>.*`` (PFM, preview, COLMAP maps) are
rewritten; ``depth/planes.json`` records a finished pass and its settings; step 1's maps wait for the vote in
``depth/planes_step1/`` and the finished maps for the refit in ``depth/planes_finished/`` (one
``.npz`` per view, removed when the pass ends). The depth stage removes a
view's kept maps before it writes the view (``forget_network_maps``): a view without them holds the
network's map, which is kept, and the pass reruns for all views. With the pass off, the network's
maps are put back.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .config import FusionConfig, PlanesConfig, RefineConfig
from .errors import PatchreconError
from .fusion.store import MapStore
from .io.pfm import read_pfm
from .log import logger
from .scene import Scene
from .utils import brightest, per_view, timed
from .workspace import Workspace, atomic_path, write_json_atomic

SUPPORT_RADIUS = 3
"""Pixels: confirmed pixels this close to a region (its edge band) support its plane."""
SKY_SOURCES = 2
"""Best sources the sky test compares against (median)."""
RECORD = "planes.json"
FILLS = "planes_step1"
"""Folder of ``depth/`` where the pass keeps step 1's maps for the vote (removed when it ends)."""
FINISHED = "planes_finished"
"""Folder of ``depth/`` where the pass keeps the finished maps for the refit (removed when it ends)."""


@dataclass(frozen=True)
class NetworkMaps(Workspace):
    """The workspace with the network's own maps (``depth/network/``) as fusion reads them."""

    def depth_path(self, stem: str) -> Path:
        return self.root / "depth" / "network" / f"{stem}.depth.pfm"

    def conf_path(self, stem: str) -> Path:
        return self.root / "depth" / "network" / f"{stem}.conf.pfm"


# ---------------------------------------------------------------------------------------------
# regions and planes


def regions(rgb: np.ndarray, conf: PlanesConfig) -> np.ndarray:
    """(H, W) int32 labels of the edge-free regions of ``rgb`` (H, W, 3) uint8; 0 = edge or small."""
    grey = cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), (0, 0), 1.0)
    edges = cv2.dilate(cv2.Canny(grey, conf.edge_low, conf.edge_high), np.ones((3, 3), np.uint8))
    n, labels = cv2.connectedComponents((edges == 0).astype(np.uint8), connectivity=4)
    area = np.bincount(labels.ravel(), minlength=n)
    keep = area >= conf.min_region * labels.size
    keep[0] = False
    return np.where(keep[labels] & (edges == 0), labels, 0).astype(np.int32)


def region_medians(values: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ids, medians): the labels > 0 present in ``labels`` (H, W) int and the median of ``values``
    (H, W) over each, the mean of the two middle values for an even count: ``scipy.ndimage.median``'s
    numbers. Its lexsort of every pixel, unlabelled ones included, took 1.0 s on a 2000×1504 map;
    here one sort of the labelled pixels' (label, value) keys packed into uint64 (``_sort_keys``):
    0.07 s for the same numbers (float32 or ≤ 16-bit integer values without NaN; others take scipy's
    path)."""
    inside = labels > 0
    lab, val = labels[inside], values[inside]
    counts = np.bincount(lab) if lab.size else np.zeros(1, np.int64)
    ids = np.flatnonzero(counts)
    if not len(ids):
        return ids, np.zeros(0)
    exact = val.dtype == np.float32 or (np.issubdtype(val.dtype, np.integer) and val.dtype.itemsize <= 2)
    if not exact or (val.dtype == np.float32 and np.isnan(val).any()):
        from scipy import ndimage

        return ids, np.asarray(ndimage.median(values, labels, ids), np.float64)
    v = _sort_keys(lab, val.astype(np.float32, copy=False))
    n = counts[ids]
    starts = np.cumsum(n) - n
    lo, hi = v[starts + (n - 1) // 2], v[starts + n // 2]
    if val.dtype != np.float32:  # scipy averages integers in float64 (exact here: ≤ 16 bits)
        lo, hi = lo.astype(np.float64), hi.astype(np.float64)
    return ids, np.asarray((lo + hi) / 2.0, np.float64)


def _sort_keys(labels: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` (N,) float32 (no NaN) ordered by ``labels`` (N,) ≥ 0, then by value: one sort of
    uint64 keys, label in the high 32 bits, the value's bits in the low 32 made order-preserving
    (negative floats inverted, positive ones with the sign bit set).

    Example:
        >>> _sort_keys(np.array([2, 1, 1, 2]), np.array([-1.5, 3.0, -0.5, 0.25], np.float32)).tolist()
        [-0.5, 3.0, -1.5, 0.25]
    """
    bits = values.view(np.uint32)
    key = np.where(bits & 0x80000000, ~bits, bits | 0x80000000).astype(np.uint64)
    key |= labels.astype(np.uint64) << np.uint64(32)
    key.sort()
    low = (key & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    return np.where(low & 0x80000000, low & 0x7FFFFFFF, ~low).view(np.float32)


def dim_regions_removed(labels: np.ndarray, brightest: np.ndarray, level: float) -> np.ndarray:
    """``labels`` without the regions whose median brightest channel (``brightest`` (H, W)) is below
    ``level``: a dim backdrop has too little signal for a plane (templeSR's black cloth)."""
    ids, medians = region_medians(brightest, labels)
    if not len(ids):
        return labels
    return np.where(np.isin(labels, ids[medians < level]), 0, labels).astype(labels.dtype)


def grown(labels: np.ndarray, radius: int = SUPPORT_RADIUS) -> np.ndarray:
    """``labels`` with every unlabelled pixel within ``radius`` px of a region given that region's
    label (the nearest one)."""
    if not (labels > 0).any():
        return labels
    dist, near = cv2.distanceTransformWithLabels((labels == 0).astype(np.uint8), cv2.DIST_L2, 3,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
    flat = labels.ravel()
    inside = np.flatnonzero(flat > 0)  # DIST_LABEL_PIXEL numbers the labelled pixels in scan order
    band = (labels == 0) & (dist <= radius)
    out = labels.copy()
    out[band] = flat[inside[near[band] - 1]]
    return out


def region_bands(labels: np.ndarray, which: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of the regions ``which`` (bool per label) and of their bands (``grown``):
    where ``region_planes`` and ``fill_planes`` read the support of those regions.

    Example:
        >>> labels = np.zeros((1, 12), np.int32); labels[0, :5] = 1; labels[0, 7:] = 2
        >>> region_bands(labels, np.array([False, False, True])).astype(int).tolist()
        [[0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1]]
    """
    ids = np.flatnonzero(which)
    return np.isin(grown(labels), ids[ids > 0])


def edge_reach(labels: np.ndarray, reach: int) -> np.ndarray:
    """(H, W) bool: the pixels outside every region (the edge bands) and those at most ``reach`` px
    inside one (every pixel when ``reach`` < 0).

    Example:
        >>> labels = np.zeros((1, 9), np.int32); labels[0, 1:8] = 1
        >>> edge_reach(labels, 2).astype(int).tolist()
        [[1, 1, 1, 0, 0, 0, 1, 1, 1]]
    """
    if reach < 0:
        return np.ones(labels.shape, bool)
    inner = cv2.distanceTransform((labels > 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return inner <= reach


def blank_regions(grey: np.ndarray, labels: np.ndarray, level: float) -> np.ndarray:
    """(labels.max() + 1,) bool: the regions of ``labels`` (H, W) whose median local spread of ``grey``
    (H, W) float (standard deviation over 5×5 px) is below ``level`` grey levels; index 0 is False.

    Example:
        >>> labels = np.zeros((20, 40), np.int32); labels[:, :20], labels[:, 20:] = 1, 2
        >>> grey = np.full((20, 40), 200.0); grey[:, 20:] += np.random.default_rng(0).normal(0, 3, (20, 20))
        >>> blank_regions(grey, labels, 0.35).tolist()
        [False, True, False]
    """
    return region_spread(grey, labels) < level


def region_spread(grey: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(labels.max() + 1,) float: each region's median local spread of ``grey`` (H, W) (standard
    deviation over 5×5 px, grey levels); inf for index 0 and absent labels."""
    g = grey.astype(np.float32)
    mean = cv2.blur(g, (5, 5))
    spread = np.sqrt(np.maximum(cv2.blur(g * g, (5, 5)) - mean * mean, 0))
    ids, medians = region_medians(spread, labels)
    out = np.full(int(labels.max()) + 1, np.inf)
    out[ids] = medians
    return out


def fit_plane(x: np.ndarray, y: np.ndarray, q: np.ndarray, conf: PlanesConfig,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC fit of q = a·x + b·y + c (q: inverse depth (N,), x, y (N,)), refined by least squares on
    its inliers at ``tolerance`` and then at a third of it → (a, b, c), and the inlier mask (N,) of
    the RANSAC plane (relative error of 1/q below ``tolerance``), which the acceptance tests use."""
    A = np.stack([x, y, np.ones_like(x)], 1)
    picks = rng.integers(0, len(q), size=(conf.iterations, 3))
    M, b = A[picks], q[picks]
    ok = np.abs(np.linalg.det(M)) > 1e-12
    if not ok.any():
        return None
    planes = np.linalg.solve(M[ok], b[ok][..., None])[..., 0]  # (k, 3)
    sub = rng.choice(len(q), size=min(len(q), 3000), replace=False)
    score = (np.abs(A[sub] @ planes.T / q[sub, None] - 1) < conf.tolerance).sum(0)
    best = planes[score.argmax()]
    inliers = np.abs(A @ best / q - 1) < conf.tolerance
    for tol in (conf.tolerance, conf.tolerance / 3):  # tightened: the correct cluster, not its halo
        inside = np.abs(A @ best / q - 1) < tol
        if inside.sum() < 3:
            break
        best = np.linalg.lstsq(A[inside], q[inside], rcond=None)[0]
    return best, inliers


def minor_spread(x: np.ndarray, y: np.ndarray) -> float:
    """Standard deviation of the points (x, y) (N,) along their minor axis (0 for collinear points)."""
    if len(x) < 3:
        return 0.0
    return float(np.sqrt(max(np.linalg.eigvalsh(np.cov(np.stack([x, y])))[0], 0.0)))


def pixel_grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The planes' coordinates x = u / W, y = v / W of a map of ``shape`` (H, W), (H, W) float64 each."""
    h, w = shape
    return np.meshgrid(np.arange(w, dtype=np.float64) / w, np.arange(h, dtype=np.float64) / w)


def region_planes(support: np.ndarray, labels: np.ndarray, conf: PlanesConfig, rng: np.random.Generator,
                  blank: np.ndarray, reach: np.ndarray, faint: np.ndarray,
                  blank_only: bool = False) -> dict[int, np.ndarray]:
    """The accepted plane (a, b, c) of every region of ``labels`` (H, W) that one fits, from the confirmed
    depth ``support`` (H, W) (0 elsewhere) within 3 px of it; a ``blank`` region (bool per label) only
    from the support on its edge band and at most ``support_reach`` px inside (``reach`` (H, W)); a
    ``faint`` one (bool per label) by ``textured_support``, the others from all of it.
    ``blank_only``: the blank regions alone."""
    check_textured_support(conf.textured_support)
    x, y = pixel_grid(labels.shape)
    near, seed, out = grown(labels), int(rng.integers(2**31)), {}
    for r in np.unique(labels[labels > 0]):
        region_rng = np.random.default_rng((seed, int(r)))  # one region's draws do not move another's
        if blank_only and not blank[r]:
            continue
        sup = (near == r) & (support > 0)
        region = labels == r
        if conf.skip_top and region[0].any():
            continue
        rule = conf.textured_support if faint[r] else "all"
        for s, checked in support_tries(sup, reach, bool(blank[r]), rule):
            plane = accepted_plane(x, y, s, support, region, conf, region_rng)
            if plane is None:
                continue
            if checked and explained(plane, x, y, sup, support, conf) < conf.min_inliers:
                continue  # the band's plane does not hold for the other confirmed pixels
            out[int(r)] = plane
            break
    return out


def explained(plane: np.ndarray, x: np.ndarray, y: np.ndarray, sup: np.ndarray, support: np.ndarray,
              conf: PlanesConfig) -> float:
    """Share of the confirmed depths ``support`` on ``sup`` (H, W) bool within ``tolerance`` of ``plane``."""
    q = plane[0] * x[sup] + plane[1] * y[sup] + plane[2]
    return float((np.abs(q * support[sup] - 1) < conf.tolerance).mean())


TEXTURED_SUPPORTS = ("all", "band_fallback", "band", "band_checked")
"""``PlanesConfig.textured_support`` values."""


def support_tries(sup: np.ndarray, reach: np.ndarray, blank: bool, textured: str
                  ) -> list[tuple[np.ndarray, bool]]:
    """The supports (H, W) bool a region's plane is fitted to, in turn until one is accepted, each with
    whether its plane must also explain ``min_inliers`` of all the region's confirmed pixels: a blank
    region's edge band (``sup & reach``); a textured region's by ``textured`` (``TEXTURED_SUPPORTS``,
    checked by ``region_planes``)."""
    band = sup & reach
    if blank:
        return [(band, False)]
    return {"all": [(sup, False)], "band_fallback": [(sup, False), (band, False)],
            "band": [(band, False), (sup, False)], "band_checked": [(band, True), (sup, False)]}[textured]


def check_textured_support(value: str) -> None:
    """One line for an unknown ``PlanesConfig.textured_support``: ``region_planes`` (every caller of the
    planes) and the depth stage before its maps."""
    if value not in TEXTURED_SUPPORTS:
        raise PatchreconError(f"unknown depth.planes.textured_support '{value}' "
                              f"(choose from {', '.join(TEXTURED_SUPPORTS)})")


def accepted_plane(x: np.ndarray, y: np.ndarray, sup: np.ndarray, support: np.ndarray, region: np.ndarray,
                   conf: PlanesConfig, rng: np.random.Generator) -> np.ndarray | None:
    """The plane (a, b, c) fitted to the confirmed depth ``support`` on the pixels ``sup`` (H, W) bool,
    or None unless it has ``min_support`` pixels and the plane explains ``min_inliers`` of them spread
    over ``region`` (H, W) bool (``min_spread``); x, y: ``pixel_grid``."""
    if sup.sum() < conf.min_support:
        return None
    fit = fit_plane(x[sup], y[sup], 1.0 / support[sup].astype(np.float64), conf, rng)
    if fit is None or fit[1].mean() < conf.min_inliers:
        return None
    plane, inliers = fit
    spread = minor_spread(x[sup][inliers], y[sup][inliers])
    if spread < conf.min_spread * minor_spread(x[region], y[region]):
        return None  # support along a line (one edge of a strip) leaves the plane's tilt free
    return plane


def fill_region(out: np.ndarray, filled: np.ndarray, plane: np.ndarray, region: np.ndarray,
                support: np.ndarray, deep: np.ndarray | None, conf: PlanesConfig,
                bounds: tuple[float, float]) -> None:
    """Give the unconfirmed pixels of ``region`` (H, W) bool the depth of ``plane``, in ``out`` (H, W)
    and marked in ``filled`` (H, W), both in place; ``deep`` (blank regions: the confirmed pixels deeper
    inside than ``support_reach``): those of them off the plane by more than ``deep_tolerance`` too."""
    w = region.shape[1]
    target = region & (support <= 0)
    if deep is not None:  # the confirmed guesses the plane did not rest on, where they are off it
        rows, cols = np.nonzero(region & deep)
        q = plane[0] * cols / w + plane[1] * rows / w + plane[2]
        off = np.abs(q * support[rows, cols] - 1) > conf.deep_tolerance
        target[rows[off], cols[off]] = True
    rows, cols = np.nonzero(target)
    q = plane[0] * cols / w + plane[1] * rows / w + plane[2]
    d = 1.0 / np.maximum(q, 1e-12)
    ok = (q > 0) & (d >= bounds[0]) & (d <= bounds[1])
    out[rows[ok], cols[ok]] = d[ok]
    filled[rows[ok], cols[ok]] = True


def fill_planes(out: np.ndarray, filled: np.ndarray, planes: dict[int, np.ndarray], labels: np.ndarray,
                support: np.ndarray, blank: np.ndarray, reach: np.ndarray, conf: PlanesConfig,
                bounds: tuple[float, float]) -> None:
    """``fill_region`` for every region → plane of ``planes``, in place (``blank``, ``reach``:
    ``region_masks``)."""
    deep = (support > 0) & ~reach
    for r, plane in planes.items():
        fill_region(out, filled, plane, labels == r, support, deep if blank[r] else None, conf, bounds)


def region_masks(labels: np.ndarray, conf: PlanesConfig, grey: np.ndarray | None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(blank (labels.max() + 1,) bool: the regions of the photo ``grey`` whose spread
    (``region_spread``) is below ``blank_std``, every region when None; reach (H, W) bool:
    ``edge_reach`` at ``support_reach``; faint (labels.max() + 1,) bool: the other regions whose
    spread is below ``band_std``, where ``textured_support`` applies)."""
    if grey is None:
        n = int(labels.max()) + 1
        return np.ones(n, bool), edge_reach(labels, conf.support_reach), np.zeros(n, bool)
    spread = region_spread(grey, labels)
    blank = spread < conf.blank_std
    return blank, edge_reach(labels, conf.support_reach), ~blank & (spread < conf.band_std)


def plane_fill(depth: np.ndarray, support: np.ndarray, labels: np.ndarray, conf: PlanesConfig,
               rng: np.random.Generator, bounds: tuple[float, float],
               grey: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``depth`` (H, W) with the unconfirmed pixels of every region that a plane fits replaced by the
    plane's depth; ``support`` (H, W): confirmed depth, 0 elsewhere → (depth, filled (H, W) bool).
    A blank region (``blank_regions`` of the photo ``grey`` (H, W); every region when None) takes its
    plane from the support on its edge band and at most ``support_reach`` px inside, and the plane
    also replaces its confirmed depths deeper inside that are off it by more than ``deep_tolerance``."""
    blank, reach, faint = region_masks(labels, conf, grey)
    out, filled = depth.copy(), np.zeros(depth.shape, bool)
    fill_planes(out, filled, region_planes(support, labels, conf, rng, blank, reach, faint), labels, support,
                blank, reach, conf, bounds)
    return out, filled


# ---------------------------------------------------------------------------------------------
# sky


def turned_rays(store, i: int, j: int, rays: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """View ``i``'s pixel rays in source ``j``'s frame, (3, H·W) float32, and view i's centre there
    (3,): a point at depth d is rays·d + centre. ``rays``: view i's ``normals.pixel_rays`` when the
    caller has them, or those of some of its pixels ((N, 3): the result is then (3, N))."""
    from .fusion.geometry import relative_pose
    from .normals import pixel_rays

    h, w = store.depth(i).shape
    if rays is None:
        rays = pixel_rays(store.scene.views[i].scaled_K(w, h), h, w)
    R, t = relative_pose(store.scene.views[j].cam_from_world, store.scene.views[i].cam_from_world)
    return np.asarray(R, np.float32) @ rays.reshape(-1, 3).T, np.asarray(t, np.float32)


def seen_at(turned: tuple[np.ndarray, np.ndarray], depth: np.ndarray | None, K: np.ndarray,
            size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where a source (intrinsics ``K``, image ``size`` (h, w)) sees the reference's pixels whose
    ``turned`` rays (``turned_rays``: (3, N), centre (3,)) reach ``depth`` (N,), or at infinity
    (None) → (u (N,), v (N,) float32, -1 where not seen; inside (N,) bool)."""
    from .fusion.geometry import inside_image, project

    rays, centre = turned
    if depth is None:
        Q = rays
    else:
        Q = rays * depth.reshape(1, -1).astype(np.float32)
        for k in range(3):
            Q[k] += centre[k]
    u, v, _ = project(Q, K)
    inside = inside_image(u, v, *size)
    if depth is not None:
        inside &= depth.ravel() > 0
    return np.where(inside, u, -1), np.where(inside, v, -1), inside


def warp_source(store, i: int, j: int, depth: np.ndarray | None,
                turned: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Source ``j``'s grey photo sampled at view ``i``'s pixels seen at ``depth`` (H, W) of view i,
    or at infinity (None: the rotation only) → (values (H, W) float32, inside (H, W) bool).
    ``turned``: ``turned_rays(store, i, j)`` when the caller has them (several depths, one pair)."""
    h, w = store.depth(i).shape
    hj, wj = store.depth(j).shape
    turned = turned if turned is not None else turned_rays(store, i, j)
    u, v, inside = seen_at(turned, depth, store.scene.views[j].scaled_K(wj, hj), (hj, wj))
    values = cv2.remap(store.grey(j), u.reshape(h, w), v.reshape(h, w), cv2.INTER_LINEAR)
    return values, inside.reshape(h, w)


def _median(values: np.ndarray) -> np.ndarray:
    """Median over axis 0 of the finite values, NaN where none is (nanmedian without its warning)."""
    out = np.full(values.shape[1:], np.nan)
    some = np.isfinite(values).any(axis=0)
    if some.any():
        out[some] = np.nanmedian(values[:, some], axis=0)
    return out


def sky_labels(store, i: int, sources: list[int], labels: np.ndarray, depth: np.ndarray,
               conf: PlanesConfig) -> list[int]:
    """Labels of the regions of view ``i`` that match the best sources better at infinity than at
    ``depth`` (H, W): mean absolute grey difference, median over ``SKY_SOURCES`` sources."""
    n = int(labels.max()) + 1
    if n <= 1 or not sources:
        return []
    top = np.zeros(n, bool)
    top[labels[0]] = True  # the sky is above: a region below it with a noisy depth matches nothing
    ref, flat = store.grey(i), labels.ravel()
    at_inf, at_depth = [], []
    for j in sources[:SKY_SOURCES]:
        costs, turned = [], turned_rays(store, i, j)
        for d in (None, depth):
            values, inside = warp_source(store, i, j, d, turned)
            costs.append((np.abs(values - ref).ravel(), inside.ravel()))
        both = costs[0][1] & costs[1][1]
        count = np.bincount(flat[both], minlength=n)
        mean = [np.bincount(flat[both], weights=c[0][both], minlength=n) / np.maximum(count, 1)
                for c in costs]
        mean[0][count < conf.min_support] = np.nan
        at_inf.append(mean[0])
        at_depth.append(mean[1])
    inf, dep = _median(np.array(at_inf)), _median(np.array(at_depth))
    with np.errstate(invalid="ignore"):
        sky = (inf < conf.sky_ratio * dep) & (dep - inf > conf.sky_margin) & top
    sky[0] = False
    return [int(r) for r in np.flatnonzero(sky)]


# ---------------------------------------------------------------------------------------------
# one view, the workspace


@dataclass
class ViewFill:
    """Step 1 of the pass on one view: its regions, their planes and what they filled."""

    depth: np.ndarray
    """(H, W) float32: the network's depth with the planes filled in."""
    filled: np.ndarray
    """(H, W) bool: the pixels a plane gave their depth."""
    labels: np.ndarray
    """(H, W) int32: the regions (``regions``), 0 outside any."""
    support: np.ndarray
    """(H, W) float32: the confirmed depth (``fusion.validated_depth``), 0 elsewhere."""
    blank: np.ndarray
    """(labels.max() + 1,) bool: the blank regions."""
    planes: dict[int, np.ndarray]
    """Region → its accepted plane (a, b, c) (``fit_plane``)."""


class ArrayStore:
    """Named arrays per view: in memory, or (``folder``) one ``.npz`` per view there with the last
    ``capacity`` views read kept (a large scene's maps are not all held)."""

    def __init__(self, folder: Path | None = None, capacity: int = 12):
        self.folder, self.capacity = folder, max(capacity, 2)
        self._held: dict[int, dict[str, np.ndarray]] = {}
        self._lock = threading.Lock()  # the pass's views run on threads (``per_view``)
        if folder is not None:
            folder.mkdir(parents=True, exist_ok=True)

    def __contains__(self, i: int) -> bool:
        return i in self._held or (self.folder is not None and (self.folder / f"{i}.npz").exists())

    def put_arrays(self, i: int, arrays: dict[str, np.ndarray]) -> None:
        if self.folder is not None:
            with atomic_path(self.folder / f"{i}.npz") as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, **arrays)
        with self._lock:
            self._held.pop(i, None)
            self._keep(i, arrays)

    def get_arrays(self, i: int) -> dict[str, np.ndarray]:
        with self._lock:
            arrays = self._held.pop(i, None)
            if arrays is not None:
                self._keep(i, arrays)
                return arrays
        with np.load(self.folder / f"{i}.npz") as z:
            arrays = {k: z[k] for k in z.files}
        with self._lock:
            self._keep(i, arrays)
        return arrays

    def _keep(self, i: int, arrays: dict[str, np.ndarray]) -> None:
        self._held[i] = arrays
        while self.folder is not None and len(self._held) > self.capacity:
            self._held.pop(next(iter(self._held)))

    def remove(self) -> None:
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)


class FillStore(ArrayStore):
    """The step-1 fills (``ViewFill``) of every view, for the vote (``ArrayStore``)."""

    def put(self, i: int, fill: ViewFill) -> None:
        planes = np.array([[r, *p] for r, p in fill.planes.items()], np.float64).reshape(-1, 4)
        self.put_arrays(i, {"depth": fill.depth, "filled": fill.filled, "labels": fill.labels,
                            "support": fill.support, "blank": fill.blank, "planes": planes})

    def get(self, i: int) -> ViewFill:
        z = self.get_arrays(i)
        return ViewFill(z["depth"], z["filled"], z["labels"], z["support"], z["blank"],
                        {int(row[0]): row[1:].copy() for row in z["planes"]})

    def depth(self, i: int) -> np.ndarray:
        return self.get_arrays(i)["depth"]


class FinishedMaps(MapStore):
    """A MapStore whose depth and confidence are the pass's own finished maps (``finished``: an
    ArrayStore of view → {"depth", "confidence"} (H, W) float32), photos and scene from ``base``."""

    def __init__(self, base: MapStore, finished: ArrayStore):
        super().__init__(base.ws, base.scene, base.capacity, base.normal_radius)
        self.finished = finished

    def has_depth(self, i: int) -> bool:
        return i in self.finished

    def depth(self, i: int) -> np.ndarray:
        return self._cached("depth", i, lambda: self.finished.get_arrays(i)["depth"])

    def confidence(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        c = self.finished.get_arrays(i)["confidence"]
        return c if c.shape == shape else cv2.resize(c, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def fill_view(store, i: int, sources: list[int], fusion: FusionConfig, conf: PlanesConfig,
              blank_only: bool = False) -> ViewFill:
    """Step 1 on view ``i``: its regions' planes (``region_planes``; ``blank_only``: the blank regions'
    alone) filled into the network's depth (``store``: a MapStore over the network's maps, or over
    the pass's finished maps for the refit); the network's depth alone when the planes are off."""
    from .fusion import validated_depth

    view, depth = store.scene.views[i], store.depth(i)
    if not conf.enabled:
        return ViewFill(depth.copy(), np.zeros(depth.shape, bool), np.zeros(depth.shape, np.int32),
                        np.zeros(depth.shape, np.float32), np.zeros(1, bool), {})
    rgb = store.colors(i).reshape(*depth.shape, 3)
    labels = dim_regions_removed(regions(rgb, conf), brightest(rgb), conf.min_brightness)
    blank, reach, faint = region_masks(labels, conf, store.grey(i))
    # the support is read only on the regions (blank_only: the blank ones) and their bands: those are tested
    tested = region_bands(labels, blank if blank_only else np.ones(len(blank), bool))
    support, _ = validated_depth(store, i, sources, fusion, pixels=tested)
    planes = region_planes(support, labels, conf, np.random.default_rng(i), blank, reach, faint, blank_only)
    out, filled = depth.copy(), np.zeros(depth.shape, bool)
    fill_planes(out, filled, planes, labels, support, blank, reach, conf, _bounds(view))
    return ViewFill(out, filled, labels, support, blank, planes)


def revoted(store, i: int, fill: ViewFill, chosen: dict[int, np.ndarray], conf: PlanesConfig) -> ViewFill:
    """``fill`` with each region of ``chosen`` (region → plane, ``plane_vote.vote``) refilled from the
    network's depth with its new plane."""
    network = store.depth(i)
    out, filled = fill.depth.copy(), fill.filled.copy()
    for r in chosen:
        region = fill.labels == r
        out[region], filled[region] = network[region], False
    fill_planes(out, filled, chosen, fill.labels, fill.support, fill.blank,
                edge_reach(fill.labels, conf.support_reach), conf, _bounds(store.scene.views[i]))
    return ViewFill(out, filled, fill.labels, fill.support, fill.blank, {**fill.planes, **chosen})


def _bounds(view) -> tuple[float, float]:
    """The view's depth range (0, ∞ where unknown): the fills stay inside it."""
    return view.depth_min or 0.0, view.depth_max or np.inf


def finish_view(store, i: int, sources: list[int], fill: ViewFill, conf: PlanesConfig,
                refine: RefineConfig | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """The rest of the pass on view ``i`` after its planes: sky removed and the other textured pixels
    refined (``patchrecon.refine``) → (depth (H, W), confidence (H, W), counts)."""
    out, filled = fill.depth.copy(), fill.filled
    confidence = store.confidence(i, out.shape).copy()
    sky = np.zeros(out.shape, bool)
    if conf.enabled and conf.sky:
        sky = np.isin(fill.labels, sky_labels(store, i, sources, fill.labels, out, conf))
        out[sky], confidence[sky] = 0, 0
    refined = 0
    if refine is not None and refine.enabled:
        from .refine import refine_view

        out, refined, photometric = refine_view(store, i, sources, out, sky, refine)
        if photometric is not None:
            confidence = confidence * photometric
    return out.astype(np.float32), confidence, {"filled": int((filled & ~sky).sum()), "sky": int(sky.sum()),
                                                 "refined": refined, "pixels": int(out.size)}


def complete_view(store, i: int, sources: list[int], fusion: FusionConfig, conf: PlanesConfig,
                  refine: RefineConfig | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """View ``i``'s network depth with its planes filled in (step 1 alone: no vote), its sky removed
    and its other textured pixels refined → (depth (H, W), confidence (H, W), counts). ``store``: a
    MapStore over the network's maps."""
    return finish_view(store, i, sources, fill_view(store, i, sources, fusion, conf), conf, refine)


def sources_among(scene: Scene, views: list[int], num: int) -> dict[int, list[int]]:
    """Each of ``views`` → those of its first ``num`` sources that are among ``views``."""
    have = set(views)
    return {i: [s for s in scene.views[i].sources[:num] if s in have and s != i] for i in views}


def completed(store, plan: dict[int, list[int]], fusion: FusionConfig, conf: PlanesConfig,
              refine: RefineConfig | None = None, fills: FillStore | None = None,
              finished: ArrayStore | None = None):
    """The whole pass over the views of ``plan`` (view → its sources): step 1 on every view, the vote
    (``plane_vote``, ``planes.vote``), then sky and refinement, then (``refit``) the blank regions'
    planes again from the finished maps (``refitted``) → yields (view, depth (H, W), confidence (H, W),
    counts) view by view. ``fills``: where step 1's maps wait (default: memory); ``finished``: where
    the finished maps wait for the refit (default: memory)."""
    fills = fills if fills is not None else FillStore()
    chosen = _step1(store, plan, fusion, conf, fills, blank_only=False)
    if not (conf.enabled and conf.refit):
        done = per_view(lambda i: _finished(store, i, plan[i], fills, chosen, conf, refine), list(plan))
        for i, result in zip(plan, done, strict=True):
            yield (i, *result)
        return
    finished = finished if finished is not None else ArrayStore()
    counts = {}
    done = per_view(lambda i: _finished(store, i, plan[i], fills, chosen, conf, refine), list(plan))
    for i, (depth, confidence, counts[i]) in zip(plan, done, strict=True):
        finished.put_arrays(i, {"depth": depth, "confidence": confidence})
    yield from refitted(FinishedMaps(store, finished), plan, fusion, conf, fills, counts)


def _step1(store, plan: dict[int, list[int]], fusion: FusionConfig, conf: PlanesConfig, fills: FillStore,
           blank_only: bool) -> dict[int, dict[int, np.ndarray]]:
    """Step 1 on every view of ``plan`` into ``fills``, then the vote → its choices (``plane_vote.vote``)."""
    from .plane_vote import vote

    done = per_view(lambda i: fill_view(store, i, plan[i], fusion, conf, blank_only), list(plan))
    for i, fill in zip(plan, done, strict=True):
        fills.put(i, fill)
    return vote(fills, store.scene, plan, conf, fusion) if conf.enabled and conf.vote else {}


def _finished(store, i: int, sources: list[int], fills: FillStore, chosen: dict, conf: PlanesConfig,
              refine: RefineConfig | None) -> tuple[np.ndarray, np.ndarray, dict]:
    fill = fills.get(i)
    if i in chosen:
        fill = revoted(store, i, fill, chosen[i], conf)
    depth, confidence, counts = finish_view(store, i, sources, fill, conf, refine)
    return depth, confidence, {**counts, "revoted": len(chosen.get(i, {})), "refit": 0}


def refitted(store: FinishedMaps, plan: dict[int, list[int]], fusion: FusionConfig, conf: PlanesConfig,
             fills: FillStore, counts: dict[int, dict]):
    """The refit: the blank regions' planes fitted again, as in step 1 and the vote, to the edge bands
    that fusion confirms on the finished maps (``store``: refined, the other views' planes filled in),
    and their fills replacing the first ones; every other pixel stays as it was finished (the
    network's depth on a blank region's band is off by its fattening at silhouettes and occluders,
    and the refinement mends part of that). Yields (view, depth (H, W), confidence (H, W), counts)."""
    chosen = _step1(store, plan, fusion, conf, fills, blank_only=True)
    for i in plan:
        fill = fills.get(i)
        if i in chosen:
            fill = revoted(store, i, fill, chosen[i], conf)
        depth = store.depth(i).copy()
        again = fill.blank[fill.labels] & (fill.labels > 0) & fill.filled & (depth > 0)
        depth[again] = fill.depth[again]
        yield i, depth, store.confidence(i, depth.shape), {**counts[i], "refit": int(again.sum())}


def complete_views(store, views: list[int], fusion: FusionConfig, conf: PlanesConfig,
                   refine: RefineConfig | None = None) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Each of ``views`` completed (``completed``) from the maps of its first ``fusion.num_sources``
    sources among ``views`` → {view: (depth (H, W), confidence (H, W))}; every pass reads the store's
    network maps (none is replaced here), a view without such sources is left out."""
    plan = {i: s for i, s in sources_among(store.scene, views, fusion.num_sources).items() if s}
    return {i: (d, c) for i, d, c, _ in completed(store, plan, fusion, conf, refine)}


def _settings(conf: PlanesConfig, fusion: FusionConfig, refine: RefineConfig | None) -> dict:
    return {"planes": dataclasses.asdict(conf), "fusion": dataclasses.asdict(fusion),
            "refine": dataclasses.asdict(refine) if refine is not None else None}


def forget_network_maps(ws: Workspace, stem: str) -> None:
    """The depth stage is about to write view ``stem``: its kept network maps are stale."""
    net = NetworkMaps(ws.root)
    for path in (net.depth_path(stem), net.conf_path(stem)):
        path.unlink(missing_ok=True)


def _keep_network_maps(ws: Workspace, scene: Scene) -> bool:
    """Copy into ``depth/network/`` every map the depth stage wrote since the last pass (a view with
    no kept copy: the depth stage removes it before it writes, ``forget_network_maps``); True when
    any was copied."""
    net, changed = NetworkMaps(ws.root), False
    for view in scene.views:
        path = ws.depth_path(view.stem)
        if not path.exists() or (net.depth_path(view.stem).exists() and net.conf_path(view.stem).exists()):
            continue
        pairs = ((path, net.depth_path(view.stem)), (ws.conf_path(view.stem), net.conf_path(view.stem)))
        for src, dst in pairs:
            if src.exists():
                with atomic_path(dst) as tmp:
                    shutil.copyfile(src, tmp)
        changed = True
    return changed


def restore_network_maps(ws: Workspace, scene: Scene) -> int:
    """Put the network's maps back where the pass had written its own (the pass switched off) and
    drop the kept copies; returns how many views."""
    from .depth import output_paths, write_view

    net, restored = NetworkMaps(ws.root), 0
    (ws.depth / RECORD).unlink(missing_ok=True)
    for view in scene.views:
        if not (net.depth_path(view.stem).exists() and net.conf_path(view.stem).exists()):
            continue
        depth, conf = read_pfm(net.depth_path(view.stem)), read_pfm(net.conf_path(view.stem))
        write_view(output_paths(ws, view), depth, conf, view.scaled_K(depth.shape[1], depth.shape[0]))
        forget_network_maps(ws, view.stem)
        restored += 1
    return restored


def main(conf: PlanesConfig, ws: Path | Workspace, fusion: FusionConfig | None = None,
         overwrite: bool = False, refine: RefineConfig | None = None) -> dict:
    """The pass over every view with a depth map (``fusion``: the rule that confirms the support,
    default FusionConfig(); ``refine``: the photometric refinement after the planes, none by
    default); skipped when its record shows a finished pass with the same settings and no map the
    depth stage wrote since. Off (planes and refinement both): the network's maps are put back.
    Returns the counts written to the summary.

    Interrupted anywhere, a rerun gives the uninterrupted result: the record is removed before the
    first map is rewritten and written after the last; the network's maps are copied first."""
    from .depth import output_paths, write_view
    from .fusion import plan_views
    from .fusion.store import MapStore

    ws = Workspace(ws) if not isinstance(ws, Workspace) else ws
    scene = Scene.from_json(ws.scene_json)
    if not conf.enabled and not (refine is not None and refine.enabled):
        n = restore_network_maps(ws, scene)
        if n:
            logger.info(f"planes: off, the network's depth maps of {n} views put back")
        return {}
    fusion = fusion or FusionConfig()
    record_path = ws.depth / RECORD
    try:
        record = json.loads(record_path.read_text()) if record_path.exists() else {}
    except (OSError, ValueError):
        record = {}
    changed = _keep_network_maps(ws, scene)
    if not (changed or overwrite) and record.get("settings") == _settings(conf, fusion, refine):
        logger.info("planes: the depth maps already hold their planes and sky (--overwrite to redo)")
        return record.get("counts", {})
    store = MapStore(NetworkMaps(ws.root), scene, capacity=fusion.num_sources + 2)  # no recomputed normals
    try:
        plan, _ = plan_views(scene, store, fusion)
    except PatchreconError as e:
        logger.warning(f"planes: skipped ({e})")
        return {}
    record_path.unlink(missing_ok=True)
    totals = {"filled": 0, "sky": 0, "refined": 0, "pixels": 0, "revoted": 0, "refit": 0}
    fills = FillStore(ws.depth / FILLS, capacity=fusion.num_sources + 2)
    finished = ArrayStore(ws.depth / FINISHED, capacity=fusion.num_sources + 2)
    try:
        with timed() as info:
            for i, depth, confidence, counts in completed(store, plan, fusion, conf, refine, fills, finished):
                view = scene.views[i]
                K = view.scaled_K(depth.shape[1], depth.shape[0])
                write_view(output_paths(ws, view), depth, confidence, K)
                for k in totals:
                    totals[k] += counts[k]
    finally:
        fills.remove()  # also when interrupted: a rerun starts again from the network's maps
        finished.remove()
    counts = {"views": len(plan), **{f"{k}_share": totals[k] / max(totals["pixels"], 1)
                                     for k in ("filled", "sky", "refined", "refit")},
              "revoted_regions": totals["revoted"], **info}
    write_json_atomic(record_path, {"settings": _settings(conf, fusion, refine), "counts": counts})
    logger.info(f"planes: {len(plan)} views, {counts['filled_share']:.1%} of the pixels from planes, "
                f"{counts['revoted_regions']} regions' planes changed by the vote, "
                f"{counts['sky_share']:.1%} sky removed, {counts['refined_share']:.1%} refined, "
                f"{counts['refit_share']:.1%} from the refit's planes, "
                f"{info['seconds']:.1f} s")
    ws.update_summary("planes", counts)
    return counts
