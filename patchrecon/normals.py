"""Back-projection and surface normals from a depth map (vectorised numpy).

Normals are in the *camera* frame (x right, y down, z forward), unit length and facing the camera
(n · X < 0), as COLMAP's normal maps; rotate them to the world with ``R.T @ n``. Pixels whose
neighbourhood has no valid depth or straddles a depth jump get the zero vector.
"""

from __future__ import annotations

import numpy as np


def pixel_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float32 rays K⁻¹·[u, v, 1] with OpenCV pixel centres (z = 1).

    Example:
        >>> pixel_rays(np.array([[2., 0, 1], [0, 2, 1], [0, 0, 1]]), 3, 3)[2, 2].tolist()
        [0.5, 0.5, 1.0]
    """
    Ki = np.linalg.inv(np.asarray(K, np.float64)).astype(np.float32)
    u = np.arange(width, dtype=np.float32)[None, :]
    v = np.arange(height, dtype=np.float32)[:, None]
    rays = np.empty((height, width, 3), np.float32)
    for k in range(3):
        rays[..., k] = Ki[k, 0] * u + Ki[k, 1] * v + Ki[k, 2]
    return rays


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (H, W, 3) float32 of a depth map (H, W) (camera z) with intrinsics K."""
    depth = np.asarray(depth, np.float32)
    return pixel_rays(K, *depth.shape) * depth[..., None]


def normals_from_depth(depth: np.ndarray, K: np.ndarray, step: int = 1,
                       max_rel_jump: float = 0.1) -> np.ndarray:
    """Unit normals (H, W, 3) float32, camera frame, facing the camera; 0 where undefined.

    Central differences of the back-projected points ``step`` pixels either side (one-sided at the
    image border). A pixel is undefined when it or a neighbour used has no depth, or when the second
    difference of inverse depth along an axis exceeds ``max_rel_jump`` × its inverse depth (an
    occlusion edge).

    Example:
        >>> K = np.array([[50., 0, 10], [0, 50, 10], [0, 0, 1]])
        >>> n = normals_from_depth(np.full((21, 21), 2.0), K)   # fronto-parallel plane
        >>> np.round(n[10, 10], 6).tolist()
        [0.0, 0.0, -1.0]
    """
    depth = np.asarray(depth, np.float32)
    s = max(int(step), 1)
    h, w = depth.shape
    P = np.pad(backproject(depth, K), ((s, s), (s, s), (0, 0)), mode="edge")
    dx = P[s:s + h, 2 * s:] - P[s:s + h, :w]  # toward +u (right)
    dy = P[2 * s:, s:s + w] - P[:h, s:s + w]  # toward +v (down)
    n = np.empty_like(dx)  # dy × dx: y down × x right = −z, toward the camera
    n[..., 0] = dy[..., 1] * dx[..., 2] - dy[..., 2] * dx[..., 1]
    n[..., 1] = dy[..., 2] * dx[..., 0] - dy[..., 0] * dx[..., 2]
    n[..., 2] = dy[..., 0] * dx[..., 1] - dy[..., 1] * dx[..., 0]
    norm = np.sqrt(np.sum(n * n, -1))
    centre = P[s:s + h, s:s + w]
    facing = np.sum(n * centre, -1)
    sign = np.where(facing > 0, np.float32(-1), np.float32(1))
    scale = np.where(norm > 0, sign / np.maximum(norm, 1e-30), 0).astype(np.float32)
    scale[~_defined(np.pad(depth, s, mode="edge"), depth, s, max_rel_jump)] = 0
    n *= scale[..., None]
    return n


def _defined(d: np.ndarray, depth: np.ndarray, s: int, max_rel_jump: float) -> np.ndarray:
    """(H, W) bool: the pixel and its 4 neighbours have depth and no jump across them.

    Inverse depth is affine in the pixel coordinates on a plane, so its second difference is ~0 on
    smooth surfaces (also at grazing angles) and large across an occlusion edge.
    """
    h, w = depth.shape
    inv = np.divide(1.0, d, out=np.zeros_like(d), where=d > 0)
    c = inv[s:s + h, s:s + w]
    r, l_ = inv[s:s + h, 2 * s:], inv[s:s + h, :w]
    dn, up = inv[2 * s:, s:s + w], inv[:h, s:s + w]
    ok = (c > 0) & (r > 0) & (l_ > 0) & (dn > 0) & (up > 0)
    limit = max_rel_jump * c
    return ok & (np.abs(r + l_ - 2 * c) <= limit) & (np.abs(dn + up - 2 * c) <= limit)
