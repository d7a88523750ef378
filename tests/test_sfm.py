"""SfM front end: synthetic scenes rendered here (ray-cast boxes with a solid noise texture), bad input,
resuming, known cameras, and real photos (``realdata``)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from scipy.ndimage import map_coordinates

from patchrecon import sfm
from patchrecon.cli import main as cli_main
from patchrecon.config import SfMConfig
from patchrecon.errors import PatchreconError
from patchrecon.evaluation.poses import evaluate_poses
from patchrecon.io.colmap import match_image_names, poses_by_name, read_model
from patchrecon.synthetic.cameras import look_at
from patchrecon.workspace import Workspace

from .conftest import shared_scene

# -- a textured synthetic scene ---------------------------------------------------------------------
BOXES = np.array([  # (min xyz, max xyz), z up: ground, back wall, three blocks
    [-3, -3, -0.2, 3, 3, 0.0], [-3, 2.0, 0.0, 3, 2.2, 2.5], [-0.8, -0.6, 0.0, 0.2, 0.4, 1.0],
    [0.6, 0.2, 0.0, 1.3, 0.9, 0.6], [-2.0, 0.5, 0.0, -1.3, 1.2, 1.5]], dtype=np.float64)
LO, HI = np.array([-3, -3, -0.2]), np.array([3, 3, 2.5])


def raycast(origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Distance along each ray (N, 3) to the nearest box (inf: no hit)."""
    inv = 1.0 / np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    best = np.full(len(dirs), np.inf)
    for b in BOXES:
        t0, t1 = (b[:3] - origin) * inv, (b[3:] - origin) * inv
        near, far = np.minimum(t0, t1).max(1), np.maximum(t0, t1).min(1)
        hit = (far >= near) & (near > 1e-6) & (near < best)
        best = np.where(hit, near, best)
    return best


def box_surface_distance(X: np.ndarray) -> np.ndarray:
    """Distance of points (N, 3) to the nearest box surface."""
    d = []
    for b in BOXES:
        q = np.maximum(b[:3] - X, X - b[3:])  # signed distance of a box
        outside = np.linalg.norm(np.maximum(q, 0), axis=1)
        d.append(np.abs(outside + np.minimum(q.max(1), 0)))
    return np.min(d, axis=0)


def render(K: np.ndarray, E: np.ndarray, w: int, h: int, grids: list[np.ndarray]) -> np.ndarray:
    """Grey image (h, w) uint8 of the boxes textured with 3-octave solid value noise."""
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    R, t = E[:, :3], E[:, 3]
    center = -R.T @ t
    dirs = pix @ np.linalg.inv(K).T @ R
    dist = raycast(center, dirs)
    X = center + dirs * np.where(np.isinf(dist), 0, dist)[:, None]
    uvw = (X - LO) / (HI - LO)
    val = sum(wt * map_coordinates(g, (uvw * (g.shape[0] - 1)).T, order=1, mode="nearest")
              for g, wt in zip(grids, (0.3, 0.4, 0.3), strict=True))
    val = np.where(np.isinf(dist), 0.0, val)
    return np.clip((val - 0.2) / 0.6 * 255, 0, 255).reshape(h, w).astype(np.uint8)


def make_scene(folder: Path, num_views: int = 8, size: tuple[int, int] = (320, 240),
               odd_size: tuple[int, int] | None = (384, 288)) -> dict[str, dict]:
    """Render ``num_views`` photos on an arc into ``folder/images``; view 3 gets ``odd_size``.

    Writes the GT cameras as a COLMAP text model (PINHOLE) to ``folder/gt_colmap``; returns
    name → {"K" (3, 3) OpenCV, "E" (3, 4), "size"}.
    """
    rng = np.random.default_rng(0)
    grids = [rng.random((n, n, n)) for n in (24, 64, 160)]
    (folder / "images").mkdir(parents=True, exist_ok=True)
    views = {}
    for i, a in enumerate(np.radians(np.linspace(-35, 35, num_views))):
        w, h = odd_size if (odd_size and i == 3) else size
        f = 280.0 * w / size[0]
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
        E = look_at(np.array([4.5 * np.sin(a), -4.5 * np.cos(a), 2.0]), np.array([0, 0.3, 0.5]))
        name = f"view{i:02d}.png"
        cv2.imwrite(str(folder / "images" / name), render(K, E, w, h, grids))
        views[name] = {"K": K, "E": E, "size": (w, h)}
    write_gt_model(views, folder / "gt_colmap")
    return views


