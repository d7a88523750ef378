"""Back-projection and surface normals from a depth map (vectorised numpy + OpenCV).

Normals are in the *camera* frame (x right, y down, z forward), unit length and facing the camera
(n · X < 0), as COLMAP's normal maps; rotate them to the world with ``R.T @ n``. Pixels without
depth, or without any usable tangent in their neighbourhood, get the zero vector.
"""

from __future__ import annotations

import cv2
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


def normals_from_depth(depth: np.ndarray, K: np.ndarray, step: int = 1, smooth: float = 0.0,
                       max_rel_jump: float = 0.1) -> np.ndarray:
    """Unit normals (H, W, 3) float32, camera frame, facing the camera; 0 where undefined.

    Tangents are central differences of the back-projected points ``step`` pixels either side
    (one-sided at the image border); a tangent is dropped where an end has no depth or where the
    second difference of inverse depth exceeds ``max_rel_jump`` × the centre's (an occlusion edge:
    inverse depth is affine in the pixels on a plane). The normal is the cross product of the two
    tangents, each Gaussian-averaged over σ = ``smooth`` pixels first when ``smooth`` > 0. Averaging
    tangents (not depths) stays exact on planes at any slant and never mixes across dropped edges,
    and it is needed on real depth maps: with 0.3 % depth noise at 1600x1200, raw differences
    (step 2) give a ~40° median error, step = smooth = 4 about 2°.

    Example:
        >>> K = np.array([[50., 0, 10], [0, 50, 10], [0, 0, 1]])
        >>> n = normals_from_depth(np.full((21, 21), 2.0), K, step=2, smooth=2)  # fronto-parallel
        >>> np.round(n[10, 10], 6).tolist()
        [0.0, 0.0, -1.0]
    """
    depth = np.asarray(depth, np.float32)
    s = max(int(step), 1)
    P = backproject(depth, K)
    du, dv = _tangents(P, depth, s, max_rel_jump)
    if smooth > 0:
        du = cv2.GaussianBlur(du, (0, 0), float(smooth))
        dv = cv2.GaussianBlur(dv, (0, 0), float(smooth))
    n = np.empty_like(du)  # dv × du: y down × x right = −z, toward the camera
    n[..., 0] = dv[..., 1] * du[..., 2] - dv[..., 2] * du[..., 1]
    n[..., 1] = dv[..., 2] * du[..., 0] - dv[..., 0] * du[..., 2]
    n[..., 2] = dv[..., 0] * du[..., 1] - dv[..., 1] * du[..., 0]
    norm = np.sqrt(np.sum(n * n, -1))
    sign = np.where(np.sum(n * P, -1) > 0, np.float32(-1), np.float32(1))
    scale = np.where((norm > 1e-20) & (depth > 0), sign / np.maximum(norm, 1e-30), 0)
    return n * scale[..., None].astype(np.float32)


def _tangents(P: np.ndarray, depth: np.ndarray, s: int, max_rel_jump: float) -> tuple:
    """Central-difference tangents (H, W, 3) along u and v, zero where dropped (see above)."""
    h, w = depth.shape
    Pp = np.pad(P, ((s, s), (s, s), (0, 0)), mode="edge")
    inv = np.divide(1.0, depth, out=np.zeros_like(depth), where=depth > 0)
    ip = np.pad(inv, s, mode="edge")
    limit = max_rel_jump * inv
    centre = (slice(s, s + h), slice(s, s + w))
    out = []
    for fwd, bwd in (((centre[0], slice(2 * s, None)), (centre[0], slice(0, w))),
                     ((slice(2 * s, None), centre[1]), (slice(0, h), centre[1]))):
        ok = (inv > 0) & (ip[fwd] > 0) & (ip[bwd] > 0) & (np.abs(ip[fwd] + ip[bwd] - 2 * inv) <= limit)
        out.append((Pp[fwd] - Pp[bwd]) * ok[..., None])
    return out[0], out[1]
