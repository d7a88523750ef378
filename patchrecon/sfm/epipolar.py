"""Matching of a photo pair along its known epipolar lines (known cameras; no RANSAC: the geometry is
given), into the pycolmap database as matches and a two-view geometry.

Epipolar matching of a pair: keypoints are undistorted with their camera; the candidates of a
keypoint of photo 1 are the keypoints of photo 2 within ``known_max_epipolar_error`` pixels of its
epipolar line whose line passes as close to it in photo 1 and whose two rays meet in front of both
cameras. Among those, the descriptor distances (angles between the SIFT vectors, as pycolmap's) pass
pycolmap's ratio test, maximum distance and cross check. Finding the candidates: every epipolar line
of photo 2 goes through the epipole, so keypoints sorted by the direction of their line from it give
each keypoint's candidates as one window of a sorted array (a few windows, by distance from the
epipole); the windows are conservative, and the exact distances are checked after.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ..config import SfMConfig
from .progress import StageProgress


@dataclass(frozen=True)
class Features:
    """One photo's keypoints for epipolar matching: ``rays`` (n, 3) undistorted, on the z = 1 plane of
    the camera; ``pixels`` (n, 3) the same in homogeneous pinhole pixels (``K @ rays``); ``desc`` (n, 128)
    uint8 SIFT; ``norms`` (n,) their lengths."""

    rays: np.ndarray
    pixels: np.ndarray
    desc: np.ndarray
    norms: np.ndarray
    K: np.ndarray


def load_features(d: pycolmap.Database, rec: pycolmap.Reconstruction, image_id: int) -> Features:
    """Keypoints and descriptors of ``image_id`` from the open database, undistorted with its camera."""
    cam = rec.cameras[rec.images[image_id].camera_id]
    xy = np.ascontiguousarray(d.read_keypoints(image_id)[:, :2], dtype=np.float64)
    rays = np.concatenate([cam.cam_from_img(xy).reshape(-1, 2), np.ones((len(xy), 1))], 1)
    desc = np.ascontiguousarray(d.read_descriptors(image_id).data)
    K = cam.calibration_matrix()
    return Features(rays, rays @ K.T, desc, np.linalg.norm(desc.astype(np.float32), axis=1).clip(1e-6), K)


def match_epipolar(rec: pycolmap.Reconstruction, db: Path, pairs: list[tuple[int, int]], conf: SfMConfig,
                   progress: StageProgress, label: str) -> None:
    """Epipolar matching of ``pairs`` (module docstring) on ``conf.num_threads`` threads; matches and
    calibrated two-view geometries (inliers = matches) go to ``db``. Pairs matched before are skipped."""
    sift, min_inliers = pycolmap.SiftMatchingOptions(), pycolmap.TwoViewGeometryOptions().min_num_inliers
    with pycolmap.Database.open(db) as d:
        todo = [(a, b) for a, b in pairs if not d.exists_matches(a, b)]
        feats = {i: load_features(d, rec, i) for i in sorted({i for p in todo for i in p})}

        def one(pair: tuple[int, int]) -> np.ndarray:
            rel = _cam2_from_cam1(rec, *pair)
            return epipolar_matches(feats[pair[0]], feats[pair[1]], rel.rotation.matrix(),
                                    np.asarray(rel.translation), conf.known_max_epipolar_error,
                                    sift.max_ratio, sift.max_distance)

        threads = conf.num_threads if conf.num_threads > 0 else (os.cpu_count() or 1)
        with progress.task(f"matching features ({label})", total=len(pairs)) as advance, \
                ThreadPoolExecutor(threads) as pool:
            advance(len(pairs) - len(todo))
            for (a, b), matches in zip(todo, pool.map(one, todo), strict=True):
                _write_pair(d, rec, a, b, matches, min_inliers)
                advance(1)


def _cam2_from_cam1(rec: pycolmap.Reconstruction, a: int, b: int) -> pycolmap.Rigid3d:
    return rec.images[b].cam_from_world() * rec.images[a].cam_from_world().inverse()


def _write_pair(d: pycolmap.Database, rec: pycolmap.Reconstruction, a: int, b: int, matches: np.ndarray,
                min_inliers: int) -> None:
    """Matches of the pair, and (from ``min_inliers`` on) a calibrated two-view geometry of them all."""
    d.write_matches(a, b, matches)
    if len(matches) < min_inliers:
        return
    rel = _cam2_from_cam1(rec, a, b)
    geometry = pycolmap.TwoViewGeometry()
    geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
    geometry.cam2_from_cam1 = rel
    geometry.E = _skew(np.asarray(rel.translation)) @ rel.rotation.matrix()
    K1 = rec.cameras[rec.images[a].camera_id].calibration_matrix()
    K2 = rec.cameras[rec.images[b].camera_id].calibration_matrix()
    geometry.F = np.linalg.inv(K2).T @ geometry.E @ np.linalg.inv(K1)
    geometry.inlier_matches = matches
    d.write_two_view_geometry(a, b, geometry)


def _skew(t: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix: ``_skew(t) @ v == np.cross(t, v)``."""
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