def write_gt_model(views: dict[str, dict], path: Path, rename=lambda n: n) -> None:
    """COLMAP text model of the views (PINHOLE, COLMAP pixel centres, no points)."""
    rec = pycolmap.Reconstruction()
    for i, (name, v) in enumerate(sorted(views.items()), start=1):
        K, (w, h) = v["K"], v["size"]
        params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=w, height=h, params=params,
                                                        camera_id=i))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=rename(name), camera_id=i, image_id=i),
                                         pycolmap.Rigid3d(v["E"]))
    path.mkdir(parents=True, exist_ok=True)
    rec.write_text(path)


def folder_digest(folder: Path) -> str:
    h = hashlib.sha1()
    for p in sorted(folder.iterdir()):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


def fast_conf(**kw) -> SfMConfig:
    return SfMConfig(num_threads=2, **kw)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("sfm_scene")
    views = make_scene(root)
    (root / "images" / "notes.txt").write_text("not an image")  # ignored
    return root, views


@pytest.fixture(scope="module")
def sfm_run(scene, tmp_path_factory) -> tuple[Path, str]:
    root, _ = scene
    before = folder_digest(root / "images")
    out = tmp_path_factory.mktemp("sfm_out") / "ws"
    sfm.main(fast_conf(), root / "images", out)
    return out, before


# -- SfM on the synthetic scene ---------------------------------------------------------------------
def test_sfm_registers_all_views_with_accurate_poses(scene, sfm_run):
    root, views = scene
    out, _ = sfm_run
    ws = Workspace(out)
    rec = read_model(ws.sparse)
    assert rec.num_reg_images() == 8 and rec.num_points3D() > 500
    assert {c.model_name for c in rec.cameras.values()} == {"PINHOLE"}
    assert sorted(p.name for p in ws.images.iterdir()) == sorted(views)
    err = evaluate_poses(poses_by_name(rec), {n: v["E"] for n, v in views.items()})
    assert err["median_center_error_pct"] < 0.5
    assert err["median_rotation_error_deg"] < 0.3


def test_sfm_workspace_images_match_cameras_and_sizes_differ(sfm_run):
    ws = Workspace(sfm_run[0])
    rec = read_model(ws.sparse)
    widths = {}
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        h, w = cv2.imread(str(ws.images / im.name), cv2.IMREAD_GRAYSCALE).shape
        assert (w, h) == (cam.width, cam.height)
        widths[im.name] = w
    odd = widths.pop("view03.png")  # 384 px wide photo; the others are 320 (undistortion trims a little)
    assert odd > 1.1 * max(widths.values()) and min(widths.values()) > 0.9 * 320


def test_sfm_summary_and_logs(sfm_run):
    ws = Workspace(sfm_run[0])
    s = ws.read_summary()["sfm"]
    assert (s["registered"], s["usable_images"], s["mode"], s["matcher"]) == (8, 8, "sfm", "exhaustive")
    assert s["points"] > 500 and 0 < s["mean_reproj_error"] < 1.0
    assert s["seconds"] > 0 and s["peak_rss_mb"] > 0
    line = sfm.summary_line(s)
    assert line.startswith("registered 8 of 8 images, ") and " px, " in line
    assert any(p.name.startswith("pycolmap.") for p in ws.logs.iterdir())
    assert ws.is_done("sfm") and (ws.stereo / "patch-match.cfg").exists()


def test_sfm_leaves_photos_untouched(scene, sfm_run):
    root, _ = scene
    assert folder_digest(root / "images") == sfm_run[1]


def test_sfm_resume_skips_and_other_inputs_need_overwrite(scene, sfm_run, tmp_path):
    root, _ = scene
    out = sfm_run[0]
    stamp = (Workspace(out).sparse / "points3D.bin").stat().st_mtime_ns
    sfm.main(fast_conf(), root / "images", out)  # same inputs: skipped
    assert (Workspace(out).sparse / "points3D.bin").stat().st_mtime_ns == stamp
    with pytest.raises(PatchreconError, match="--overwrite"):
        sfm.main(fast_conf(max_image_size=200), root / "images", out)


