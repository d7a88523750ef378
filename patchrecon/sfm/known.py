"""Inputs that skip pose estimation: known cameras (``--cameras``) and an existing model (``--sparse``).

Weakly textured scenes often break SfM while their cameras are known. With known cameras the photos
get denser features (``known_*`` config fields), the database cameras take the known intrinsics, only
the pairs whose frusta overlap are matched (``pairs.py``), each along its known epipolar lines (no
RANSAC: the geometry is given), and points are triangulated with every pose and intrinsic held fixed.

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
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pycolmap

from ..config import SfMConfig
from ..errors import PatchreconError
from ..io.colmap import (
    check_name_match,
    match_image_names,
    read_model,
    reconstruction_from_known,
    write_known_cameras_to_database,
    write_model,
)
from ..log import logger
from . import steps
from .pairs import frustum_pairs
from .photos import MIN_IMAGES, PhotoSet
from .progress import StageProgress
from .state import SfMPaths


def load_model_for_photos(path: Path, photos: PhotoSet,
                          what: str) -> tuple[pycolmap.Reconstruction, PhotoSet]:
    """Read the model at ``path``; rename its images to the photo names; keep the photos it poses.

    Returns the model and the subset of ``photos`` that has a registered image in it. Raises
    PatchreconError (listing a few names) when fewer than 3 photos match.
    """
    rec = read_model(path)
    posed = [im for im in rec.images.values() if im.has_pose]
    model_names = [im.name for im in posed]
    mapping = match_image_names(model_names, photos.names)
    check_name_match(mapping, model_names, photos.names, f"{what} {path}", MIN_IMAGES)
    for im in posed:
        if im.name in mapping:
            im.name = mapping[im.name]
    _warn_unmatched(mapping, model_names, photos.names, what)
    kept = [n for n in photos.names if n in set(mapping.values())]
    subset = replace(photos, names=kept, sizes={n: photos.sizes[n] for n in kept})
    return rec, subset


def _warn_unmatched(mapping: dict[str, str], model_names: list[str], photo_names: list[str],
                    what: str) -> None:
    no_photo = [m for m in model_names if m not in mapping]
    no_camera = sorted(set(photo_names) - set(mapping.values()))
    if no_photo:
        logger.warning(f"{len(no_photo)} image(s) of the {what} have no photo: {', '.join(no_photo[:5])}")
    if no_camera:
        logger.warning(f"{len(no_camera)} photo(s) have no camera in the {what} and are left out: "
                       f"{', '.join(no_camera[:5])}")


def fit_cameras_to_photos(rec: pycolmap.Reconstruction, photos: PhotoSet) -> None:
    """Rescale known cameras to the photo sizes (same aspect ratio); a different shape is an error."""
    for im in rec.images.values():
        if im.name not in photos.sizes:
            continue
        cam = rec.cameras[im.camera_id]
        w, h = photos.sizes[im.name]
        if (cam.width, cam.height) == (w, h):
            continue
        if abs(cam.width / cam.height - w / h) > 1.0 / min(h, cam.height):
            raise PatchreconError(f"the known camera of {im.name} is {cam.width}x{cam.height} but the photo "
                                  f"is {w}x{h}: the cameras do not belong to these photos")
        logger.debug(f"known camera {im.camera_id} rescaled {cam.width}x{cam.height} → {w}x{h}")
        cam.rescale(w, h)


def triangulate_known(known: pycolmap.Reconstruction, photos: PhotoSet, paths: SfMPaths, conf: SfMConfig,
                      progress: StageProgress) -> tuple[pycolmap.Reconstruction, str]:
    """Denser features, matching, triangulation with the known poses fixed; (saved model, matcher)."""
    fit_cameras_to_photos(known, photos)
    # one camera per photo: the known model may hold a different camera per image
    steps.extract(paths.database, photos, replace(conf, single_camera=False), progress, known=True)
    name_map = {n: n for n in photos.names}  # the model images carry the photo names by now
    write_known_cameras_to_database(paths.database, known, name_map)
    rec = reconstruction_from_known(paths.database, known, name_map)
    if rec.num_images() < MIN_IMAGES:
        raise PatchreconError(f"only {rec.num_images()} photo(s) got features and a known camera")
    matcher = match_known(rec, paths.database, conf, progress)
    rec = steps.triangulate(rec, paths.database, photos, paths.models, conf, progress)
    if rec.num_points3D() == 0:
        raise PatchreconError("no point could be triangulated with the known cameras: "
                              "do they belong to these photos (same poses, world→camera)?")
    write_model(rec, paths.model)
    return rec, matcher


# -- matching with known poses ----------------------------------------------------------------------
def match_known(rec: pycolmap.Reconstruction, db: Path, conf: SfMConfig, progress: StageProgress) -> str:
    """Match the pairs of ``conf.known_pair_selection`` by ``conf.known_matching``; returns the matcher
    used ('frustum+epipolar', 'exhaustive+pycolmap', ...). 'matcher' + 'pycolmap' is the old path."""
    if conf.known_pair_selection == "matcher" and conf.known_matching == "pycolmap":
        return steps.match(db, conf, progress, guided=conf.known_guided_matching) + "+pycolmap"
    pairs, source = known_pairs(rec, db, conf)
    label = f"{source}+{conf.known_matching}"
    logger.debug(f"known cameras: {len(pairs)} pairs to match ({label})")
    if conf.known_matching == "pycolmap":
        names = [(rec.images[a].name, rec.images[b].name) for a, b in pairs]
        steps.match_pairs(db, names, conf, progress, guided=conf.known_guided_matching, label=label)
    else:
        match_epipolar(rec, db, pairs, conf, progress, label)
    return label


def known_pairs(rec: pycolmap.Reconstruction, db: Path, conf: SfMConfig) -> tuple[list[tuple[int, int]], str]:
    """Image-id pairs to match and where they come from ('frustum' or the pycolmap matcher's name)."""
    if conf.known_pair_selection != "frustum":
        return steps.matcher_pairs(db, conf)
    ids = sorted(rec.images)
    cams = [rec.cameras[rec.images[i].camera_id] for i in ids]
    K = np.stack([c.calibration_matrix() for c in cams])
    poses = np.stack([rec.images[i].cam_from_world().matrix() for i in ids])
    sizes = np.array([(c.width, c.height) for c in cams], dtype=np.float64)
    pairs = frustum_pairs(K, poses, sizes, conf.known_max_pair_angle, conf.known_min_overlap,
                          conf.known_max_pairs_per_image)
    alone = sorted(set(range(len(ids))) - set(pairs.ravel().tolist()))
    if alone:
        logger.warning(f"{len(alone)} photo(s) share no frustum with another one and get no points: "
                       f"{', '.join(rec.images[ids[k]].name for k in alone[:5])}")
    return [(ids[a], ids[b]) for a, b in pairs], "frustum"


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