# -- epipolar matching of one pair (numpy) ----------------------------------------------------------
CHUNK = 1 << 15
"""Candidate pairs processed at once (keeps the gathered descriptors in cache)."""
EPIPOLE_BINS = 8
"""Keypoints of photo 2 are grouped by distance from the epipole (geometric bins) for the windows."""


def epipolar_matches(f1: Features, f2: Features, R: np.ndarray, t: np.ndarray, max_error: float,
                     max_ratio: float, max_distance: float) -> np.ndarray:
    """(M, 2) uint32 keypoint indices matched along the epipolar lines of cam2_from_cam1 = [R|t].

    Example (100 points seen by two cameras 1 apart; descriptor k is one-hot at k):
        >>> X = np.random.default_rng(0).uniform([-2, -2, 4], [2, 2, 8], (100, 3))
        >>> K, t = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.array([-1.0, 0, 0])
        >>> desc = (np.eye(100, 128) * 200 + 1).astype(np.uint8)
        >>> f1, f2 = _features(X / X[:, 2:], K, desc), _features((X + t) / (X + t)[:, 2:], K, desc)
        >>> m = epipolar_matches(f1, f2, np.eye(3), t, 4.0, 0.8, 0.7)
        >>> len(m), bool((m[:, 0] == m[:, 1]).all())
        (100, True)
        >>> len(epipolar_matches(f1, f2, np.eye(3), -t, 4.0, 0.8, 0.7))  # same lines, points behind
        0
    """
    if np.linalg.norm(t) == 0 or not len(f1.rays) or not len(f2.rays):
        return np.zeros((0, 2), np.uint32)
    F = np.linalg.inv(f2.K).T @ _skew(t) @ R @ np.linalg.inv(f1.K)
    F /= np.linalg.norm(F)
    lines2, lines1 = f1.pixels @ F.T, f2.pixels @ F  # epipolar lines in photo 2 (of 1's keypoints), in 1
    I, J = band_candidates(lines2, f2.pixels, f2.K @ t, max_error)
    geo = {"lines2": lines2, "n2": np.linalg.norm(lines2[:, :2], axis=1),
           "n1": np.linalg.norm(lines1[:, :2], axis=1), "Rr1": f1.rays @ R.T}
    geo.update(tRr1=geo["Rr1"] @ t, q1=np.einsum("ij,ij->i", geo["Rr1"], geo["Rr1"]), tr2=f2.rays @ t,
               q2=np.einsum("ij,ij->i", f2.rays, f2.rays))
    parts = [_check_candidates(I[k:k + CHUNK], J[k:k + CHUNK], f1, f2, geo, max_error)
             for k in range(0, len(I), CHUNK)]
    I, J, sim = (np.concatenate([p[n] for p in parts]) if parts else np.zeros(0) for n in range(3))
    return mutual_ratio_matches(I.astype(np.int64), J.astype(np.int64), sim, len(f1.rays), len(f2.rays),
                                max_ratio, max_distance)


def band_candidates(lines: np.ndarray, points: np.ndarray, epipole: np.ndarray,
                    max_error: float) -> tuple[np.ndarray, np.ndarray]:
    """(I, J): every point j (homogeneous pixels, z = 1, (N2, 3)) within ``max_error`` px of line i
    ((N1, 3), all through ``epipole``), and some more (the exact test is the caller's).

    Example:
        >>> lines = np.array([[0.0, 1, -10], [1.0, 0, -30]])  # y = 10 and x = 30: epipole at (30, 10)
        >>> pts = np.array([[50.0, 11, 1], [30, 40, 1], [80, 80, 1]])
        >>> sorted(zip(*(a.tolist() for a in band_candidates(lines, pts, np.array([30.0, 10, 1]), 2.0))))
        [(0, 0), (1, 1)]
    """
    u = epipole / np.linalg.norm(epipole)
    a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    # a line through the epipole and a point off it: the point's direction in the plane ⟂ epipole is
    # the line's + 90°; |distance| = |p| |sin(angle between them)| ‖line‖ / ‖line_xy‖
    phi = (np.arctan2(lines @ b, lines @ a) - np.pi / 2) % np.pi
    slack = max_error * np.linalg.norm(lines[:, :2], axis=1) / np.linalg.norm(lines, axis=1).clip(1e-300)
    psi = np.arctan2(points @ b, points @ a) % np.pi
    radius = np.hypot(points @ a, points @ b)
    edges = np.geomspace(max(radius.min(), 1e-12), max(radius.max(), 1e-12), EPIPOLE_BINS + 1)
    group = np.clip(np.searchsorted(edges, radius, "right") - 1, 0, EPIPOLE_BINS - 1)
    found = [_window(phi, slack / max(radius[sel].min(), 1e-300), sel[np.argsort(psi[sel])], psi)
             for sel in (np.nonzero(group == g)[0] for g in range(EPIPOLE_BINS)) if len(sel)]
    return np.concatenate([f[0] for f in found]), np.concatenate([f[1] for f in found])