def test_a_second_run_on_the_same_photos_gives_the_same_model(scene, sfm_run, tmp_path):
    """Repeatable runs: images numbered by name (one photo per extraction call, not in the order the
    threads finish) and the verification's RANSAC seeded; before, the ids and the inliers changed from
    run to run and so did the points (templeSR 1237 / 1238)."""
    root, _ = scene
    out, _ = sfm_run
    again = tmp_path / "again"
    sfm.main(fast_conf(), root / "images", again)
    with pycolmap.Database.open(out / ".sfm" / "database.db") as d:
        ids = {im.name: im.image_id for im in d.read_all_images()}
    assert [ids[n] for n in sorted(ids)] == sorted(ids.values())  # numbered in name order
    a, b = read_model(Workspace(out).sparse), read_model(Workspace(again).sparse)
    assert a.num_points3D() == b.num_points3D() > 100
    xyz = [np.array(sorted(p.xyz.tolist() for p in r.points3D.values())) for r in (a, b)]
    assert np.array_equal(xyz[0], xyz[1])
    bins = [(Workspace(w).sparse / "points3D.bin").read_bytes() for w in (out, again)]
    assert bins[0] == bins[1]


def test_sequential_matcher_and_global_mapper(scene, tmp_path):
    root, views = scene
    sfm.main(fast_conf(matcher="sequential", sequential_overlap=3, mapper="global"), root / "images",
             tmp_path / "ws")
    s = Workspace(tmp_path / "ws").read_summary()["sfm"]
    assert (s["matcher"], s["mapper"], s["registered"]) == ("sequential", "global", 8)
    err = evaluate_poses(poses_by_name(read_model(tmp_path / "ws" / "sparse")),
                         {n: v["E"] for n, v in views.items()})
    assert err["median_rotation_error_deg"] < 0.5


def test_auto_matcher_choice():
    from patchrecon.sfm.steps import choose_matcher

    conf = SfMConfig(exhaustive_max_images=10)
    assert [choose_matcher(conf, n, gps) for n, gps in ((10, 0), (11, 0), (11, 6), (11, 5))] == \
        ["exhaustive", "sequential", "spatial", "sequential"]
    with pytest.raises(PatchreconError, match="unknown matcher"):
        choose_matcher(SfMConfig(matcher="fancy"), 5, 0)


