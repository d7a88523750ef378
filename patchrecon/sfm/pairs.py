"""Which photo pairs to match when the cameras are known: the pairs whose view frusta overlap.

With known poses nothing has to be discovered by matching every pair: two photos can share points
only where their frusta overlap and where they look at the scene from similar directions. Each
camera's frustum is sampled on a grid of pixels at a few depths around the scene depth (the distance
along its optical axis to the point the optical axes converge on); the share of those samples another
camera sees (in front of it, inside its image) measures the shared depth volume. Pairs are kept
when their optical axes are at most ``max_angle`` apart and the mean of their two shares is at least
``min_overlap``; each image then keeps its ``max_per_image`` best pairs (a pair stays when either
of its images keeps it). The cost is N² × 245 projections, one matrix product per block of
cameras (``BLOCK_BYTES``).

Shapes: ``K`` (N, 3, 3) pinhole intrinsics, ``cam_from_world`` (N, 3, 4) world→camera [R|t],
``sizes`` (N, 2) width and height in pixels; pixel coordinates from the image's top-left corner, as
COLMAP's (half a pixel either way changes nothing here). Everything is numpy, no pycolmap.
"""

from __future__ import annotations

import numpy as np

GRID = 7
"""Frustum samples per image side (GRID × GRID pixels, at cell centres)."""
DEPTH_FACTORS = (0.5, 0.75, 1.0, 1.5, 2.0)
"""Sample depths as multiples of each camera's scene depth (the scene is assumed within ×0.5–×2)."""
MIN_AXIS_SPREAD = 1e-3
"""Smallest eigenvalue of the mean (I − a aᵀ) of the optical axes a for which their convergence point
is trusted; below it (near-parallel axes) the scene depth falls back to the camera spread."""
BLOCK_BYTES = 64 << 20
"""Memory for one block of projections (cameras × cameras × samples) in ``shared_share``."""


