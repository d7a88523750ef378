"""Evaluation metrics: known answers for clouds, depth maps, visual hulls, DTU .mat files and the CLI."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from scipy.spatial import cKDTree

from patchrecon.cli import main as cli
from patchrecon.errors import PatchreconError
from patchrecon.evaluation import (
    evaluate_cloud,
    evaluate_depth,
    evaluate_depth_dirs,
    load_obs_mask,
    load_plane,
    reduce_points,
    visual_hull_share,
)
from patchrecon.evaluation.masks import Camera
from patchrecon.io.pfm import write_pfm
from patchrecon.io.ply import write_ply


def grid_plane(nx: int = 100, ny: int = 10, step: float = 1.0, z: float = 0.0) -> np.ndarray:
    """(nx·ny, 3) points of a regular grid in the plane at height z."""
    x, y = np.meshgrid(np.arange(nx) * step, np.arange(ny) * step, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


# -- point clouds ------------------------------------------------------------------------------------
def test_shifted_plane_gives_accuracy_and_completeness_delta():
    gt = grid_plane(200, 200, 0.5)
    res = evaluate_cloud(gt + [0, 0, 0.3], gt, tolerances=(0.2, 0.5), max_dist=20, density=0.2)
    assert res["accuracy"] == pytest.approx(0.3, abs=1e-9)
    assert res["completeness"] == pytest.approx(0.3, abs=1e-9)
    assert res["overall"] == pytest.approx(0.3, abs=1e-9)
    assert res["counts"]["cloud_reduced"] == len(gt)  # 0.5 spacing: thinning at 0.2 removes nothing


def test_fscore_below_and_above_the_shift():
    gt = grid_plane(50, 50, 1.0)
    cloud = np.concatenate([gt[:1250] + [0, 0, 0.3], gt[1250:]])  # half shifted by 0.3, half exact
    res = evaluate_cloud(cloud, gt, tolerances=("0.1", "0.5"), density=0)
    assert set(res["fscore"]) == {"0.1", "0.5"}
    assert res["precision"]["0.1"] == pytest.approx(0.5)
    assert res["recall"]["0.1"] == pytest.approx(0.5)
    assert res["fscore"]["0.1"] == pytest.approx(0.5)
    assert res["fscore"]["0.5"] == pytest.approx(1.0)
    shifted = evaluate_cloud(gt + [0, 0, 0.3], gt, tolerances=(0.25, 0.35), density=0)
    assert shifted["fscore"]["0.25"] == 0.0 and shifted["fscore"]["0.35"] == 1.0


def test_half_gt_removed_completeness_by_hand():
    gt = grid_plane(100, 10, 1.0)  # x = 0..99
    cloud = gt[gt[:, 0] <= 49]  # the reconstruction misses x = 50..99
    res = evaluate_cloud(cloud, gt, tolerances=(1.5,), max_dist=20, density=0)
    # GT at x ≥ 50 is x − 49 away; only x − 49 < 20 (x ≤ 68) counts: (1 + ... + 19)·10 / ((50 + 19)·10)
    assert res["completeness"] == pytest.approx(190 / 69)
    assert res["accuracy"] == 0.0
    assert res["recall"]["1.5"] == pytest.approx(51 / 100)  # x ≤ 50
    assert res["precision"]["1.5"] == 1.0
    assert res["counts"]["gt_inliers"] == 690


def test_max_dist_excludes_outliers_from_accuracy_but_not_precision():
    gt = grid_plane(20, 20, 1.0)
    cloud = np.concatenate([gt, [[0, 0, 50.0]]])  # one point 50 away
    res = evaluate_cloud(cloud, gt, tolerances=(1,), max_dist=20, density=0)
    assert res["accuracy"] == 0.0
    assert res["precision"]["1"] == pytest.approx(400 / 401)


def sequential_reduce(points: np.ndarray, density: float, seed: int) -> np.ndarray:
    """reducePts_haa.m literally: visit in random order, a surviving point removes its neighbours."""
    order = np.random.default_rng(seed).permutation(len(points))
    neighbours = cKDTree(points).query_ball_point(points, density)
    keep = np.ones(len(points), dtype=bool)
    for i in order:
        if keep[i]:
            keep[neighbours[i]] = False
            keep[i] = True
    return np.flatnonzero(keep)


@pytest.mark.parametrize("seed", [0, 5])
def test_thinning_equals_dtu_sequential_algorithm(seed):
    pts = np.random.default_rng(3).uniform(0, 2, (2000, 3)) * [1, 1, 0.05]
    got = reduce_points(pts, 0.1, seed=seed)
    np.testing.assert_array_equal(got, sequential_reduce(pts, 0.1, seed))
    d, _ = cKDTree(pts[got]).query(pts[got], k=2)
    assert d[:, 1].min() > 0.1


def test_unit_mismatch_warns():
    gt = grid_plane(20, 20, 1.0)
    res = evaluate_cloud((gt + 5.0) * 1000.0, gt, density=0)  # mm vs m, say
    assert len(res["warnings"]) == 1 and "units" in res["warnings"][0]
    assert np.isnan(res["accuracy"])  # nothing within max_dist


@pytest.mark.parametrize("cloud", [np.zeros((0, 3)), np.array([[0.0, np.nan, 0.0]])])
def test_bad_clouds_raise(cloud):
    with pytest.raises(PatchreconError):
        evaluate_cloud(cloud, grid_plane(5, 5))


# -- DTU .mat files ------------------------------------------------------------------------------------
def write_dtu_files(tmp_path: Path) -> tuple[Path, Path]:
    """ObsMask over [0, 10)³ at Res 1 with only x < 4.5 observed; ground plane z > 1."""
    mask = np.zeros((10, 10, 10), dtype=np.uint8)
    mask[:5] = 1
    obs = tmp_path / "ObsMask1_10.mat"
    bb = np.array([[0.0, 0, 0], [10, 10, 10]])
    scipy.io.savemat(obs, {"ObsMask": mask, "BB": bb, "Res": np.array([[1.0]])})
    plane = tmp_path / "Plane1.mat"
    scipy.io.savemat(plane, {"P": np.array([[0.0], [0.0], [1.0], [-1.0]])})
    return obs, plane


def test_dtu_obs_mask_and_plane(tmp_path):
    obs_path, plane_path = write_dtu_files(tmp_path)
    obs, plane = load_obs_mask(obs_path), load_plane(plane_path)
    assert obs.mask.shape == (10, 10, 10) and obs.res == 1.0 and plane.tolist() == [0, 0, 1, -1]
    surface = grid_plane(10, 10, 1.0, z=2.0)  # x, y = 0..9 at z = 2 (inside the box)
    observed = surface[:, 0] < 4.5  # voxel index round(x) < 5
    cloud = surface + np.where(observed, 0.3, 3.0)[:, None] * [0, 0, 1]  # far off where unobserved
    below = grid_plane(10, 10, 1.0, z=0.5)  # GT under the ground plane (in the box): must not count
    gt = np.concatenate([surface, below])
    res = evaluate_cloud(cloud, gt, tolerances=(0.5,), max_dist=20, density=0, obs_mask=obs, plane=plane)
    assert res["accuracy"] == pytest.approx(0.3)
    assert res["counts"]["cloud_evaluated"] == int(observed.sum())
    assert res["counts"]["gt_evaluated"] == len(surface)
    # completeness measures against the whole (thinned) cloud, as DTU's MATLAB code: column x ≥ 5 is
    # min(3, distance to the observed column x = 4 lifted by 0.3) away
    per_column = [0.3] * 5 + [min(3.0, np.hypot(x - 4, 0.3)) for x in range(5, 10)]
    assert res["completeness"] == pytest.approx(np.mean(per_column))
    plain = evaluate_cloud(cloud, gt, tolerances=(0.5,), max_dist=20, density=0)
    assert plain["accuracy"] == pytest.approx((0.3 * 50 + 3.0 * 50) / 100)


def test_dtu_mat_without_variables_is_one_clear_error(tmp_path):
    bad = tmp_path / "ObsMask.mat"
    scipy.io.savemat(bad, {"Other": np.ones(3)})
    with pytest.raises(PatchreconError, match="ObsMask"):
        load_obs_mask(bad)


# -- depth ----------------------------------------------------------------------------------------------
def test_depth_equal_to_gt():
    gt = np.random.default_rng(0).uniform(400, 900, (30, 40)).astype(np.float32)
    gt[:5] = 0  # background
    m = evaluate_depth(gt.copy(), gt)
    assert m["abs_rel"] == 0.0 and m["rmse"] == 0.0
    assert m["within"] == {"1": 1.0, "2": 1.0, "5": 1.0}
    assert m["valid_share"] == 1.0 and m["pixels"] == 25 * 40


def test_depth_errors_invalid_pixels_and_region():
    gt = np.full((10, 10), 100.0)
    pred = gt * 1.03
    pred[:, :5] = 0  # half missing
    m = evaluate_depth(pred, gt)
    assert m["abs_rel"] == pytest.approx(0.03) and m["rmse"] == pytest.approx(3.0)
    assert m["within"]["2"] == 0.0 and m["within"]["5"] == 1.0
    assert m["within_total"]["5"] == 0.5 and m["valid_share"] == 0.5
    region = np.zeros((10, 10), bool)
    region[:, 5:] = True
    assert evaluate_depth(pred, gt, region)["valid_share"] == 1.0


def test_depth_dirs_resample_and_match(tmp_path):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt = np.arange(1, 8 * 6 + 1, dtype=np.float32).reshape(6, 8) * 10
    write_pfm(gt_dir / "000.pfm", gt)
    write_pfm(pred_dir / "000.depth.pfm", gt[::2, ::2])  # half size: nearest-centre sampling is exact
    write_pfm(pred_dir / "000.conf.pfm", np.ones((3, 4)))  # confidence maps are ignored
    res = evaluate_depth_dirs(pred_dir, gt_dir)
    assert list(res["views"]) == ["000"] and res["overall"]["abs_rel"] == 0.0
    write_pfm(tmp_path / "other" / "xyz.depth.pfm", gt)
    with pytest.raises(PatchreconError, match="matches"):
        evaluate_depth_dirs(tmp_path / "other", gt_dir)


# -- visual hull ----------------------------------------------------------------------------------------
def sphere_rig(size: int = 64, distance: float = 5.0) -> tuple[list[Camera], list[np.ndarray]]:
    """Six cameras on the axes looking at a unit sphere; masks = pixels whose ray hits the sphere."""
    from patchrecon.synthetic.cameras import look_at

    K = np.array([[size, 0, (size - 1) / 2], [0, size, (size - 1) / 2], [0, 0, 1.0]])
    cams, masks = [], []
    for axis in np.concatenate([np.eye(3), -np.eye(3)]):
        up = np.array([0.0, 0, 1]) if abs(axis[2]) < 0.5 else np.array([0.0, 1, 0])
        E = look_at(axis * distance, np.zeros(3), up)
        u, v = np.meshgrid(np.arange(size), np.arange(size))
        rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        # ray from the centre at distance d hits the unit sphere iff sin(angle to the centre) < 1/d
        cos = rays[:, 2]
        masks.append((np.sqrt(1 - cos**2) * distance < 1.0).reshape(size, size))
        cams.append(Camera(f"{len(cams)}.png", K, E, size, size))
    return cams, masks


def test_visual_hull_of_a_sphere():
    cams, masks = sphere_rig(128)
    dirs = np.random.default_rng(0).normal(size=(1000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    inside = visual_hull_share(dirs * 0.95, cams, masks)
    assert inside["inside_share"] == 1.0 and inside["seen_share"] == 1.0
    outside = visual_hull_share(dirs * 2.0, cams, masks)
    assert outside["inside_share"] == 0.0
    mixed = visual_hull_share(np.concatenate([dirs[:300] * 0.95, dirs[:100] * 2.0]), cams, masks)
    assert mixed["inside_share"] == pytest.approx(0.75)


# -- CLI ------------------------------------------------------------------------------------------------
def test_cli_eval_known_answer_and_json_keys(tmp_path):
    gt = grid_plane(100, 100, 0.5)
    write_ply(tmp_path / "gt.ply", gt)
    write_ply(tmp_path / "cloud.ply", gt + [0, 0, 0.3])
    out = tmp_path / "res.json"
    rc = cli(["eval", str(tmp_path / "cloud.ply"), "--gt-points", str(tmp_path / "gt.ply"),
              "--tolerances", "0.2, 0.5,1", "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["accuracy"] == pytest.approx(0.3, abs=1e-5)
    assert res["completeness"] == pytest.approx(0.3, abs=1e-5)
    assert list(res["fscore"]) == ["0.2", "0.5", "1"]
    assert res["fscore"]["0.2"] == 0.0 and res["fscore"]["0.5"] == 1.0


def test_cli_eval_bad_inputs_fail_without_output(tmp_path):
    write_ply(tmp_path / "gt.ply", grid_plane(10, 10))
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)))
    write_ply(tmp_path / "nan.ply", np.array([[0, 0, 0], [np.nan, 0, 0]], dtype=np.float64))
    out = tmp_path / "res.json"
    base = ["--gt-points", str(tmp_path / "gt.ply"), "--json", str(out)]
    assert cli(["eval", str(tmp_path / "empty.ply"), *base]) == 1
    assert cli(["eval", str(tmp_path / "nan.ply"), *base]) == 1
    assert cli(["eval", str(tmp_path / "missing.ply"), *base]) == 1
    assert cli(["eval", str(tmp_path / "gt.ply"), *base, "--tolerances", "a,b"]) == 1
    assert not out.exists()
    assert cli(["eval", str(tmp_path / "nan.ply"), *base, "--drop-nonfinite"]) == 0
    assert json.loads(out.read_text())["counts"]["cloud"] == 1


def test_cli_eval_depth_and_hull_sections(tmp_path):
    gt = np.full((6, 8), 500.0, dtype=np.float32)
    write_pfm(tmp_path / "gt" / "000.pfm", gt)
    write_pfm(tmp_path / "ws" / "000.depth.pfm", gt * 1.01)
    cams, masks = sphere_rig(32)
    from patchrecon.scene import Scene, View

    views = [View(c.name, c.width, c.height, c.K, c.cam_from_world) for c in cams]
    Scene(views).to_json(tmp_path / "scene.json")
    (tmp_path / "masks").mkdir()
    for c, m in zip(cams, masks, strict=True):
        cv2.imwrite(str(tmp_path / "masks" / f"{Path(c.name).stem}.png"), m.astype(np.uint8) * 255)
    write_ply(tmp_path / "ball.ply", np.random.default_rng(1).normal(size=(50, 3)) * 0.1)
    out = tmp_path / "res.json"
    rc = cli(["eval", str(tmp_path / "ball.ply"), "--masks", str(tmp_path / "masks"), "--cameras",
              str(tmp_path / "scene.json"), "--depth-dir", str(tmp_path / "ws"), "--gt-depth-dir",
              str(tmp_path / "gt"), "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["visual_hull"]["inside_share"] == 1.0
    assert res["depth"]["overall"]["within"]["2"] == 1.0 and res["depth"]["overall"]["within"]["1"] == 0.0
    (tmp_path / "masks2").mkdir()
    cv2.imwrite(str(tmp_path / "masks2" / "unrelated.png"), np.zeros((4, 4), np.uint8))
    assert cli(["eval", str(tmp_path / "ball.ply"), "--masks", str(tmp_path / "masks2"), "--cameras",
                str(tmp_path / "scene.json")]) == 1


# -- benchmark harness ---------------------------------------------------------------------------------
def load_benchmark():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "pipelines" / "benchmark.py"
    spec = importlib.util.spec_from_file_location("patchrecon_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_benchmark_eval_only_rows(tmp_path):
    bench = load_benchmark()
    synth = {"num_views": 3, "width": 64, "height": 48}
    rows = [bench.Row("exact", "synth:plane", "gt_noise", "-", synth=synth, options={"depth_sigma": 0.0}),
            bench.Row("shifted", "synth:plane", "shift", "-", synth=synth, eval={"tolerances": "0.2,0.5",
                                                                                  "density": 0}),
            bench.Row("broken", "synth:plane", "cloud", "-", synth=synth)]

    def shift(row, scene, work):  # a custom runner: the GT moved by 0.3 along the plane normal
        from patchrecon.io.ply import read_ply

        write_ply(work / "fused.ply", read_ply(scene / "gt_points.ply")["xyz"] + [0, 0, 0.3])
        return work / "fused.ply"

    md, csv_path = bench.run_benchmark(rows, tmp_path, runners={**bench.RUNNERS, "shift": shift})
    records = json.loads((tmp_path / "results.json").read_text())
    assert [r["status"] for r in records][:2] == ["ok", "ok"] and records[2]["status"].startswith("error")
    assert records[0]["metrics"]["cloud"]["accuracy"] == 0.0
    assert records[0]["metrics"]["depth"]["abs_rel"] == 0.0
    assert records[1]["metrics"]["cloud"]["accuracy"] == pytest.approx(0.3, abs=1e-4)
    assert records[1]["metrics"]["cloud"]["fscore"] == {"0.2": 0.0, "0.5": 1.0}
    header = csv_path.read_text().splitlines()[0].split(",")
    assert {"accuracy", "F@0.5", "run_s", "peak_rss_mb", "status"} <= set(header)
    assert md.read_text().count("\n") == 2 + len(rows)


def test_report_prints_every_section_shape():
    from patchrecon.evaluation.report import jsonable, print_report
    from patchrecon.log import console

    cloud = evaluate_cloud(grid_plane(10, 10), grid_plane(10, 10), density=0)
    depth = evaluate_depth(np.ones((4, 4)), np.ones((4, 4)))
    with console.capture() as cap:
        print_report({"cloud": cloud, "depth": depth, "poses": {"registered_share": 0.75},
                      "depth_weak": {"overall": depth, "views": {"000": depth}}})
    text = cap.get()
    assert "completeness" in text and "weakly textured" in text and "registered_share" in text
    assert "000" in text and "0.75" in text
    assert jsonable({"a": float("nan"), "b": np.float32(2.0)}) == {"a": None, "b": 2.0}


def test_cli_eval_poses_section(tmp_path):
    from patchrecon.scene import Scene, View

    cams, _ = sphere_rig(32)
    gt = [View(c.name, c.width, c.height, c.K, c.cam_from_world) for c in cams]
    Scene(gt).to_json(tmp_path / "gt.json")
    est = []  # the same cameras in a world scaled by 2 and shifted: errors vanish after the Sim(3) fit
    for v in gt:
        E = v.cam_from_world.copy()
        E[:, 3] = 2 * E[:, 3] - E[:, :3] @ np.array([1.0, 2.0, 3.0]) * 2
        est.append(View(v.name, v.width, v.height, v.K, E))
    Scene(est[:4]).to_json(tmp_path / "est.json")
    out = tmp_path / "poses.json"
    assert cli(["eval", "--sfm", str(tmp_path / "est.json"), "--gt-cameras", str(tmp_path / "gt.json"),
                "--json", str(out)]) == 0
    res = json.loads(out.read_text())["poses"]
    assert res["registered_share"] == pytest.approx(4 / 6) and res["max_rotation_error_deg"] < 1e-6
    assert res["max_center_error"] < 1e-6
    renamed = [View(f"x{v.name}", v.width, v.height, v.K, v.cam_from_world) for v in est]
    Scene(renamed).to_json(tmp_path / "renamed.json")
    assert cli(["eval", "--sfm", str(tmp_path / "renamed.json"),
                "--gt-cameras", str(tmp_path / "gt.json")]) == 1
