"""Point cloud vs ground-truth points: DTU accuracy / completeness / overall and, at a list of
tolerances, precision / recall / F-score (Tanks and Temples, ETH3D).

DTU definitions (the official MATLAB code: PointCompareMain.m, MaxDistCP.m, ComputeStat_web.m):

- the reconstruction is thinned so that no two points are closer than ``density`` (random-order
  greedy thinning, reducePts_haa.m; the order comes from ``seed``);
- accuracy = mean distance from the thinned points that lie in the observation mask (ObsMask*.mat,
  voxel index round((x − BB_min)/Res)) to the GT points; completeness = mean distance from the GT
  points above the ground plane (Plane*.mat: P·[x, 1] > 0) to the thinned points; both only over
  points inside the evaluation box and ignoring distances ≥ ``max_dist``; overall = their mean.
  The box is MaxDistCP's grid over BB (BB_min up to BB_min + (⌊(BB_max − BB_min)/max_dist⌋ + 1)·max_dist)
  when an ObsMask is given, else ``bbox`` (inclusive), else everything.

Precision(τ) = share of the evaluated (thinned, in-box, in-mask) reconstruction points closer than τ
to the GT; recall(τ) = share of the evaluated GT points closer than τ to the thinned reconstruction;
F = 2PR / (P + R). Distances here are not capped: a point farther than ``max_dist`` is simply not
within τ. All distances are in the clouds' own units.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import PatchreconError
from ..log import logger

UNIT_MISMATCH_RATIO = 10.0
"""Warn when the extents of the reconstruction and the GT differ by more than this factor."""


@dataclass
class ObsMask:
    """DTU observation mask: voxel (i, j, k) covers BB_min + (i, j, k)·res (± res/2)."""

    mask: np.ndarray
    """(X, Y, Z) bool."""
    bb: np.ndarray
    """(2, 3) min / max corner."""
    res: float


def _loadmat(path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Variables of a MATLAB file (v5 via scipy.io, v7.3/HDF5 via h5py, transposed back)."""
    import scipy.io

    path = Path(path)
    if not path.is_file():
        raise PatchreconError(f"{path} not found")
    try:
        d = scipy.io.loadmat(str(path), variable_names=list(names))
    except NotImplementedError:  # MATLAB v7.3 = HDF5
        import h5py

        with h5py.File(path, "r") as f:
            d = {n: np.array(f[n]).T for n in names if n in f}
    except (ValueError, OSError) as e:
        raise PatchreconError(f"cannot read MATLAB file {path}: {e}") from e
    missing = [n for n in names if n not in d]
    if missing:
        raise PatchreconError(f"{path} has no variable {', '.join(missing)} (expected {', '.join(names)})")
    return d


def load_obs_mask(path: Path) -> ObsMask:
    """Read a DTU ``ObsMask<scan>_10.mat`` (variables ObsMask, BB, Res)."""
    d = _loadmat(path, ("ObsMask", "BB", "Res"))
    bb = np.asarray(d["BB"], dtype=np.float64).reshape(2, 3)
    return ObsMask(np.asarray(d["ObsMask"]).astype(bool), bb, float(np.asarray(d["Res"]).ravel()[0]))


def load_plane(path: Path) -> np.ndarray:
    """Read a DTU ``Plane<scan>.mat`` → (4,) plane P; points with P·[x, y, z, 1] > 0 are kept."""
    return np.asarray(_loadmat(path, ("P",))["P"], dtype=np.float64).ravel()[:4]


def in_obs_mask(points: np.ndarray, obs: ObsMask) -> np.ndarray:
    """(N,) bool: the point's voxel (nearest, as MATLAB's round) is observed.

    Example:
        >>> obs = ObsMask(np.ones((2, 2, 2), bool), np.array([[0., 0, 0], [2, 2, 2]]), 1.0)
        >>> in_obs_mask(np.array([[0.4, 0.4, 1.4], [0.4, 0.4, 1.6]]), obs).tolist()
        [True, False]
    """
    idx = np.floor((points - obs.bb[0]) / obs.res + 0.5).astype(np.int64)
    shape = np.array(obs.mask.shape)
    inside = np.all((idx >= 0) & (idx < shape), axis=1)
    out = np.zeros(len(points), dtype=bool)
    i = idx[inside]
    out[inside] = obs.mask[i[:, 0], i[:, 1], i[:, 2]]
    return out


