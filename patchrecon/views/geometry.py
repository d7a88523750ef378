"""Depth ranges, scene bounds and the geometric source score for weakly textured views."""

from __future__ import annotations

import numpy as np

from ..config import ViewsConfig
from ..log import logger
from .covisibility import g_theta


def point_depths(cam_from_world: np.ndarray, points: np.ndarray, obs_point: np.ndarray,
                 obs_image: np.ndarray) -> np.ndarray:
    """(M,) camera-z of each observed point in its observing view; cam_from_world (N, 3, 4)."""
    rz = cam_from_world[obs_image, 2, :3]
    return np.einsum("ij,ij->i", rz, points[obs_point]) + cam_from_world[obs_image, 2, 3]


def widen_range(lo: float, hi: float, margin: float) -> tuple[float, float]:
    """Widen [lo, hi] by ``margin`` of its length (at least 5 % of hi) each side; the near end stays ≥ lo/2.

    Example:
        >>> widen_range(2.0, 4.0, 0.25)
        (1.5, 4.5)
    """
    length = max(hi - lo, 0.05 * hi)
    return max(lo - margin * length, 0.5 * lo), hi + margin * length


def sparse_depth_ranges(z: np.ndarray, obs_image: np.ndarray, n: int,
                        conf: ViewsConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per view (n, 2) robust depth range from its own points (NaN when too few) and the point counts."""
    keep = z > 0
    z, img = z[keep], obs_image[keep]
    order = np.argsort(img, kind="stable")
    counts = np.bincount(img, minlength=n)
    groups = np.split(z[order], np.cumsum(counts)[:-1])
    ranges = np.full((n, 2), np.nan)
    for i, zi in enumerate(groups):
        if len(zi) >= max(conf.min_points_for_range, 1):
            lo, hi = np.percentile(zi, conf.depth_percentiles)
            ranges[i] = widen_range(float(lo), float(hi), conf.depth_margin)
    return ranges, counts


def axes_centre(centers: np.ndarray, axes: np.ndarray, min_front: float = 0.8) -> np.ndarray | None:
    """Least-squares point nearest to all optical axes, or None when ill-posed (near-parallel axes) or
    behind the cameras. centers, axes (N, 3).

    Example:
        >>> c = np.array([[2.0, 0, 0], [0, 2.0, 0]]); d = -c / 2
        >>> axes_centre(c, d).round(6).tolist()
        [0.0, 0.0, 0.0]
    """
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    proj = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    A, b = proj.sum(0), np.einsum("nij,nj->i", proj, centers)
    w = np.linalg.eigvalsh(A)
    if len(centers) < 2 or w[0] < 1e-3 * w[-1]:
        return None
    x = np.linalg.solve(A, b)
    if np.mean(np.einsum("ij,ij->i", x - centers, axes) > 0) < min_front:
        return None
    return x


def point_bounds(points: np.ndarray, conf: ViewsConfig) -> np.ndarray | None:
    """(2, 3) robust box of the sparse points (per-axis percentiles, widened), or None when too few."""
    if len(points) < max(conf.min_points_for_range, 1):
        return None
    lo, hi = np.percentile(points, conf.depth_percentiles, axis=0)
    pad = conf.depth_margin * (hi - lo)
    return np.stack([lo - pad, hi + pad])


def camera_bounds(centers: np.ndarray, axes: np.ndarray, tan_half_fov: np.ndarray) -> np.ndarray:
    """(2, 3) box from the cameras alone: a cube at the axes' meeting point that fills a view."""
    c = axes_centre(centers, axes)
    if c is None:
        spread = np.linalg.norm(centers - centers.mean(0), axis=1).max() if len(centers) > 1 else 1.0
        c = centers.mean(0) + axes.mean(0) / np.linalg.norm(axes.mean(0)) * 5.0 * max(spread, 1e-6)
        logger.warning("views: no sparse points and near-parallel cameras: the scene depth is a guess "
                       "(5x the camera spread); depth ranges may be poor")
    half = np.median(np.linalg.norm(centers - c, axis=1) * tan_half_fov)
    return np.stack([c - half, c + half])


def bounds_depth_range(cam_from_world: np.ndarray, bounds: np.ndarray) -> tuple[float, float]:
    """Camera-z range of the 8 corners of ``bounds`` (2, 3); the near end stays above 1 % of the far end."""
    corners = np.array(np.meshgrid(*bounds.T)).reshape(3, -1).T
    z = corners @ cam_from_world[2, :3] + cam_from_world[2, 3]
    hi = float(z.max())
    if hi <= 0:
        hi = 2.0 * float(np.linalg.norm(bounds.mean(0) + cam_from_world[:, :3].T @ cam_from_world[:, 3]))
        logger.warning("views: the scene box is behind a camera; its depth range is a guess")
    return max(float(z.min()), 0.01 * hi), hi


def frustum_samples(K: np.ndarray, width: int, height: int, cam_from_world: np.ndarray,
                    depth_range: tuple[float, float], grid: int = 8, depths: int = 5) -> np.ndarray:
    """(S, 3) world points on a pixel grid of the image at ``depths`` depths across the range."""
    us, vs = np.meshgrid(np.linspace(0, width - 1, grid), np.linspace(0, height - 1, grid))
    pix = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)], axis=1)
    rays = pix @ np.linalg.inv(K).T
    d = np.linspace(depth_range[0], depth_range[1], depths)
    x_cam = (rays[None] * d[:, None, None]).reshape(-1, 3)
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    return (x_cam - t) @ R


