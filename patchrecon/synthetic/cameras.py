"""Camera layouts (registry ``LAYOUTS``) and per-view lights of the synthetic scenes.

World: millimetres, z up. Cameras: OpenCV convention (x right, y down, z forward), ``cam_from_world``
3x4 world→camera, intrinsics with the top-left pixel centre at (0, 0).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

FOCAL_FACTOR = 0.9
"""Focal length in pixels = FOCAL_FACTOR × image width (≈ 58° horizontal field of view)."""


def intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) pinhole K, principal point at the image centre (OpenCV pixel centres).

    Example:
        >>> intrinsics(640, 480)[:2, 2].tolist()
        [319.5, 239.5]
    """
    f = FOCAL_FACTOR * width
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """(3, 4) world→camera [R|t] of a camera at ``center`` looking at ``target`` with world ``up`` up.

    Example:
        >>> E = look_at(np.array([0.0, -1000.0, 0.0]), np.zeros(3))
        >>> (E[:, :3] @ np.zeros(3) + E[:, 3]).round(6).tolist()  # the target is 1000 mm ahead
        [0.0, 0.0, 1000.0]
    """
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ center)[:, None]], axis=1)


def _spherical(radius: float, azimuth_deg: np.ndarray, elevation_deg: np.ndarray) -> np.ndarray:
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    return radius * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def orbit_layout(num_views: int) -> list[np.ndarray]:
    """Cameras 750 mm from the table centre, alternating between 28° and 40° elevation, 18° apart in
    azimuth on an arc centred on the front (-y); from 20 views on, a full circle starting at the front."""
    i = np.arange(num_views)
    if num_views * 18.0 >= 360.0:
        az = -90.0 + i * 360.0 / num_views
    else:
        az = -90.0 + (i - (num_views - 1) / 2.0) * 18.0
    el = np.where(i % 2 == 0, 28.0, 40.0)
    target = np.array([0.0, 40.0, 70.0])
    centers = _spherical(750.0, az, el) + target
    return [look_at(c, target) for c in centers]


def facade_layout(num_views: int) -> list[np.ndarray]:
    """Forward-facing: two rows (8° and 22° elevation) on an arc 1300 mm in front of the wall,
    at most 10° apart in yaw, all within ±45° of the wall normal."""
    rows = 2 if num_views >= 4 else 1
    cols = int(np.ceil(num_views / rows))
    step = min(10.0, 90.0 / max(cols - 1, 1))
    target = np.array([0.0, 300.0, 260.0])
    poses = []
    for i in range(num_views):
        col, row = i // rows, i % rows
        az = -90.0 + (col - (cols - 1) / 2.0) * step
        center = _spherical(1300.0, np.array(az), np.array(8.0 + 14.0 * row)) + target
        poses.append(look_at(center, target))
    return poses


LAYOUTS: dict[str, Callable[[int], list[np.ndarray]]] = {
    "orbit": orbit_layout,
    "facade": facade_layout,
}


def light_direction(view: int, motion_deg: float) -> np.ndarray:
    """(3,) unit vector towards a directional light; it turns by ``motion_deg`` azimuth per view and
    bobs in elevation when it moves (the fixed light sits at azimuth -60°, elevation 55°)."""
    az = -60.0 + motion_deg * view
    el = 55.0 + (12.0 * np.sin(0.9 * view) if motion_deg else 0.0)
    return _spherical(1.0, np.array(az), np.array(el))
