"""Poisson meshing of clouds sampled on a sphere."""

import numpy as np
import open3d as o3d
import pytest

from patchrecon import mesh
from patchrecon.cli import main as cli_main
from patchrecon.config import MeshConfig
from patchrecon.errors import PatchreconError
from patchrecon.io.ply import read_ply, write_ply
from patchrecon.scene import Scene, View
from patchrecon.workspace import Workspace


def _sphere(n=3000, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _cameras(ws: Workspace) -> None:
    views = []
    for c in np.vstack([3 * np.eye(3), -3 * np.eye(3)]):
        R = np.eye(3)  # orientation is irrelevant for normal orientation: only centres are used
        views.append(View(f"v{len(views)}.png", 64, 48, np.eye(3), np.c_[R, -R @ c]))
    Scene(views).to_json(ws.scene_json)


def _radial(path):
    m = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(m.vertices)
    m.compute_vertex_normals()
    r = np.linalg.norm(v, axis=1)
    return m, np.abs(r - 1), np.sum(np.asarray(m.vertex_normals) * v, 1) / r


def test_poisson_mesh_of_a_sphere_lies_on_the_sphere(tmp_path):
    ws = Workspace(tmp_path)
    p = _sphere()
    write_ply(ws.fused_ply, p, p, np.full((len(p), 3), 200))
    assert cli_main(["mesh", str(tmp_path), "--depth", "6", "--density-quantile", "0.02"]) == 0
    m, err, cos = _radial(ws.mesh_ply)
    assert len(m.triangles) > 2000
    assert err.max() < 0.02 and err.mean() < 2e-3  # observed 4e-3 / 5e-4 (sphere radius 1)
    assert np.median(cos) > 0.99  # outward
    assert np.abs(np.asarray(m.vertex_colors) * 255 - 200).max() < 2  # colours carried over
    info = ws.read_summary()["mesh"]
    assert info["vertices"] == len(m.vertices) and info["points"] == 3000 and "seconds" in info
    stamp = ws.mesh_ply.stat().st_mtime_ns
    mesh.main(MeshConfig(depth=6), tmp_path)  # finished: skipped
    assert ws.mesh_ply.stat().st_mtime_ns == stamp


def test_cloud_without_normals_gets_them_toward_the_cameras(tmp_path):
    ws = Workspace(tmp_path)
    _cameras(ws)
    write_ply(ws.fused_ply, _sphere())
    assert read_ply(ws.fused_ply)["normals"] is None
    mesh.main(MeshConfig(depth=6, min_views=0), tmp_path)  # K = I: the cameras see nothing
    _, err, cos = _radial(ws.mesh_ply)
    assert err.max() < 0.02 and np.median(cos) > 0.99


def test_density_trimming_and_cropping_remove_the_balloon(tmp_path):
    # A hemisphere: untrimmed Poisson closes it with a surface far from the points.
    p = _sphere(4000)
    p = p[p[:, 2] > 0]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.normals = o3d.utility.Vector3dVector(p)
    raw = mesh.build_mesh(o3d.geometry.PointCloud(pcd), MeshConfig(depth=6, density_quantile=0,
                                                                    crop_to_sparse=False, trim_distance=0))
    cut = mesh.build_mesh(o3d.geometry.PointCloud(pcd), MeshConfig(depth=6, density_quantile=0.1,
                                                                    trim_distance=0))
    far = [np.abs(np.linalg.norm(np.asarray(m.vertices), axis=1) - 1).max() for m in (raw, cut)]
    assert far[0] > 0.1 and far[1] < 0.05, far
    assert np.asarray(cut.vertices)[:, 2].min() > -0.06  # inside the box enlarged by 5 %


def test_missing_or_tiny_cloud_is_a_user_error(tmp_path):
    with pytest.raises(PatchreconError, match="fused.ply not found"):
        mesh.main(MeshConfig(), tmp_path)
    write_ply(Workspace(tmp_path).fused_ply, _sphere(20))
    with pytest.raises(PatchreconError, match="too few"):
        mesh.main(MeshConfig(), tmp_path)
    assert cli_main(["mesh", str(tmp_path)]) == 1
    assert not Workspace(tmp_path).mesh_ply.exists()


def test_distance_trimming_and_view_crop_remove_the_skirt(tmp_path):
    p = _sphere(4000)
    p = p[p[:, 2] > 0]  # an open hemisphere: Poisson closes it far from the points
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.normals = o3d.utility.Vector3dVector(p)
    conf = MeshConfig(depth=6, density_quantile=0, crop_to_sparse=False)
    trimmed = mesh.build_mesh(o3d.geometry.PointCloud(pcd), conf)
    r = np.linalg.norm(np.asarray(trimmed.vertices), axis=1)
    assert np.abs(r - 1).max() < 0.08 and np.asarray(trimmed.vertices)[:, 2].min() > -0.1  # observed 0.054
    assert len(trimmed.triangles) > 1000
    # one camera looking down at the hemisphere from +x: only the part it sees survives
    from patchrecon.synthetic.cameras import look_at

    E = look_at(np.array([3.0, 0, 0.5]), np.array([0.0, 0, 0.5]))
    cam = View("a.png", 100, 100, np.array([[200.0, 0, 49.5], [0, 200, 49.5], [0, 0, 1]]), E)  # ±14°
    seen = mesh.build_mesh(o3d.geometry.PointCloud(pcd), conf, cameras=[cam])
    v = np.asarray(seen.vertices)
    assert len(v) < 0.8 * len(trimmed.vertices) and (mesh.views_seeing(v, [cam]) == 1).all()


def test_single_threaded_poisson_gives_the_same_mesh_every_call():
    p = _sphere(4000, seed=3)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.normals = o3d.utility.Vector3dVector(p)
    assert MeshConfig().threads == 1
    meshes = [np.asarray(mesh.poisson_mesh(pcd, 7, 0.05, threads=1).vertices) for _ in range(3)]
    assert len(meshes[0]) > 1000
    assert all(m.shape == meshes[0].shape and np.array_equal(m, meshes[0]) for m in meshes[1:])
    assert np.abs(np.linalg.norm(meshes[0], axis=1) - 1).max() < 0.05  # and it is still the sphere
