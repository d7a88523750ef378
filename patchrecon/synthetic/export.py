"""Ground-truth exports of a synthetic scene: the visible-surface point cloud, per-view visibility and
the COLMAP text model (PINHOLE cameras, world→camera poses, GT sparse points with tracks).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.ndimage import minimum_filter
from scipy.spatial.transform import Rotation

from ..scene import opencv_to_colmap_K
from ..workspace import write_text_atomic

VISIBILITY_TOLERANCE = 0.005
"""A point is visible in a view if its camera z is within this share of the depth map there."""


def dedupe(points: np.ndarray, spacing: float) -> np.ndarray:
    """Indices (sorted) of the first point in every occupied voxel of size ``spacing``.

    Example:
        >>> dedupe(np.array([[0.1, 0, 0], [0.2, 0, 0], [1.5, 0, 0]]), 1.0).tolist()
        [0, 2]
    """
    lo = points.min(axis=0)
    flat = np.zeros(len(points), dtype=np.int64)
    for c in range(3):  # one coordinate at a time keeps the temporaries small
        key = np.floor((points[:, c] - lo[c]) / spacing).astype(np.int64)
        flat = flat * (int(key.max()) + 1) + key
    _, first = np.unique(flat, return_index=True)
    return np.sort(first)


def project(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) → pixel coordinates (N, 2) (OpenCV centres) and camera z (N,)."""
    E = cam_from_world.astype(points.dtype)
    K = K.astype(points.dtype)
    x, y, w = points[:, 0], points[:, 1], points[:, 2]
    cam = [E[r, 0] * x + E[r, 1] * y + E[r, 2] * w + E[r, 3] for r in range(3)]
    z = cam[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn, yn = cam[0] / z, cam[1] / z
    uv = np.stack([K[0, 0] * xn + K[0, 1] * yn + K[0, 2], K[1, 1] * yn + K[1, 2]], axis=1)
    return uv, z


def visible_in(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, depth: np.ndarray,
               tolerance: float = VISIBILITY_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """Which points (N, 3) a view sees, by a depth test against its GT depth map (H, W).

    Returns (visible (N,) bool, uv (N, 2)). The test takes the nearest pixel.
    """
    h, w = depth.shape
    uv, z = project(points, K, cam_from_world)
    col, row = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    vis = np.zeros(len(points), dtype=bool)
    idx = np.flatnonzero(inside)
    d = depth[row[idx].astype(np.int64), col[idx].astype(np.int64)]
    vis[idx] = (d > 0) & (np.abs(z[idx] - d) <= tolerance * z[idx])
    return vis, uv


def free_space_violations(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                          depth: np.ndarray, tolerance: float = VISIBILITY_TOLERANCE) -> np.ndarray:
    """(N,) bool: the point projects into the view *in front of* every surface of a 3x3 pixel
    neighbourhood, i.e. the view's depth map says that space is empty. For consistent GT: all False."""
    h, w = depth.shape
    near = minimum_filter(np.where(depth > 0, depth, np.inf), size=3, mode="nearest")
    uv, z = project(points, K, cam_from_world)
    col, row = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.zeros(len(points), dtype=bool)
    idx = np.flatnonzero(inside)
    d = near[row[idx].astype(np.int64), col[idx].astype(np.int64)]
    out[idx] = z[idx] < d * (1.0 - tolerance)
    return out


def _fmt(x: float) -> str:
    return f"{x:.17g}"


def write_colmap_text(folder: Path, names: list[str], K: np.ndarray, width: int, height: int,
                      poses: list[np.ndarray], points: np.ndarray, colors: np.ndarray,
                      observations: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """COLMAP text model: one PINHOLE camera (COLMAP pixel convention), one image per pose and the
    sparse points. ``observations[i]`` = (point indices (M,), pixel uv (M, 2) OpenCV) for image i."""
    Kc = opencv_to_colmap_K(K)
    params = " ".join(_fmt(v) for v in (Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]))
    write_text_atomic(folder / "cameras.txt", "# Camera list with one line of data per camera:\n"
                      "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
                      f"1 PINHOLE {width} {height} {params}\n")
    tracks: list[list[str]] = [[] for _ in range(len(points))]
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(names)}"]
    for i, (name, E, (pidx, uv)) in enumerate(zip(names, poses, observations, strict=True)):
        q = Rotation.from_matrix(E[:, :3]).as_quat(scalar_first=True)
        q = -q if q[0] < 0 else q
        lines.append(f"{i + 1} " + " ".join(_fmt(v) for v in (*q, *E[:, 3])) + f" 1 {name}")
        obs = zip(uv, pidx, strict=True)
        lines.append(" ".join(f"{_fmt(u + 0.5)} {_fmt(v + 0.5)} {p + 1}" for (u, v), p in obs))
        for k, p in enumerate(pidx):
            tracks[p].append(f"{i + 1} {k}")
    write_text_atomic(folder / "images.txt", "\n".join(lines) + "\n")
    pts = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
           f"# Number of points: {len(points)}"]
    for p, (xyz, rgb) in enumerate(zip(points, colors, strict=True)):
        pts.append(f"{p + 1} " + " ".join(_fmt(v) for v in xyz) + " " + " ".join(str(int(c)) for c in rgb)
                   + " 0 " + " ".join(tracks[p]))
    write_text_atomic(folder / "points3D.txt", "\n".join(pts) + "\n")


def sparse_observations(vis: np.ndarray, uvs: list[np.ndarray], chosen: np.ndarray) -> list[tuple]:
    """Per view: (indices into ``chosen``, their pixel uv) of the chosen points it sees.

    vis (N, V) bool over all points; uvs[v] (len(chosen), 2) pixel coordinates of the chosen points."""
    out = []
    for v in range(vis.shape[1]):
        k = np.flatnonzero(vis[chosen, v])
        out.append((k, uvs[v][k]))
    return out
