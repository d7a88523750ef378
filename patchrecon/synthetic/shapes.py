"""More geometry for the synthetic worlds: oriented slabs (planes at any orientation), thin poles and
slats, and concave shapes (a crate open towards the cameras, a bowl, steps). All in millimetres, world
z up; every function returns ``(vertices (V, 3) float64, triangles (T, 3) int32)``, the smooth ones
also ``vertex_normals (V, 3)``.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d


def rotation(yaw: float = 0.0, tilt: float = 0.0) -> np.ndarray:
    """(3, 3): a tilt of ``tilt`` degrees about x, then a yaw of ``yaw`` degrees about z.

    Example:
        >>> (rotation(90.0) @ [1.0, 0.0, 0.0]).round(6).tolist()
        [0.0, 1.0, 0.0]
    """
    a, b = np.deg2rad(yaw), np.deg2rad(tilt)
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(b), -np.sin(b)], [0.0, np.sin(b), np.cos(b)]])
    return rz @ rx


def merge(*parts: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """One (vertices, triangles) from several."""
    verts, tris, n = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + n)
        n += len(v)
    return np.concatenate(verts), np.concatenate(tris).astype(np.int32)


def slab(size: tuple[float, float, float], center: tuple[float, float, float],
         R: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A box of ``size`` (x, y, z) centred on ``center``, rotated by ``R`` about its centre."""
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(mesh.vertices, dtype=np.float64) - np.asarray(size) / 2.0
    v = v if R is None else v @ np.asarray(R).T
    return v + center, np.asarray(mesh.triangles, dtype=np.int32)


def make_panel(width: float, height: float, center: tuple[float, float, float], yaw: float, tilt: float,
               thickness: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """A thin flat panel: vertical and facing -y at yaw = tilt = 0; tilt 90 lays it flat."""
    return slab((width, thickness, height), center, rotation(yaw, tilt))


def make_pole(radius: float, height: float, center_xy: tuple[float, float], z0: float = 0.0,
              sides: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A vertical cylinder with a flat top: radial normals on the side, +z on the top cap."""
    a = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros(sides)], axis=1)
    lo, hi = ring * [radius, radius, 0.0], ring * [radius, radius, 0.0] + [0.0, 0.0, height]
    top = np.vstack([hi, [[0.0, 0.0, height]]])  # the cap has its own vertices (its own normal)
    i, j = np.arange(sides), (np.arange(sides) + 1) % sides
    side = np.concatenate([np.stack([i, j, sides + i], 1), np.stack([j, sides + j, sides + i], 1)])
    cap = np.stack([2 * sides + i, 2 * sides + j, np.full(sides, 3 * sides)], 1)
    v = np.vstack([lo, hi, top]) + [center_xy[0], center_xy[1], z0]
    n = np.vstack([ring, ring, np.tile([0.0, 0.0, 1.0], (sides + 1, 1))])
    return v, np.concatenate([side, cap]).astype(np.int32), n


def make_slats(count: int, width: float, thickness: float, height: float, gap: float,
               center_xy: tuple[float, float], yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """A fence of ``count`` vertical slats ``gap`` apart in a row along x (before ``yaw``), on z = 0."""
    R = rotation(yaw)
    xs = (np.arange(count) - (count - 1) / 2.0) * (width + gap)
    parts = [slab((width, thickness, height), (R @ [x, 0.0, height / 2.0]) + [*center_xy, 0.0], R)
             for x in xs]
    return merge(*parts)


def make_crate(size: tuple[float, float, float], center_xy: tuple[float, float], yaw: float,
               wall: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """A box open at the top and at its front (-y before ``yaw``): floor, back and two sides."""
    sx, sy, sz = size
    R = rotation(yaw)
    side = (sx - wall) / 2
    local = [((sx, sy, wall), (0.0, 0.0, wall / 2)), ((sx, wall, sz), (0.0, (sy - wall) / 2, sz / 2)),
             ((wall, sy, sz), (-side, 0.0, sz / 2)), ((wall, sy, sz), (side, 0.0, sz / 2))]
    return merge(*(slab(s, R @ c + [*center_xy, 0.0], R) for s, c in local))


def make_bowl(radius: float, center: tuple[float, float, float],
              resolution: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lower half of a sphere shell (open upwards, rim at ``center``'s height), radial normals."""
    sphere = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution)
    v = np.asarray(sphere.vertices, dtype=np.float64)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    t = np.asarray(sphere.triangles, dtype=np.int64)
    t = t[(v[t, 2] <= 1e-9).all(axis=1)]
    used = np.unique(t)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used] * radius + center, remap[t].astype(np.int32), v[used]


def make_steps(count: int, width: float, depth: float, rise: float, center_xy: tuple[float, float],
               yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """A staircase of ``count`` steps climbing towards +y (before ``yaw``): concave inner corners."""
    R = rotation(yaw)
    y0 = -count * depth / 2.0
    parts = [slab((width, depth, (k + 1) * rise), R @ [0.0, y0 + (k + 0.5) * depth, (k + 1) * rise / 2.0]
                  + [*center_xy, 0.0], R) for k in range(count)]
    return merge(*parts)