def visible_share(x: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(N,) share of the world points x (S, 3) in front of and inside each view; K (N, 3, 3),
    cam_from_world (N, 3, 4), sizes (N, 2) as (width, height)."""
    xc = np.einsum("nij,sj->nsi", cam_from_world[:, :, :3], x) + cam_from_world[:, None, :, 3]
    uvw = np.einsum("nij,nsj->nsi", K, xc)
    z = uvw[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = uvw[..., 0] / z, uvw[..., 1] / z
    w, h = sizes[:, 0:1] - 1, sizes[:, 1:2] - 1
    inside = (z > 1e-9) & (u >= 0) & (u <= w) & (v >= 0) & (v <= h)
    return inside.mean(axis=1)


def geometric_scores(i: int, K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray,
                     ranges: np.ndarray, conf: ViewsConfig) -> np.ndarray:
    """(N,) fallback score of every view as a source of view i: frustum overlap × G(camera angle)."""
    x = frustum_samples(K[i], int(sizes[i, 0]), int(sizes[i, 1]), cam_from_world[i], tuple(ranges[i]))
    overlap = visible_share(x, K, cam_from_world, sizes)
    centers = -np.einsum("nji,nj->ni", cam_from_world[:, :, :3], cam_from_world[:, :, 3])
    mid = centers[i] + cam_from_world[i, 2, :3] * ranges[i].mean()
    r = centers - mid
    r /= np.linalg.norm(r, axis=1, keepdims=True).clip(1e-12)
    theta = np.degrees(np.arccos((r @ r[i]).clip(-1.0, 1.0)))
    score = overlap * g_theta(theta, conf.theta0, conf.sigma1, conf.sigma2)
    score[i] = 0.0
    return score


def geometric_sources(i: int, score: np.ndarray, centers: np.ndarray, conf: ViewsConfig) -> np.ndarray:
    """Top sources by fallback score (ties: nearer camera); filled to ``min_sources`` even at score 0."""
    n = len(score)
    dist = np.linalg.norm(centers - centers[i], axis=1)
    order = np.lexsort((dist, -score))
    order = order[order != i]
    positive = order[score[order] > 0][: conf.num_sources]
    need = min(conf.min_sources, n - 1, conf.num_sources)
    return positive if len(positive) >= need else order[:need]


