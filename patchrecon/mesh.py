"""Poisson surface reconstruction of the fused cloud (Open3D), density trimming, cropping.

``fused.ply`` → screened Poisson (octree ``depth``) → vertices with a Poisson density below the
``density_quantile`` removed (they are the extrapolated "balloon" far from the points) → optionally
cropped to the enlarged robust bounding box of the points → ``mesh.ply`` (colours interpolated from
the points). A cloud without normals gets them estimated and oriented toward the nearest camera of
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


def poisson_mesh(pcd, depth: int = 9, density_quantile: float = 0.05):
    """Screened Poisson mesh of an oriented cloud, low-density vertices trimmed → TriangleMesh."""
    o3d = _o3d()
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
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


def build_mesh(pcd, conf: MeshConfig, centers: np.ndarray | None = None):
    """The whole recipe on an Open3D cloud: normals if missing, Poisson, trimming, cropping."""
    if ensure_normals(pcd, centers):
        logger.warning("the cloud has no normals: estimated them (30 neighbours) for Poisson")
    mesh = poisson_mesh(pcd, conf.depth, conf.density_quantile)
    if conf.crop_to_sparse:
        mesh = crop_to_points(mesh, np.asarray(pcd.points), conf.crop_margin)
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


def _camera_centers(ws: Workspace) -> np.ndarray | None:
    if not ws.scene_json.exists():
        return None
    from .scene import Scene

    return np.array([v.center for v in Scene.from_json(ws.scene_json).views])


def main(conf: MeshConfig, ws: Path, overwrite: bool = False) -> Path:
    """Poisson mesh of ``ws/fused.ply`` → ``ws/mesh.ply``; returns its path."""
    o3d = _o3d()
    ws = Workspace(ws)
    if ws.mesh_ply.exists() and not overwrite:
        logger.info("%s exists: skipping meshing (--overwrite to redo)", ws.mesh_ply)
        return ws.mesh_ply
    with timed() as info:
        pcd = load_cloud(ws.fused_ply, conf)
        mesh = build_mesh(pcd, conf, _camera_centers(ws))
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