def _window(phi: np.ndarray, sin_halfwidth: np.ndarray, order: np.ndarray,
            psi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(I, J) with psi[J] within asin(sin_halfwidth[I]) of phi[I] modulo π; ``order`` sorts psi."""
    s = psi[order]
    s3, o3 = np.concatenate([s - np.pi, s, s + np.pi]), np.tile(order, 3)
    half = np.arcsin(np.minimum(sin_halfwidth, 1.0))
    left = np.searchsorted(s3, phi - half, "left")
    right = np.minimum(np.searchsorted(s3, phi + half, "right"), left + len(s))
    count = right - left
    I = np.repeat(np.arange(len(phi), dtype=np.int32), count)
    start = np.repeat(left - (np.cumsum(count) - count), count)
    return I, o3[start + np.arange(count.sum())].astype(np.int32)


def _check_candidates(I: np.ndarray, J: np.ndarray, f1: Features, f2: Features, geo: dict,
                      max_error: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidates within ``max_error`` of both epipolar lines whose rays meet in front of both
    cameras, with their descriptor cosine similarity."""
    r = np.abs(np.einsum("ij,ij->i", f2.pixels[J], geo["lines2"][I]))
    keep = (r <= max_error * geo["n2"][I]) & (r <= max_error * geo["n1"][J])
    I, J = I[keep], J[keep]
    # depths along both rays of X = λ1 R r1 + t = λ2 r2, their signs by Binet–Cauchy
    c = np.einsum("ij,ij->i", f2.rays[J], geo["Rr1"][I])
    tRr1, tr2 = geo["tRr1"][I], geo["tr2"][J]
    keep = (c * tr2 - geo["q2"][J] * tRr1 > 0) & (geo["q1"][I] * tr2 - c * tRr1 > 0)
    I, J = I[keep], J[keep]
    dot = np.einsum("ij,ij->i", f1.desc[I].astype(np.int16), f2.desc[J].astype(np.int16), dtype=np.int32)
    return I, J, (dot / (f1.norms[I] * f2.norms[J])).astype(np.float32)


def mutual_ratio_matches(I: np.ndarray, J: np.ndarray, sim: np.ndarray, n1: int, n2: int, max_ratio: float,
                         max_distance: float) -> np.ndarray:
    """(M, 2) uint32 (i, j): each other's best candidate, each passing the ratio test and the maximum
    distance (angles between descriptors; no second candidate counts as orthogonal, as in pycolmap).

    Example (keypoint 0 has two close candidates: ambiguous; 1 ↔ 2 is clear):
        >>> I, J = np.array([0, 0, 1, 1]), np.array([0, 1, 2, 1])
        >>> mutual_ratio_matches(I, J, np.array([0.99, 0.989, 0.99, 0.5]), 2, 3, 0.8, 0.7).tolist()
        [[1, 2]]
    """
    best1, ok1 = _best_of_groups(I, sim, n1, max_ratio, max_distance)
    best2, ok2 = _best_of_groups(J, sim, n2, max_ratio, max_distance)
    rows = np.nonzero(ok1)[0]
    cand = best1[rows]
    cols = J[cand]
    mutual = ok2[cols] & (best2[cols] == cand)
    return np.stack([rows[mutual], cols[mutual]], 1).astype(np.uint32)


def _best_of_groups(group: np.ndarray, sim: np.ndarray, size: int, max_ratio: float,
                    max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Per group value: the candidate index of its best similarity (-1: none), and whether it passes."""
    order = np.argsort(group, kind="stable")
    g, s = group[order], sim[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]]) if len(g) else np.zeros(0, np.int64)
    best = np.maximum.reduceat(s, starts) if len(g) else np.zeros(0, s.dtype)
    at_best = np.flatnonzero(s == np.repeat(best, np.diff(np.r_[starts, len(g)])))
    first = at_best[np.searchsorted(at_best, starts)]  # the first best of each group
    rest = s.copy()
    rest[first] = 0.0  # no second candidate: orthogonal (similarity 0), as in pycolmap
    second = np.maximum.reduceat(rest, starts) if len(g) else best
    arg = np.full(size, -1, np.int64)
    arg[g[starts]] = order[first]
    d1 = np.full(size, np.inf)
    d2 = np.full(size, np.pi / 2)
    d1[g[starts]] = np.arccos(np.clip(best, 0.0, 1.0))
    d2[g[starts]] = np.arccos(np.clip(second, 0.0, 1.0))
    return arg, (d1 <= max_distance) & (d1 < max_ratio * d2)


def _features(xy: np.ndarray, K: np.ndarray, desc: np.ndarray) -> Features:
    """Features of points already on the z = 1 plane (examples and tests)."""
    rays = np.concatenate([xy[:, :2], np.ones((len(xy), 1))], 1)
    return Features(rays, rays @ K.T, desc, np.linalg.norm(desc.astype(np.float32), axis=1).clip(1e-6), K)
