"""Synthetic scenes: determinism, exact and mutually consistent GT (depth, points, COLMAP model,
masks), pixel convention, layouts, folder handling and the synth + eval known answers on the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from patchrecon.cli import main as cli
from patchrecon.errors import PatchreconError
from patchrecon.io.pfm import read_pfm
from patchrecon.io.ply import read_ply
from patchrecon.scene import Scene, opencv_to_colmap_K
from patchrecon.synthetic import PRESETS, generate
from patchrecon.synthetic.cameras import LAYOUTS
from patchrecon.synthetic.export import free_space_violations, visible_in
from patchrecon.synthetic.world import WORLDS

SMALL = {"num_views": 6, "width": 160, "height": 120}


@pytest.fixture(scope="module")
def weak_scene(tmp_path_factory) -> Path:
    return generate("weak", tmp_path_factory.mktemp("syn") / "weak", seed=1, **SMALL)


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_byte_identical_files(tmp_path):
    a = files_of(generate("lighting", tmp_path / "a", seed=3, num_views=3, width=96, height=72))
    b = files_of(generate("lighting", tmp_path / "b", seed=3, num_views=3, width=96, height=72))
    assert a.keys() == b.keys() and len([k for k in a if k.startswith("images/")]) == 3
    assert all(a[k] == b[k] for k in a)
    c = files_of(generate("lighting", tmp_path / "c", seed=4, num_views=3, width=96, height=72))
    assert a["images/000.png"] != c["images/000.png"]


def backproject(view, depth: np.ndarray, du: float = 0.0, dv: float = 0.0) -> np.ndarray:
    """World points of the valid pixels of ``depth``, the pixel centres taken at (u + du, v + dv)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    m = depth > 0
    pix = np.stack([u[m] + du, v[m] + dv, np.ones(m.sum())], axis=1)
    cam = (np.linalg.inv(view.K) @ pix.T).T * depth[m][:, None]
    return (view.R.T @ (cam - view.t).T).T


def distance_to_world(points: np.ndarray, preset: str, seed: int) -> np.ndarray:
    spec = PRESETS[preset]
    scene = WORLDS[spec.world or spec.layout](spec.materials, seed).raycasting_scene()
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_depth_is_exact_at_opencv_pixel_centres(weak_scene):
    scene = Scene.from_json(weak_scene / "scene.json")
    view, depth = scene.views[0], read_pfm(weak_scene / "gt_depth" / "000.pfm")
    exact = distance_to_world(backproject(view, depth), "weak", 1)
    assert np.percentile(exact, 99) < 0.01 and exact.max() < 0.05  # mm, float32 depth
    for du, dv in ((0.5, 0.0), (0.0, 0.5)):  # COLMAP's convention used by mistake would show
        assert np.percentile(distance_to_world(backproject(view, depth, du, dv), "weak", 1), 99) > 0.5


def test_depth_maps_agree_with_the_gt_point_cloud(weak_scene):
    scene = Scene.from_json(weak_scene / "scene.json")
    gt = read_ply(weak_scene / "gt_points.ply")["xyz"]
    assert np.percentile(distance_to_world(gt, "weak", 1), 99) < 0.01
    seen = np.zeros(len(gt), dtype=int)
    for view in scene.views:
        depth = read_pfm(weak_scene / "gt_depth" / f"{view.stem}.pfm")
        # no GT point floats in front of what any depth map shows
        assert free_space_violations(gt, view.K, view.cam_from_world, depth).mean() < 1e-3
        seen += visible_in(gt, view.K, view.cam_from_world, depth)[0]
        assert (view.depth_min, view.depth_max) == pytest.approx((depth[depth > 0].min(), depth.max()))
    assert seen.min() >= 2  # every GT point is confirmed by the depth maps of ≥ 2 views


def test_colmap_model_matches_scene_json(weak_scene):
    import pycolmap

    rec = pycolmap.Reconstruction(str(weak_scene / "gt_colmap"))
    scene = Scene.from_json(weak_scene / "scene.json")
    assert rec.num_images() == len(scene.views) and rec.num_points3D() > 1000
    cam = rec.cameras[1]
    assert cam.model.name == "PINHOLE"
    np.testing.assert_allclose(cam.calibration_matrix(), opencv_to_colmap_K(scene.views[0].K), atol=1e-9)
    by_name = {im.name: im for im in rec.images.values()}
    for view in scene.views:
        pose = by_name[view.name].cam_from_world().matrix()
        np.testing.assert_allclose(pose, view.cam_from_world, atol=1e-9)
    errors = []
    for p in list(rec.points3D.values())[:300]:
        for el in p.track.elements:
            im = rec.images[el.image_id]
            errors.append(np.linalg.norm(im.project_point(p.xyz) - im.points2D[el.point2D_idx].xy))
    assert max(errors) < 1e-3


