"""Depth ranges, scene bounds and the geometric source score for weakly textured views."""

from __future__ import annotations

import numpy as np

from ..config import ViewsConfig
from ..log import logger
from .covisibility import g_theta


def widen_range(lo: float, hi: float, margin: float, stretch: float = 0.0) -> tuple[float, float]:
    """Widen [lo, hi] by the wider of ``margin`` × its length (at least 5 % of hi) and the relative
    ``stretch`` (lo·(1 − s), hi·(1 + s)) on each side; the near end stays ≥ lo/2.

    Example:
        >>> widen_range(2.0, 4.0, 0.25), widen_range(2.0, 4.0, 0.0, 0.25)
        ((1.5, 4.5), (1.5, 5.0))
    """
    length = max(hi - lo, 0.05 * hi)
    near = min(lo - margin * length, lo * (1.0 - stretch))
    return max(near, 0.5 * lo), max(hi + margin * length, hi * (1.0 + stretch))


def world_up(cam_from_world: np.ndarray, min_agreement: float = 0.8) -> np.ndarray | None:
    """The mean of the cameras' up directions (−y of each camera, in the world), or None when the
    photos do not agree on one (mean length below ``min_agreement``: rotated or looking-down sets).

    Example:
        >>> world_up(np.stack([np.c_[np.diag([1.0, -1, -1]), np.zeros(3)]] * 2)).tolist()
        [0.0, 1.0, 0.0]
    """
    ups = -cam_from_world[:, 1, :3]
    mean = ups.mean(0)
    norm = float(np.linalg.norm(mean))
    return mean / norm if norm >= min_agreement else None


def ground_plane(cam_from_world: np.ndarray, points: np.ndarray,
                 percentile: float = 1.0) -> np.ndarray | None:
    """(4,) the ground (n, h0): points X on it have n · X = h0, n the cameras' common up and h0 the
    ``percentile`` of the sparse points' heights; None without a common up or with < 10 points."""
    up = world_up(cam_from_world)
    if up is None or len(points) < 10:
        return None
    return np.r_[up, np.percentile(points @ up, percentile)]


def ground_depths(K: np.ndarray, cam_from_world: np.ndarray, plane: np.ndarray, u: np.ndarray,
                  v: np.ndarray) -> np.ndarray:
    """Depth (camera z) at which the rays of pixels (u, v) (any shape, K's pixel frame) meet the ground
    ``plane`` (4,), inf where a ray does not descend to it or the camera is not above it."""
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    up, h0 = plane[:3], plane[3]
    height = float((-R.T @ t) @ up) - h0
    Kinv = np.linalg.inv(K)
    rays = Kinv[:, 0, None] * u.ravel() + Kinv[:, 1, None] * v.ravel() + Kinv[:, 2, None]  # camera z = 1
    down = -(R @ up) @ rays  # per unit of depth, how fast each ray descends (world ray R^T r)
    with np.errstate(divide="ignore"):
        depth = np.where((down > 1e-9) & (height > 0), height / np.maximum(down, 1e-12), np.inf)
    return depth.reshape(u.shape)


def ground_near_depths(K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray, points: np.ndarray,
                       percentile: float = 1.0, grid: int = 16) -> np.ndarray:
    """(n,) nearest depth at which each view sees the ground, NaN where it sees none.

    The ground is the plane normal to the cameras' common up direction through the lowest sparse
    points (``percentile`` of their heights): outdoors it is where the gravel, the lawn or the road
    lie, seen at a grazing angle, where SfM finds no points. Rays on a ``grid`` × ``grid`` pixel grid
    are intersected with it; NaN when the cameras agree on no up direction or a camera is not above
    the plane. K (n, 3, 3), cam_from_world (n, 3, 4), sizes (n, 2), points (P, 3).
    """
    n = len(cam_from_world)
    near = np.full(n, np.nan)
    plane = ground_plane(cam_from_world, points, percentile)
    if plane is None:
        return near
    for i in range(n):
        u, v = np.meshgrid(np.linspace(0, sizes[i, 0] - 1, grid), np.linspace(0, sizes[i, 1] - 1, grid))
        hits = ground_depths(K[i], cam_from_world[i], plane, u, v)
        if np.isfinite(hits).any():
            near[i] = float(hits[np.isfinite(hits)].min())
    return near


def view_point_sets(obs_point: np.ndarray, obs_image: np.ndarray, n: int) -> list[np.ndarray]:
    """Point indices observed by each of the n views (a loop-free split of the incidence)."""
    order = np.argsort(obs_image, kind="stable")
    return np.split(obs_point[order], np.cumsum(np.bincount(obs_image, minlength=n))[:-1])


def depths_in_view(K: np.ndarray, cam_from_world: np.ndarray, size: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Camera-z of the world points x (Q, 3) that lie in front of the view and project inside it."""
    xc = x @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    z = xc[:, 2]
    front = z > 1e-12
    uv = (xc[front] @ K.T)[:, :2] / z[front, None]
    inside = (uv >= -0.5).all(axis=1) & (uv[:, 0] <= size[0] - 0.5) & (uv[:, 1] <= size[1] - 0.5)
    return z[front][inside]


def sparse_depth_ranges(K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray, points: np.ndarray,
                        obs_point: np.ndarray, obs_image: np.ndarray, sources: list | None,
                        conf: ViewsConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per view (n, 2) robust depth range (NaN when too few points) and the number of points used.

    The points are the view's own plus, with ``range_from_sources``, those of its ``sources[i]`` that
    project inside it: under weak texture a view's own points cluster on its few textured spots.
    K (n, 3, 3), cam_from_world (n, 3, 4), sizes (n, 2), points (P, 3), obs_* (M,).
    """
    n = len(cam_from_world)
    per_view = view_point_sets(obs_point, obs_image, n)
    ranges, counts = np.full((n, 2), np.nan), np.zeros(n, dtype=np.int64)
    for i in range(n):
        idx = per_view[i]
        if conf.range_from_sources and sources is not None and len(sources[i]):
            idx = np.unique(np.concatenate([idx, *(per_view[j] for j in sources[i])]))
        z = depths_in_view(K[i], cam_from_world[i], sizes[i], points[idx])
        counts[i] = len(z)
        if len(z) >= max(conf.min_points_for_range, 1):
            lo, hi = np.percentile(z, conf.depth_percentiles)
            ranges[i] = widen_range(float(lo), float(hi), conf.depth_margin, conf.depth_stretch)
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