def centres_and_axes(cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres (N, 3) and unit optical axes (N, 3), in world coordinates, of poses (N, 3, 4).

    Example:
        >>> E = np.array([[[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 5]]])  # 5 units behind the origin
        >>> [(a.round(3) + 0.0).tolist() for a in centres_and_axes(E)]
        [[[0.0, 0.0, -5.0]], [[0.0, 0.0, 1.0]]]
    """
    R, t = cam_from_world[:, :, :3], cam_from_world[:, :, 3]
    return -np.einsum("nji,nj->ni", R, t), R[:, 2, :]


def axis_angles(cam_from_world: np.ndarray) -> np.ndarray:
    """(N, N) angles in degrees between the optical axes of the cameras.

    Example:
        >>> E = ring_cameras(4)
        >>> axis_angles(E).round(1)[0].tolist()
        [0.0, 90.0, 180.0, 90.0]
    """
    _, axes = centres_and_axes(cam_from_world)
    return np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))


def scene_depths(cam_from_world: np.ndarray) -> np.ndarray:
    """(N,) distance along each optical axis to the scene: the least-squares point nearest to all axes.

    Cameras whose axes do not converge (near-parallel, or the point is behind them) get the median of
    the others' depths, or the spread of the camera centres when no depth is usable.

    Example:
        >>> scene_depths(ring_cameras(6, radius=3.0)).round(6).tolist()
        [3.0, 3.0, 3.0, 3.0, 3.0, 3.0]
    """
    centres, axes = centres_and_axes(cam_from_world)
    proj = np.eye(3) - axes[:, :, None] * axes[:, None, :]  # (N, 3, 3) projections off each axis
    A, b = proj.mean(0), np.einsum("nij,nj->i", proj, centres) / len(centres)
    depths = np.full(len(centres), np.nan)
    if np.linalg.eigvalsh(A)[0] >= MIN_AXIS_SPREAD:
        depths = np.einsum("ni,ni->n", np.linalg.solve(A, b) - centres, axes)
    good = depths > 0
    if good.any():
        return np.where(good, depths, np.median(depths[good]))
    spread = np.linalg.norm(centres - centres.mean(0), axis=1).mean()
    return np.full(len(centres), spread if spread > 0 else 1.0)


def frustum_samples(K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray,
                    depths: np.ndarray) -> np.ndarray:
    """(N, S, 3) world points filling each camera's frustum: GRID² pixels × DEPTH_FACTORS depths.

    Example:
        >>> K = np.array([[[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]])
        >>> E = np.array([[[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]])
        >>> X = frustum_samples(K, E, np.array([[100, 100]]), np.array([2.0]))
        >>> X.shape, float(X[0, :, 2].min()), float(X[0, :, 2].max())
        ((1, 245, 3), 1.0, 4.0)
    """
    cells = (np.arange(GRID) + 0.5) / GRID
    u, v = np.meshgrid(cells, cells)
    pix = np.stack([u.ravel(), v.ravel()], 1)[None] * sizes[:, None, :]  # (N, G², 2)
    rays = np.einsum("nij,nsj->nsi", np.linalg.inv(K), np.concatenate([pix, np.ones_like(pix[..., :1])], 2))
    z = depths[:, None] * np.asarray(DEPTH_FACTORS)[None]  # (N, D)
    cam_pts = (rays[:, None] * z[:, :, None, None]).reshape(len(K), -1, 3)  # rays have z = 1
    R, t = cam_from_world[:, :, :3], cam_from_world[:, :, 3]
    return np.einsum("nji,nsj->nsi", R, cam_pts - t[:, None])


def shared_share(K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray,
                 samples: np.ndarray) -> np.ndarray:
    """(N, N) share of camera i's frustum samples (N, S, 3) that camera j sees (in front, in its image).

    Example:
        >>> E = ring_cameras(4)
        >>> K = np.tile(np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]), (4, 1, 1))
        >>> sizes = np.full((4, 2), 100)
        >>> share = shared_share(K, E, sizes, frustum_samples(K, E, sizes, scene_depths(E)))
        >>> share.round(2)[0].tolist()  # the opposite camera sees the frustum too: hence the angle test
        [1.0, 0.59, 0.64, 0.58]
    """
    n, s = samples.shape[:2]
    P = np.einsum("nij,njk->nik", K, cam_from_world).reshape(3 * n, 4)  # projection matrices, stacked
    w, h = sizes[None, None, :, 0], sizes[None, None, :, 1]
    share = np.empty((n, n))
    block = max(1, BLOCK_BYTES // (n * s * 3 * 8 * 3))
    for i0 in range(0, n, block):
        X = samples[i0:i0 + block]  # (B, S, 3)
        pix = (np.concatenate([X, np.ones_like(X[..., :1])], 2) @ P.T).reshape(len(X), s, n, 3)
        x, y, z = pix[..., 0], pix[..., 1], pix[..., 2]  # z: depth in camera j (K's last row is 0 0 1)
        inside = (z > 0) & (x >= 0) & (x <= w * z) & (y >= 0) & (y <= h * z)
        share[i0:i0 + block] = inside.mean(1)
    return share


def select_pairs(score: np.ndarray, angles: np.ndarray, max_angle: float, min_overlap: float,
                 max_per_image: int) -> np.ndarray:
    """(P, 2) image indices i < j: pairs within ``max_angle`` degrees and ``min_overlap`` score, each
    image's ``max_per_image`` best by score (0: no limit); a pair stays when either image keeps it.

    Example:
        >>> score = np.array([[1, .9, .5, .1], [.9, 1, .8, .4], [.5, .8, 1, .7], [.1, .4, .7, 1]])
        >>> select_pairs(score, np.zeros((4, 4)), 90.0, 0.2, 1).tolist()
        [[0, 1], [1, 2], [2, 3]]
    """
    n = len(score)
    ok = (angles <= max_angle) & (score >= min_overlap) & ~np.eye(n, dtype=bool)
    ranked = np.where(ok, score, -np.inf)
    keep = ok.copy()
    if 0 < max_per_image < n - 1:
        order = np.argsort(-ranked, axis=1, kind="stable")[:, :max_per_image]
        keep = np.zeros_like(ok)
        np.put_along_axis(keep, order, True, axis=1)
        keep &= ok
    keep |= keep.T
    i, j = np.nonzero(np.triu(keep, 1))
    return np.stack([i, j], 1)


def frustum_pairs(K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray, max_angle: float = 75.0,
                  min_overlap: float = 0.1, max_per_image: int = 20) -> np.ndarray:
    """(P, 2) pairs i < j of cameras whose frusta overlap (module docstring); the score of a pair is
    the mean of the two shares of each frustum the other camera sees.

    Example (8 cameras on a ring looking at its centre: neighbours up to 90° apart, never opposite):
        >>> E = ring_cameras(8)
        >>> K = np.tile(np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]), (8, 1, 1))
        >>> sizes = np.full((8, 2), 100)
        >>> frustum_pairs(K, E, sizes, max_angle=100, max_per_image=4)[:4].tolist()
        [[0, 1], [0, 2], [0, 6], [0, 7]]
    """
    samples = frustum_samples(K, cam_from_world, sizes, scene_depths(cam_from_world))
    share = shared_share(K, cam_from_world, sizes, samples)
    return select_pairs((share + share.T) / 2, axis_angles(cam_from_world), max_angle, min_overlap,
                        max_per_image)


def ring_cameras(n: int, radius: float = 1.0) -> np.ndarray:
    """(n, 3, 4) world→camera poses on a horizontal ring of ``radius`` looking at its centre (for the
    examples and tests): camera k at azimuth 360° k / n, world z up.

    Example:
        >>> (centres_and_axes(ring_cameras(4))[0].round(6) + 0.0)[1].tolist()
        [0.0, 1.0, 0.0]
    """
    from ..synthetic.cameras import look_at

    a = 2 * np.pi * np.arange(n) / n
    centres = radius * np.stack([np.cos(a), np.sin(a), np.zeros(n)], 1)
    return np.stack([look_at(c, np.zeros(3)) for c in centres])
