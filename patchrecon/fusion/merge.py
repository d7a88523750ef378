"""The fused cloud as arrays, and what is done to it before it is written: merging of points closer
than a voxel, statistical outlier removal (Open3D), and the PLY with a ``views`` count per point."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.ply import PlyWriter


@dataclass
class Cloud:
    """N points: xyz (N, 3) float64, normals (N, 3) float32, colors (N, 3) float32 0..255,
    views (N,) int32 (how many views support each point)."""

    xyz: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    views: np.ndarray

    @staticmethod
    def concat(parts: list[Cloud]) -> Cloud:
        if not parts:
            return Cloud(np.zeros((0, 3)), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32),
                         np.zeros(0, np.int32))
        return Cloud(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                       ("xyz", "normals", "colors", "views")))

    def take(self, keep: np.ndarray) -> Cloud:
        return Cloud(self.xyz[keep], self.normals[keep], self.colors[keep], self.views[keep])

    def __len__(self) -> int:
        return len(self.xyz)


def voxel_merge(cloud: Cloud, voxel: float) -> Cloud:
    """Average the points of each voxel (weights: their view counts; counts summed), then keep no
    two points closer than ``voxel`` (the one with more views wins).

    Example:
        >>> c = Cloud(np.array([[0., 0, 0], [0.01, 0, 0], [1, 0, 0]]), np.tile([0, 0, 1.], (3, 1)),
        ...           np.full((3, 3), 100.), np.array([1, 3, 1]))
        >>> m = voxel_merge(c, 0.1)
        >>> len(m), m.views.tolist(), round(float(m.xyz[0, 0]), 4)
        (2, [4, 1], 0.0075)
    """
    if voxel <= 0 or len(cloud) < 2:
        return cloud
    cell = np.floor((cloud.xyz - cloud.xyz.min(0)) / voxel).astype(np.int64)
    _, inverse = np.unique(cell, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    w = cloud.views.astype(np.float64)
    total = np.bincount(inverse, weights=w)

    def mean(a):
        return np.stack([np.bincount(inverse, weights=a[:, k] * w) / total for k in range(3)], 1)

    normals = mean(cloud.normals)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    merged = Cloud(mean(cloud.xyz), normals.astype(np.float32), mean(cloud.colors).astype(np.float32),
                   np.bincount(inverse, weights=cloud.views).astype(np.int32))
    from ..evaluation.pointcloud import reduce_points

    return merged.take(reduce_points(merged.xyz, voxel, priority=-merged.views))


def remove_outliers(cloud: Cloud, neighbors: int, std_ratio: float) -> tuple[Cloud, int]:
    """Open3D's statistical outlier removal; (kept cloud, points removed). ``neighbors`` 0: off."""
    if neighbors <= 0 or len(cloud) <= neighbors:
        return cloud, 0
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz))
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=neighbors, std_ratio=std_ratio)
    kept = np.asarray(kept, dtype=np.int64)
    return cloud.take(kept), len(cloud) - len(kept)


def write_cloud(cloud: Cloud, path: Path) -> None:
    """Binary PLY: x y z nx ny nz red green blue views (views: uchar, capped at 255)."""
    with cloud_writer(path) as w:
        w.append_cloud(cloud)


class CloudWriter(PlyWriter):
    """A PlyWriter for Clouds appended piece by piece (the file appears when the block ends)."""

    def append_cloud(self, cloud: Cloud) -> None:
        self.append(cloud.xyz, cloud.normals, cloud.colors, views=np.minimum(cloud.views, 255))


def cloud_writer(path: Path) -> CloudWriter:
    """The PLY writer of fused clouds: x y z nx ny nz red green blue views."""
    return CloudWriter(path, extras={"views": "u1"})