@pytest.mark.parametrize("field,value", [("matcher", "fancy"), ("mapper", "magic"), ("camera_model", "FISH")])
def test_unknown_names_fail_before_any_work(scene, tmp_path, field, value):
    root, _ = scene
    with pytest.raises(PatchreconError, match=f"unknown .*'{value}'"):
        sfm.main(fast_conf(**{field: value}), root / "images", tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_interrupted_run_resumes_from_its_database(scene, sfm_run, tmp_path):
    root, _ = scene
    out = tmp_path / "ws"
    shutil.copytree(sfm_run[0], out)
    ws = Workspace(out)
    ws.clear_done("sfm")  # as if killed between installing images/ and marking the stage done
    shutil.rmtree(ws.sparse)
    db = out / ".sfm" / "database.db"
    inode = db.stat().st_ino
    sfm.main(fast_conf(), root / "images", out)
    assert ws.is_done("sfm") and read_model(ws.sparse).num_reg_images() == 8
    assert db.stat().st_ino == inode  # the database was kept, not rebuilt
    assert not (out / ".sfm" / "extracted.db").exists()


def features_by_name(db: Path) -> dict[str, tuple]:
    """Name → (image id, camera model and params, keypoints bytes, descriptors bytes) of a database."""
    with pycolmap.Database.open(db) as d:
        out = {}
        for im in d.read_all_images():
            cam = d.read_camera(im.camera_id)
            keypoints, descriptors = d.read_keypoints(im.image_id), d.read_descriptors(im.image_id).data
            out[im.name] = (im.image_id, cam.model.name, tuple(cam.params), keypoints.tobytes(),
                            descriptors.tobytes())
        return out


def test_an_extraction_interrupted_resumes_from_its_staging_database(scene, sfm_run, tmp_path):
    """Killed while extracting: database.db does not exist yet (it is renamed into place complete),
    the staging database holds some photos; the next try extracts only the others and numbers all of
    them by name: the database the mapper gets is the uninterrupted run's, bit for bit, and so is the
    model up to the mapper's own rare difference (stop 42: once 1514 points against 1564, which 62
    later fresh processes running both paths never repeated, their databases and matches identical)."""
    root, _ = scene
    out = tmp_path / "ws"
    shutil.copytree(sfm_run[0], out)
    ws = Workspace(out)
    ws.clear_done("sfm")
    for path in (ws.sparse, ws.images):
        shutil.rmtree(path)
    scratch = out / ".sfm"
    (scratch / "database.db").unlink()
    names = sorted(p.name for p in (root / "images").glob("*.png"))
    pycolmap.extract_features(scratch / "extracted.db", root / "images", image_names=names[5:2:-1],
                              device=pycolmap.Device.cpu)  # three photos, out of order
    sfm.main(fast_conf(), root / "images", out)
    logs = sorted(ws.logs.glob("pycolmap.*"), key=lambda p: p.stat().st_mtime)
    assert logs[-1].read_text().count("already extracted") == 3
    with pycolmap.Database.open(scratch / "database.db") as d:
        assert [im.name for im in sorted(d.read_all_images(), key=lambda im: im.image_id)] == names
    assert not (scratch / "extracted.db").exists()
    assert features_by_name(scratch / "database.db") == features_by_name(sfm_run[0] / ".sfm" / "database.db")
    resumed, uninterrupted = read_model(ws.sparse), read_model(Workspace(sfm_run[0]).sparse)
    assert resumed.num_reg_images() == uninterrupted.num_reg_images() == 8
    assert abs(resumed.num_points3D() - uninterrupted.num_points3D()) <= 0.05 * uninterrupted.num_points3D()
    err = evaluate_poses(poses_by_name(resumed), poses_by_name(uninterrupted))
    assert err["max_center_error_pct"] < 0.5 and err["max_rotation_error_deg"] < 0.2


def test_the_name_order_copy_carries_cameras_keypoints_and_pose_priors(scene, tmp_path):
    from patchrecon.sfm.steps import copy_in_name_order

    root, _ = scene
    names = sorted(p.name for p in (root / "images").glob("*.png"))[:3]
    src, dst = tmp_path / "src.db", tmp_path / "dst.db"
    for name in reversed(names):  # numbered against the names: c → 1, b → 2, a → 3
        pycolmap.extract_features(src, root / "images", image_names=[name], device=pycolmap.Device.cpu)
    with pycolmap.Database.open(src) as s:
        last = s.read_image_with_name(names[-1])
        prior = pycolmap.PosePrior()
        prior.position = np.array([1.0, 2.0, 3.0])
        prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.WGS84
        prior.corr_data_id = pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, last.camera_id),
                                             last.image_id)
        s.write_pose_prior(prior)
        before = {im.name: (s.read_keypoints(im.image_id), s.read_descriptors(im.image_id).data,
                            s.read_camera(im.camera_id).params) for im in s.read_all_images()}
        assert last.image_id == 1
    copy_in_name_order(src, dst)
    with pycolmap.Database.open(dst) as d:
        images = sorted(d.read_all_images(), key=lambda im: im.image_id)
        numbers = [(im.name, im.image_id, im.camera_id) for im in images]
        assert numbers == [(n, i, i) for i, n in enumerate(names, 1)]
        for im in images:
            keypoints, descriptors, params = before[im.name]
            assert np.array_equal(d.read_keypoints(im.image_id), keypoints)
            assert np.array_equal(d.read_descriptors(im.image_id).data, descriptors)
            assert np.allclose(d.read_camera(im.camera_id).params, params)
        frames = d.read_all_frames()
        assert sorted(f.data_ids.pop().id for f in frames) == [1, 2, 3] and d.num_rigs() == 3
        (copied,) = d.read_all_pose_priors()
        assert copied.corr_data_id.id == 3 and np.allclose(copied.position, [1, 2, 3])


def test_sfm_reuses_sparse_model(scene, sfm_run, tmp_path):
    root, _ = scene
    out = tmp_path / "reuse"
    sfm.main(fast_conf(), root / "images", out, sparse=Path(sfm_run[0]) / ".sfm" / "model")
    s = Workspace(out).read_summary()["sfm"]
    assert (s["mode"], s["registered"]) == ("sparse", 8)
    assert not (out / ".sfm" / "database.db").exists()  # no extraction, no matching


# -- known cameras ----------------------------------------------------------------------------------
def test_known_cameras_triangulate_on_the_surfaces(scene, tmp_path):
    root, views = scene
    out = tmp_path / "known"
    sfm.main(fast_conf(), root / "images", out, cameras=root / "gt_colmap")
    rec = read_model(Workspace(out).sparse)
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    assert len(xyz) > 500
    assert np.median(box_surface_distance(xyz)) < 0.01  # scene is ~6 units wide
    for name, E in poses_by_name(rec).items():  # poses held fixed
        np.testing.assert_allclose(E, views[name]["E"], atol=1e-6)
    assert Workspace(out).read_summary()["sfm"]["mode"] == "known_cameras"