def above_plane(points: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """(N,) bool: P·[x, 1] > 0."""
    return points @ plane[:3] + plane[3] > 0


def dtu_box(obs: ObsMask, max_dist: float) -> np.ndarray:
    """(2, 3) region MaxDistCP.m measures distances in: whole max_dist cells from BB_min covering BB."""
    cells = np.floor((obs.bb[1] - obs.bb[0]) / max_dist) + 1
    return np.stack([obs.bb[0], obs.bb[0] + cells * max_dist])


def spatial_order(points: np.ndarray, cells: int = 128) -> np.ndarray:
    """A permutation that groups nearby points (sort by coarse voxel): k-d tree queries in this order
    are several times faster than in random order (cache locality)."""
    lo = points.min(axis=0)
    size = max(float((points.max(axis=0) - lo).max()) / cells, 1e-12)
    key = np.zeros(len(points), dtype=np.int64)
    for c in range(3):
        key = key * (cells + 1) + np.minimum((points[:, c] - lo[c]) / size, cells).astype(np.int64)
    return np.argsort(key, kind="stable")


def _tree(points: np.ndarray) -> cKDTree:
    # unbalanced (sliding midpoint) trees build faster and, on surface-like clouds, answer faster
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def reduce_points(points: np.ndarray, density: float, seed: int = 0,
                  priority: np.ndarray | None = None) -> np.ndarray:
    """Indices of a subset in which no two points are within ``density`` (DTU's reducePts_haa).

    Points are visited in a random order (``seed``), or by ascending ``priority`` (N,) (ties in the
    random order); a visited point that is still present removes its neighbours within ``density``.
    Computed exactly, in parallel rounds: a point is kept when
    it comes first in the order among its undecided neighbours (this equals the sequential result).

    Example:
        >>> reduce_points(np.array([[0., 0, 0], [0.1, 0, 0], [1, 0, 0]]), 0.2).size
        2
    """
    n = len(points)
    if density <= 0 or n < 2:
        return np.arange(n)
    order = spatial_order(points)
    pairs = _tree(points[order]).query_pairs(density, output_type="ndarray")
    a, b = order[pairs[:, 0]], order[pairs[:, 1]]
    rank = np.empty(n, dtype=np.int64)
    rank[np.random.default_rng(seed).permutation(n)] = np.arange(n)
    if priority is not None:
        rank[np.lexsort((rank, np.asarray(priority)))] = np.arange(n)
    return _greedy_by_rank(n, np.concatenate([a, b]), np.concatenate([b, a]), rank)


def _greedy_by_rank(n: int, a: np.ndarray, b: np.ndarray, rank: np.ndarray) -> np.ndarray:
    state = np.zeros(n, dtype=np.int8)  # 0 undecided, 1 kept, 2 removed
    while True:
        live = (state[a] == 0) & (state[b] == 0)
        a, b = a[live], b[live]
        first = np.full(n, np.iinfo(np.int64).max)
        np.minimum.at(first, a, rank[b])
        kept = (state == 0) & (rank < first)
        state[kept] = 1
        state[b[kept[a]]] = 2
        if not (state == 0).any():
            return np.flatnonzero(state == 1)


def _tolerance_key(t: float | str) -> str:
    return t.strip() if isinstance(t, str) else f"{t:g}"


def check_points(points: np.ndarray, what: str) -> np.ndarray:
    """(N, 3) float64 finite points, or a PatchreconError naming ``what``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PatchreconError(f"{what}: expected (N, 3) points, got shape {points.shape}")
    if len(points) == 0:
        raise PatchreconError(f"{what} has no points")
    bad = int((~np.isfinite(points).all(axis=1)).sum())
    if bad:
        raise PatchreconError(f"{what} has {bad} points with NaN/inf coordinates")
    return points


def extent(points: np.ndarray) -> float:
    """Diagonal of the 1st–99th percentile box (robust size of a cloud)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))


def unit_warning(cloud: np.ndarray, gt: np.ndarray) -> str | None:
    """A message when the two clouds' extents differ by more than UNIT_MISMATCH_RATIO."""
    ec, eg = extent(cloud), extent(gt)
    ratio = max(ec, eg) / max(min(ec, eg), 1e-12)
    if ratio > UNIT_MISMATCH_RATIO:
        return (f"reconstruction extent {ec:.4g} vs GT extent {eg:.4g} ({ratio:.0f}×): "
                "different units or scale? distances are in the clouds' own units")
    return None


def _mean(x: np.ndarray) -> float:
    return float(x.mean()) if x.size else float("nan")


def _median(x: np.ndarray) -> float:
    return float(np.median(x)) if x.size else float("nan")


