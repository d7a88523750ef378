"""The round trip of fusion: reference pixel → source → reference, in vectorised float32 numpy.

Intrinsics are PINHOLE matrices (no skew in the second row, last row 0 0 1), OpenCV pixel centres;
poses are 3x4 world→camera matrices. Points travel as (3, N) float32 arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    inside = inside_image(u, v, h, w)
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


def sample_colors(colors: np.ndarray, shape: tuple[int, int], u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 3) float32 of an (H·W, 3) image at pixels u, v (N,) inside it.

    Example:
        >>> img = np.array([[0, 0, 0], [10, 20, 30]], np.uint8)  # a 1x2 image
        >>> sample_colors(img, (1, 2), np.array([0.5]), np.array([0.0])).tolist()
        [[5.0, 10.0, 15.0]]
    """
    h, w = shape
    u = np.clip(u, 0, w - 1).astype(np.float32)
    v = np.clip(v, 0, h - 1).astype(np.float32)
    x0, y0 = np.minimum(u.astype(np.int64), max(w - 2, 0)), np.minimum(v.astype(np.int64), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    c = colors.astype(np.float32, copy=False)
    top = c[y0 * w + x0] * (1 - fx) + c[y0 * w + x1] * fx
    bottom = c[y1 * w + x0] * (1 - fx) + c[y1 * w + x1] * fx
    return top * (1 - fy) + bottom * fy


def inside_image(u: np.ndarray, v: np.ndarray, h: int, w: int) -> np.ndarray:
    """(N,) bool: pixel centres u, v inside [0, w−1] × [0, h−1] (NaN is outside)."""
    with np.errstate(invalid="ignore"):
        return (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)


def rigid(R: np.ndarray, t: np.ndarray, P: np.ndarray) -> np.ndarray:
    """R·P + t for points P (3, N) float32 → (3, N)."""
    Q = np.asarray(R, np.float32) @ P
    for k in range(3):
        Q[k] += np.float32(t[k])
    return Q


def project(P: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera points (3, N) → (u (N,), v (N,), 1/z (N,)); NaN for points not in front (z ≤ 1e-8)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.float32(1) / P[2]
    inv_z[~(P[2] > 1e-8)] = np.nan
    u = (np.float32(K[0, 0]) * P[0] + np.float32(K[0, 1]) * P[1]) * inv_z + np.float32(K[0, 2])
    v = np.float32(K[1, 1]) * P[1] * inv_z + np.float32(K[1, 2])
    return u, v, inv_z


def reference_points(depth: np.ndarray, K: np.ndarray, idx: np.ndarray) -> tuple:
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


@dataclass
class Source:
    """One source view as fusion sees it: its depth map (H, W), K at that size, the pose
    ``src_from_ref`` (R, t), its depth range (0, inf when unknown) and its index in the scene."""

    depth: np.ndarray
    K: np.ndarray
    pose: tuple
    depth_range: tuple[float, float] = (0.0, float("inf"))
    index: int = -1


@dataclass
class RoundTrip:
    """What one source says about N reference points (all (N,) arrays)."""

    good: np.ndarray
    """bool: the round trip lands within both thresholds."""
    depth: np.ndarray
    """float32: the reference depth the source gives back (0 where not good)."""
    reproj: np.ndarray
    """float32: round-trip reprojection error in pixels (inf where the source has no depth)."""
    rel_depth: np.ndarray
    """float32: |d' − d| / d (inf where the source has no depth)."""
    pixel: np.ndarray
    """int64: flat index of the nearest source pixel (−1 outside the source image)."""
    uv: np.ndarray
    """(2, N) float32: where the point lands in the source (NaN behind it)."""
    footprint: np.ndarray
    """float32: the point's depth in the source over the source's focal length (the size of a source
    pixel on a fronto-parallel surface there)."""
    sees: np.ndarray
    """bool: the point is in front of the source, inside its image and its depth range, and not
    hidden behind the source's own depth by more than the occlusion margin."""
    angle: np.ndarray | None = None
    """float32 degrees: the triangulation angle at the point between the rays to the reference and
    the source centres (a small angle makes agreement weak evidence)."""


def reproj_limit(max_reproj_error: float, K: np.ndarray, width: int, focal_scale: bool = True) -> float:
    """The round trip's pixel limit of a reference with intrinsics K at ``width`` px: ``max_reproj_error``
    is meant at a focal length of one image width (a 53° field of view); a longer focal length
    (telephoto: templeSR f ≈ 2.4 W, dinoSR 5.2 W) allows proportionally more pixels, so the limit is
    the same angle — one pixel there is a depth error of 0.08 % on dinoSR's 22° ring baseline, far
    below the 1 % the depth test allows. Never below ``max_reproj_error``.

    Example:
        >>> reproj_limit(1.0, np.array([[1280., 0, 320], [0, 1280, 240], [0, 0, 1]]), 640)
        2.0
        >>> reproj_limit(1.0, np.array([[500., 0, 320], [0, 500, 240], [0, 0, 1]]), 640)
        1.0
    """
    if not focal_scale:
        return float(max_reproj_error)
    return float(max_reproj_error * max(1.0, abs(float(K[0, 0])) / width))


def round_trip(P_ref: np.ndarray, u_ref: np.ndarray, v_ref: np.ndarray, K_ref: np.ndarray, src: Source,
               max_reproj_error: float, max_depth_error: float, occlusion_margin: float = 0.05) -> RoundTrip:
    """Reference → source → reference for N reference points P_ref (3, N) at pixels u_ref, v_ref (N,)."""
    R, t = src.pose
    h, w = src.depth.shape
    Q = rigid(R, t, P_ref)
    z_src = Q[2].copy()
    us, vs, inv_z = project(Q, src.K)
    ds, ok = sample_bilinear(src.depth, us, vs)
    inside = inside_image(us, vs, h, w)
    lo, hi = src.depth_range
    with np.errstate(invalid="ignore"):
        sees = inside & (z_src >= lo) & (z_src <= hi) & ~(ok & (ds < z_src * (1 - occlusion_margin)))
    pixel = np.where(inside, np.rint(np.nan_to_num(vs)).astype(np.int64) * w
                     + np.rint(np.nan_to_num(us)).astype(np.int64), -1)
    Q *= np.nan_to_num(ds * inv_z)  # the source pixel's ray at the sampled depth
    for k in range(3):
        Q[k] -= np.float32(t[k])
    B = np.ascontiguousarray(np.asarray(R, np.float32).T) @ Q  # back in the reference frame
    with np.errstate(invalid="ignore", divide="ignore"):
        ub, vb, _ = project(B, K_ref)
        reproj = np.sqrt((ub - u_ref) ** 2 + (vb - v_ref) ** 2)
        rel = np.abs(B[2] - P_ref[2]) / P_ref[2]
    reproj = np.where(ok, np.nan_to_num(reproj, nan=np.inf), np.inf).astype(np.float32)
    rel = np.where(ok, np.nan_to_num(rel, nan=np.inf), np.inf).astype(np.float32)
    good = (reproj < max_reproj_error) & (rel < max_depth_error)
    d_back = np.where(good, B[2], 0).astype(np.float32)
    footprint = z_src / np.float32(np.sqrt(abs(src.K[0, 0] * src.K[1, 1])))
    return RoundTrip(good, d_back, reproj, rel, pixel, np.stack([us, vs]), footprint, sees,
                     triangulation_angle(P_ref, R, t))


def triangulation_angle(P_ref: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,) float32 degrees: angle at the points P_ref (3, N) (reference frame) between the rays to
    the reference centre (the origin) and to the source centre, for the pose ``src_from_ref`` (R, t).

    Example:
        >>> a = triangulation_angle(np.array([[0.], [0], [1]]), np.eye(3), np.array([-1., 0, 0]))
        >>> round(float(a[0]), 1)
        45.0
    """
    c = (-np.asarray(R, np.float64).T @ np.asarray(t, np.float64)).astype(np.float32)
    a = -P_ref
    b = c[:, None] - P_ref
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (a * b).sum(0) / np.sqrt((a * a).sum(0) * (b * b).sum(0))
    return np.degrees(np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1, 1))).astype(np.float32)