def test_model_image_names_match_photos_by_stem(scene, tmp_path):
    root, views = scene
    write_gt_model(views, tmp_path / "cams_jpg", rename=lambda n: "photos/" + n.replace(".png", ".JPG"))
    sfm.main(fast_conf(), root / "images", tmp_path / "out", sparse=tmp_path / "cams_jpg")  # same matching
    rec = read_model(Workspace(tmp_path / "out").sparse)
    assert sorted(im.name for im in rec.images.values()) == sorted(views)


def test_known_cameras_with_other_names_is_one_line_error(scene, tmp_path):
    root, views = scene
    write_gt_model(views, tmp_path / "cams", rename=lambda n: n.replace("view", "other"))
    with pytest.raises(PatchreconError, match=r"do not match the photos \(0 of 8 match\).*other00.png") as e:
        sfm.main(fast_conf(), root / "images", tmp_path / "out", cameras=tmp_path / "cams")
    assert "\n" not in str(e.value) and "view00.png" in str(e.value)


def test_match_image_names_levels():
    mapping = match_image_names(["a.png", "sub/b.png", "C.jpg", "x.png", "x.jpg"],
                                ["a.png", "b.png", "c.png", "x.tif"])
    assert mapping == {"a.png": "a.png", "sub/b.png": "b.png", "C.jpg": "c.png"}  # x.* is ambiguous


# -- bad input --------------------------------------------------------------------------------------
def _cli_error(capsys, args: list[str]) -> str:
    """Run the CLI, expect exit code 1 and output ending with exactly one (unwrapped) error line."""
    capsys.readouterr()
    assert cli_main(args) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[-1].startswith("error: ") and sum("error" in ln for ln in lines) == 1, lines
    return lines[-1]


def test_missing_and_empty_folders(tmp_path, capsys):
    assert "does not exist" in _cli_error(capsys, ["sfm", str(tmp_path / "nope"), str(tmp_path / "o")])
    (tmp_path / "empty").mkdir()
    assert "no images" in _cli_error(capsys, ["sfm", str(tmp_path / "empty"), str(tmp_path / "o")])
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "K.txt").write_text("1 0 0")
    assert "no images" in _cli_error(capsys, ["sfm", str(tmp_path / "docs"), str(tmp_path / "o")])
    (tmp_path / "docs" / "day 1").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "docs" / "day 1" / f"{i}.png"), np.zeros((8, 8), np.uint8))
    err = _cli_error(capsys, ["sfm", str(tmp_path / "docs"), str(tmp_path / "o")])
    assert "no images" in err and "its subfolders hold images: day 1 (3). Pass one of them" in err, err