def evaluate_cloud(cloud_pts: np.ndarray, gt_pts: np.ndarray, tolerances: Sequence[float | str] = (1, 2, 5),
                   max_dist: float = 20.0, density: float = 0.2, obs_mask: ObsMask | None = None,
                   plane: np.ndarray | None = None, bbox: np.ndarray | None = None, seed: int = 0) -> dict:
    """DTU accuracy / completeness / overall and P / R / F at ``tolerances`` (see module docstring).

    cloud_pts (N, 3), gt_pts (M, 3) in the same units; ``density`` 0 skips thinning. Tolerances may
    be strings (kept verbatim as keys: "1", "2.5") or numbers (keys formatted with %g).
    Returns {accuracy, completeness, overall, accuracy_median, completeness_median,
    precision{τ}, recall{τ}, fscore{τ}, counts{...}, params{...}, warnings[...]}; NaN when a side
    has no distance below max_dist.
    """
    cloud, gt = check_points(cloud_pts, "reconstruction"), check_points(gt_pts, "GT")
    tols = {_tolerance_key(t): float(t) for t in tolerances}
    warnings = [w for w in (unit_warning(cloud, gt),) if w]
    for w in warnings:
        logger.warning(w)
    data = cloud[reduce_points(cloud, density, seed)]
    box = dtu_box(obs_mask, max_dist) if obs_mask is not None and bbox is None else bbox
    data_sel = _in_box(data, box, half_open=bbox is None)
    if obs_mask is not None:
        data_sel &= in_obs_mask(data, obs_mask)
    gt_sel = _in_box(gt, box, half_open=bbox is None)
    if plane is not None:
        gt_sel &= above_plane(gt, np.asarray(plane, dtype=np.float64))
    upper = max([max_dist, *tols.values()])
    d_data = _distances(data[data_sel], gt, upper)
    d_gt = _distances(gt[gt_sel], data, upper)
    return _summarise(d_data, d_gt, tols, max_dist, {
        "cloud": len(cloud), "cloud_reduced": len(data), "cloud_evaluated": int(data_sel.sum()),
        "gt": len(gt), "gt_evaluated": int(gt_sel.sum())},
        {"max_dist": max_dist, "density": density, "tolerances": list(tols), "obs_mask": obs_mask is not None,
         "plane": plane is not None, "bbox": None if box is None else np.asarray(box).tolist(), "seed": seed},
        warnings)


def _in_box(points: np.ndarray, box: np.ndarray | None, half_open: bool) -> np.ndarray:
    if box is None:
        return np.ones(len(points), dtype=bool)
    lo, hi = np.asarray(box, dtype=np.float64)
    upper = points < hi if half_open else points <= hi
    return np.all((points >= lo) & upper, axis=1)


def _distances(src: np.ndarray, dst: np.ndarray, upper: float) -> np.ndarray:
    """Nearest-neighbour distance of every src point to dst; inf beyond ``upper``."""
    if len(src) == 0:
        return np.zeros(0)
    tree = _tree(dst[spatial_order(dst)])
    order = spatial_order(src)
    d = np.empty(len(src))
    d[order], _ = tree.query(src[order], k=1, distance_upper_bound=np.nextafter(upper, np.inf), workers=-1)
    return d


def _summarise(d_data: np.ndarray, d_gt: np.ndarray, tols: dict[str, float], max_dist: float, counts: dict,
               params: dict, warnings: list[str]) -> dict:
    acc_in, comp_in = d_data[d_data < max_dist], d_gt[d_gt < max_dist]
    acc, comp = _mean(acc_in), _mean(comp_in)
    prec = {k: _mean(d_data < t) for k, t in tols.items()}
    rec = {k: _mean(d_gt < t) for k, t in tols.items()}
    f = {k: (2 * prec[k] * rec[k] / (prec[k] + rec[k]) if prec[k] + rec[k] > 0 else 0.0) for k in tols}
    counts.update(cloud_inliers=int(acc_in.size), gt_inliers=int(comp_in.size))
    return {"accuracy": acc, "completeness": comp, "overall": (acc + comp) / 2,
            "accuracy_median": _median(acc_in), "completeness_median": _median(comp_in),
            "precision": prec, "recall": rec, "fscore": f, "counts": counts, "params": params,
            "warnings": warnings}


def read_points(path: Path, drop_nonfinite: bool = False) -> np.ndarray:
    """(N, 3) float64 vertices of a PLY file (point cloud or mesh), checked.

    Empty files and NaN/inf points are one-line PatchreconErrors (``drop_nonfinite`` drops such
    points with a warning instead). Colours and normals are not needed.
    """
    from ..io.ply import read_ply

    path = Path(path)
    if not path.is_file():
        raise PatchreconError(f"{path} not found")
    xyz = np.asarray(read_ply(path)["xyz"], dtype=np.float64)
    if len(xyz) == 0:
        raise PatchreconError(f"{path} has no points")
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        if not drop_nonfinite:
            raise PatchreconError(f"{path}: {bad} of {len(xyz)} points have NaN/inf coordinates "
                                  "(pass --drop-nonfinite to ignore them)")
        logger.warning(f"{path}: dropped {bad} of {len(xyz)} points with NaN/inf coordinates")
        xyz = xyz[finite]
        if len(xyz) == 0:
            raise PatchreconError(f"{path} has no finite points")
    return xyz
