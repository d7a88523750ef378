"""Poisson surface reconstruction of the fused cloud (Open3D), density trimming, cropping.

``fused.ply`` → screened Poisson (octree ``depth``) → vertices with a Poisson density below the
``density_quantile`` removed → vertices farther than ``trim_distance`` point spacings from every
point removed (the extrapolated "balloon" and skirt of open scenes) → vertices seen by fewer than
``min_views`` cameras removed → optionally cropped to the enlarged robust bounding box of the points
→ ``mesh.ply`` (colours interpolated from the points). A cloud without normals gets them estimated
and oriented toward the nearest camera of
``scene.json`` (or, without one, made consistent and pointing away from the centroid).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import MeshConfig
from .errors import PatchreconError
from .io.ply import read_ply
from .log import logger
from .utils import timed
from .workspace import Workspace, atomic_path


def _o3d():
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def load_cloud(path: Path, conf: MeshConfig):
    """A fused cloud as an Open3D PointCloud, evenly subsampled to ``max_points``; errors if too small.

    Read with ``io.ply.read_ply`` in chunks: a fused cloud can be larger than the memory open3d's
    reader would need (72 bytes a point).
    """
    o3d = _o3d()
    if not Path(path).exists():
        raise PatchreconError(f"{path} not found: run `patchrecon fuse` on this workspace first")
    cloud = read_ply(path, max_points=conf.max_points)
    if cloud["count"] < conf.min_points:
        raise PatchreconError(f"{path} has {cloud['count']} points, too few to mesh (need {conf.min_points});"
                              " try `patchrecon fuse --min-consistent-views 3 --overwrite`")
    if cloud["count"] > len(cloud["xyz"]):
        logger.info("subsampled %d points to %d for meshing", cloud["count"], len(cloud["xyz"]))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud["xyz"]))
    if cloud["normals"] is not None:
        pcd.normals = o3d.utility.Vector3dVector(cloud["normals"])
    if cloud["colors"] is not None:
        pcd.colors = o3d.utility.Vector3dVector(cloud["colors"] / 255.0)
    return pcd


def ensure_normals(pcd, centers: np.ndarray | None = None) -> bool:
    """Estimate and orient normals if the cloud has none (in place); True if it had to.

    centers: (C, 3) camera centres; each normal is flipped toward its nearest centre.
    """
    if pcd.has_normals() and np.any(np.asarray(pcd.normals)):
        return False
    o3d = _o3d()
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    pts, nrm = np.asarray(pcd.points), np.asarray(pcd.normals)
    if centers is not None and len(centers):
        from scipy.spatial import cKDTree

        _, nearest = cKDTree(centers).query(pts)
        flip = np.sum(nrm * (centers[nearest] - pts), 1) < 0
    else:
        pcd.orient_normals_consistent_tangent_plane(15)
        nrm = np.asarray(pcd.normals)
        flip = np.full(len(pts), np.mean(np.sum(nrm * (pts - pts.mean(0)), 1)) < 0)
    nrm[flip] *= -1
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    return True


def poisson_mesh(pcd, depth: int = 9, density_quantile: float = 0.05, threads: int = 1):
    """Screened Poisson mesh of an oriented cloud, low-density vertices trimmed → TriangleMesh
    (``threads``: ``MeshConfig.threads``)."""
    o3d = _o3d()
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth,
                                                                                n_threads=threads)
    densities = np.asarray(densities)
    if density_quantile > 0 and len(densities):
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, density_quantile))
    return mesh


def crop_to_points(mesh, points: np.ndarray, margin: float = 0.05):
    """Crop a mesh to the robust (0.1–99.9 %) bounding box of points (N, 3), enlarged by ``margin``."""
    o3d = _o3d()
    lo, hi = np.quantile(points, [0.001, 0.999], axis=0)
    pad = margin * (hi - lo)
    return mesh.crop(o3d.geometry.AxisAlignedBoundingBox(lo - pad, hi + pad))


def point_spacing(points: np.ndarray, sample: int = 20000) -> float:
    """Median nearest-neighbour distance of points (N, 3) (on an even subsample of the queries).

    Example:
        >>> round(point_spacing(np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]), 6)
        1.0
    """
    from scipy.spatial import cKDTree

    queries = points[:: max(1, len(points) // sample)]
    d, _ = cKDTree(points).query(queries, k=2)
    return float(np.median(d[:, 1]))


def trim_far_vertices(mesh, points: np.ndarray, max_distance: float):
    """Remove the vertices farther than ``max_distance`` from every point (N, 3); returns the mesh."""
    from scipy.spatial import cKDTree

    verts = np.asarray(mesh.vertices)
    if max_distance <= 0 or len(verts) == 0:
        return mesh
    d, _ = cKDTree(points).query(verts, distance_upper_bound=max_distance)
    mesh.remove_vertices_by_mask(~np.isfinite(d))
    return mesh


def views_seeing(points: np.ndarray, cameras: list) -> np.ndarray:
    """(N,) int: how many cameras (scene Views) have points (N, 3) in front and inside the image."""
    count = np.zeros(len(points), np.int64)
    for v in cameras:
        X = points @ v.R.T + v.t
        with np.errstate(divide="ignore", invalid="ignore"):
            u = (v.K[0, 0] * X[:, 0] + v.K[0, 1] * X[:, 1]) / X[:, 2] + v.K[0, 2]
            w = v.K[1, 1] * X[:, 1] / X[:, 2] + v.K[1, 2]
            count += (X[:, 2] > 0) & (u >= -0.5) & (u <= v.width - 0.5) & (w >= -0.5) & (w <= v.height - 0.5)
    return count


def build_mesh(pcd, conf: MeshConfig, centers: np.ndarray | None = None, cameras: list | None = None):
    """The whole recipe on an Open3D cloud: normals if missing, Poisson, trimming, cropping.

    ``cameras``: scene Views for the view-volume crop (``min_views``); none: no such crop."""
    if ensure_normals(pcd, centers):
        logger.warning("the cloud has no normals: estimated them (30 neighbours) for Poisson")
    mesh = poisson_mesh(pcd, conf.depth, conf.density_quantile, conf.threads)
    points = np.asarray(pcd.points)
    if conf.trim_distance > 0 and len(points) > 1:
        mesh = trim_far_vertices(mesh, points, conf.trim_distance * point_spacing(points))
    if cameras and conf.min_views > 0:
        mesh.remove_vertices_by_mask(views_seeing(np.asarray(mesh.vertices), cameras) < conf.min_views)
    if conf.crop_to_sparse:
        mesh = crop_to_points(mesh, np.asarray(pcd.points), conf.crop_margin)
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


def _cameras(ws: Workspace) -> list:
    if not ws.scene_json.exists():
        return []
    from .scene import Scene

    return Scene.from_json(ws.scene_json).views


def main(conf: MeshConfig, ws: Path, overwrite: bool = False) -> Path:
    """Poisson mesh of ``ws/fused.ply`` → ``ws/mesh.ply``; returns its path."""
    o3d = _o3d()
    ws = Workspace(ws)
    if ws.mesh_ply.exists() and not overwrite:
        logger.info("%s exists: skipping meshing (--overwrite to redo)", ws.mesh_ply)
        return ws.mesh_ply
    with timed() as info:
        pcd = load_cloud(ws.fused_ply, conf)
        cams = _cameras(ws)
        mesh = build_mesh(pcd, conf, np.array([v.center for v in cams]) if cams else None, cams)
        if len(mesh.triangles) == 0:
            raise PatchreconError("Poisson produced an empty mesh (try a lower --density-quantile)")
        with atomic_path(ws.mesh_ply) as tmp:
            if not o3d.io.write_triangle_mesh(str(tmp), mesh):
                raise PatchreconError(f"cannot write {ws.mesh_ply}")
    stats = {"points": len(pcd.points), "vertices": len(mesh.vertices), "triangles": len(mesh.triangles),
             "depth": conf.depth, "density_quantile": conf.density_quantile}
    logger.info("mesh: %d vertices, %d triangles in %.1f s", stats["vertices"], stats["triangles"],
                info["seconds"])
    ws.update_summary("mesh", {**stats, **info, "output": ws.mesh_ply})
    ws.mark_done("mesh")
    return ws.mesh_ply