def test_corrupt_images_are_skipped_and_too_few_is_an_error(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(1)
    for i in range(2):
        cv2.imwrite(str(imgs / f"ok{i}.png"), (rng.random((64, 64)) * 255).astype(np.uint8))
    (imgs / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    cv2.imwrite(str(imgs / "cut.jpg"), (rng.random((64, 64)) * 255).astype(np.uint8))
    data = (imgs / "cut.jpg").read_bytes()
    (imgs / "cut.jpg").write_bytes(data[:int(0.7 * len(data))])
    data = (imgs / "ok0.png").read_bytes()
    (imgs / "cut.png").write_bytes(data[:int(0.7 * len(data))])  # libpng would decode its first rows
    photos = sfm.collect_photos(imgs, min_images=1)
    assert photos.names == ["ok0.png", "ok1.png"]
    assert photos.skipped == {"broken.jpg": "unreadable", "cut.jpg": "truncated JPEG",
                              "cut.png": "truncated PNG"}
    err = _cli_error(capsys, ["sfm", str(imgs), str(tmp_path / "o")])
    assert "2 usable image(s)" in err and "at least 3" in err


def test_unrelated_photos_register_too_few_and_point_to_cameras(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(2)
    for i in range(3):  # three unrelated noise images: nothing to match
        noise = cv2.GaussianBlur((rng.random((160, 200)) * 255).astype(np.uint8), (0, 0), 1.5)
        cv2.imwrite(str(imgs / f"n{i}.png"), noise)
    err = _cli_error(capsys, ["sfm", str(imgs), str(tmp_path / "o")])
    assert "registered 0 of 3 images" in err and "--cameras" in err


def test_single_camera_needs_one_size(scene, tmp_path):
    root, _ = scene
    with pytest.raises(PatchreconError, match="--single-camera needs photos of one size"):
        sfm.main(fast_conf(single_camera=True), root / "images", tmp_path / "o")


def test_output_inside_photos_is_refused_and_foreign_workspace_kept(scene, tmp_path):
    root, _ = scene
    with pytest.raises(PatchreconError, match="SfM rewrites"):
        sfm.main(fast_conf(), root / "images", root)  # OUT/images would be the photos themselves
    foreign = tmp_path / "foreign"
    (foreign / "sparse").mkdir(parents=True)
    (foreign / "sparse" / "keep.txt").write_text("x")
    with pytest.raises(PatchreconError, match="--overwrite"):
        sfm.main(fast_conf(), root / "images", foreign)
    assert (foreign / "sparse" / "keep.txt").exists()


def test_known_cameras_are_rescaled_to_the_photos_or_refused(scene):
    from patchrecon.sfm.known import fit_cameras_to_photos

    root, views = scene
    photos = sfm.collect_photos(root / "images")
    rec = read_model(root / "gt_colmap")
    cam = rec.cameras[rec.find_image_with_name("view00.png").camera_id]
    cam.rescale(640, 480)
    fit_cameras_to_photos(rec, photos)
    assert (cam.width, cam.height) == (320, 240) and cam.focal_length_x == pytest.approx(280.0)
    cam.rescale(320, 200)  # other aspect ratio: not these photos' camera
    with pytest.raises(PatchreconError, match="view00.png is 320x200 but the photo is 320x240"):
        fit_cameras_to_photos(rec, photos)


def test_a_sparse_model_of_other_images_is_refused_in_one_line(scene, tmp_path):
    """An undistorted model (a workspace's sparse/: PINHOLE crops) given with the original photos made
    pycolmap's undistortion abort the process; now its cameras are checked against the photos first."""
    root, _ = scene
    rec = read_model(root / "gt_colmap")
    for cam in rec.cameras.values():
        cam.rescale(314, 229)  # a crop of 320x240: another aspect ratio
    (tmp_path / "crop").mkdir()
    rec.write(str(tmp_path / "crop"))
    said = r"camera in the SfM model of view\d+.png is 314x229 but the photo is 320x240: .*images/"
    with pytest.raises(PatchreconError, match=said):
        sfm.main(fast_conf(), root / "images", tmp_path / "o", sparse=tmp_path / "crop")


def test_cameras_and_sparse_together_is_an_error(scene, tmp_path):
    root, _ = scene
    with pytest.raises(PatchreconError, match="not both"):
        sfm.main(fast_conf(), root / "images", tmp_path / "o", cameras=root / "gt_colmap",
                 sparse=root / "gt_colmap")


# -- real photos ------------------------------------------------------------------------------------
def _gt_poses(scene_dir: Path) -> dict:
    return poses_by_name(read_model(scene_dir / "gt_colmap"))


@pytest.mark.slow  # 12.5 s; SfM on real photos stays in the default suite with dinoSR
@pytest.mark.realdata
def test_templeSR_registers_most_views(tmp_path):
    scene_dir = shared_scene("middlebury_templeSR")
    sfm.main(fast_conf(), scene_dir / "images", tmp_path / "ws")
    rec = read_model(Workspace(tmp_path / "ws").sparse)
    assert rec.num_reg_images() >= 12
    err = evaluate_poses(poses_by_name(rec), _gt_poses(scene_dir))
    assert err["median_rotation_error_deg"] < 3.0


@pytest.mark.realdata
def test_dinoSR_with_known_cameras_has_enough_points(tmp_path):
    scene_dir = shared_scene("middlebury_dinoSR")
    sfm.main(fast_conf(), scene_dir / "images", tmp_path / "ws", cameras=scene_dir / "gt_colmap")
    s = json.loads((tmp_path / "ws" / "summary.json").read_text())["sfm"]
    assert s["registered"] == 16 and s["points"] >= 500


@pytest.mark.realdata
@pytest.mark.slow
def test_fountain_registers_all_with_accurate_poses(tmp_path):
    scene_dir = shared_scene("strecha_fountain_p11")
    sfm.main(fast_conf(), scene_dir / "images", tmp_path / "ws")  # K.txt among the photos is ignored
    rec = read_model(Workspace(tmp_path / "ws").sparse)
    err = evaluate_poses(poses_by_name(rec), _gt_poses(scene_dir))
    assert err["registered"] == 11
    assert err["median_center_error_pct"] <= 0.1
    assert err["median_rotation_error_deg"] <= 1.0