def test_masks_weak_masks_and_meta(weak_scene, tmp_path):
    meta = Scene.from_json(weak_scene / "scene.json").meta
    assert meta["units"] == "mm" and meta["preset"] == "weak" and len(meta["bounds"]) == 2
    depth = read_pfm(weak_scene / "gt_depth" / "002.pfm")
    mask = cv2.imread(str(weak_scene / "masks" / "002.png"), cv2.IMREAD_GRAYSCALE)
    weak = cv2.imread(str(weak_scene / "weak_masks" / "002.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(mask > 0, depth > 0)
    assert not (weak > 0)[depth == 0].any() and (weak > 0).mean() > 0.3
    rich = generate("rich", tmp_path / "rich", num_views=2, width=64, height=48)
    assert Scene.from_json(rich / "scene.json").meta["weak_share"] == 0.0


def test_weak_surfaces_are_near_uniform(weak_scene):
    image = cv2.imread(str(weak_scene / "images" / "000.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    weak = cv2.imread(str(weak_scene / "weak_masks" / "000.png"), cv2.IMREAD_GRAYSCALE) > 0
    inner = cv2.erode(weak.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    grad = np.abs(np.diff(image, axis=1))[inner[:, 1:]]
    textured = ~weak & (read_pfm(weak_scene / "gt_depth" / "000.pfm") > 0)
    grad_tex = np.abs(np.diff(image, axis=1))[textured[:, 1:]]
    assert np.median(grad) <= 2.0 and grad_tex.mean() > 3 * grad.mean()


@pytest.mark.parametrize("layout", ["orbit", "facade"])
def test_layouts_have_sensible_baselines(layout):
    poses = LAYOUTS[layout](20)
    centers = np.array([-E[:, :3].T @ E[:, 3] for E in poses])
    target = np.array([0.0, 40.0, 70.0]) if layout == "orbit" else np.array([0.0, 300.0, 260.0])
    rays = (centers - target) / np.linalg.norm(centers - target, axis=1, keepdims=True)
    angles = np.degrees(np.arccos(np.clip(rays @ rays.T, -1, 1)))
    np.fill_diagonal(angles, np.inf)
    nearest = angles.min(axis=1)
    assert nearest.min() > 5 and nearest.max() < 30
    for E in poses:  # every camera looks at the target
        z = E[:, :3] @ target + E[:, 3]
        assert z[2] > 0 and np.hypot(z[0], z[1]) / z[2] < 1e-9


def test_existing_folders_are_kept_or_refused(tmp_path):
    out = generate("rich", tmp_path / "s", num_views=2, width=48, height=32)
    stamp = (out / "scene.json").stat().st_mtime_ns
    assert generate("rich", out, num_views=2, width=48, height=32) == out
    assert (out / "scene.json").stat().st_mtime_ns == stamp
    with pytest.raises(PatchreconError, match="different synthetic scene"):
        generate("rich", out, seed=1, num_views=2, width=48, height=32)
    generate("rich", out, seed=1, num_views=2, width=48, height=32, overwrite=True)
    assert Scene.from_json(out / "scene.json").meta["seed"] == 1
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(PatchreconError, match="not a synthetic scene"):
        generate("rich", other, num_views=2, width=48, height=32, overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"
    assert not list(tmp_path.glob(".*partial*"))


def test_cli_synth_and_bad_arguments(tmp_path):
    out = tmp_path / "facade"
    assert cli(["synth", str(out), "--preset", "facade", "--views", "4", "--width", "64", "--height", "48",
                "--jpeg"]) == 0
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"00{i}.jpg" for i in range(4)]
    assert Scene.from_json(out / "scene.json").meta["foreground_share"] > 0.75
    assert cli(["synth", str(tmp_path / "x"), "--preset", "nope"]) == 1
    assert cli(["synth", str(tmp_path / "y"), "--views", "1"]) == 1
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_cli_known_answers_synth_then_eval(tmp_path):
    """patchrecon synth + patchrecon eval: a shifted copy and a half-cropped copy of the plane scene."""
    args = ["--preset", "plane", "--views", "4", "--width", "96", "--height", "72"]
    a, b, c = tmp_path / "A", tmp_path / "B", tmp_path / "C"
    assert cli(["synth", str(a), *args]) == 0
    assert cli(["synth", str(b), *args, "--offset", "0,0,0.3"]) == 0
    assert cli(["synth", str(c), *args, "--crop", "-1000,-1000,-1000,0,1000,1000"]) == 0
    shifted, half = tmp_path / "ab.json", tmp_path / "ca.json"
    assert cli(["eval", str(b / "gt_points.ply"), "--gt-points", str(a / "gt_points.ply"), "--density", "0",
                "--tolerances", "0.2,0.5", "--json", str(shifted)]) == 0
    res = json.loads(shifted.read_text())
    assert res["accuracy"] == pytest.approx(0.3, abs=1e-4)
    assert res["completeness"] == pytest.approx(0.3, abs=1e-4)
    assert res["fscore"] == {"0.2": 0.0, "0.5": 1.0}
    assert cli(["eval", str(c / "gt_points.ply"), "--gt-points", str(a / "gt_points.ply"), "--density", "0",
                "--tolerances", "0.001", "--json", str(half)]) == 0
    res = json.loads(half.read_text())
    n_a, n_c = (len(read_ply(p / "gt_points.ply")["xyz"]) for p in (a, c))
    assert res["accuracy"] == 0.0 and res["precision"]["0.001"] == 1.0
    assert res["recall"]["0.001"] == pytest.approx(n_c / n_a)  # C is exactly the x ≤ 0 half of A
