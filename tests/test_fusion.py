"""Geometric-consistency fusion on exact (analytic) depth maps of a plane and spheres."""

import importlib.util
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from patchrecon import fusion
from patchrecon.cli import main as cli_main
from patchrecon.config import FusionConfig
from patchrecon.errors import PatchreconError
from patchrecon.io.pfm import read_pfm, write_pfm
from patchrecon.io.ply import read_ply
from patchrecon.normals import normals_from_depth

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_fusion", REPO / "pipelines" / "bench_fusion.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


@pytest.fixture
def log_records():
    """Records of the package logger (it may not propagate to the root logger)."""
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("patchrecon")
    logger.addHandler(handler)
    yield records
    logger.removeHandler(handler)


def _plane(tmp_path, **kw):
    return bench.make_workspace(tmp_path / "ws", 6, 80, 60, arc=40, spheres=(), **kw)


def _fuse(ws, **kw):
    """Per-pixel fusion by default here (no merging, no outlier removal): one point per kept pixel."""
    kw = {"merge": False, "outlier_neighbors": 0, **kw}
    path = fusion.main(FusionConfig(**kw), ws.root, overwrite=True)
    return read_ply(path), ws.read_summary()["fuse"]


def test_exact_plane_is_fused_onto_the_plane(tmp_path):
    ws = _plane(tmp_path)
    cloud, info = _fuse(ws, min_consistent_views=2)
    err = bench.surface_distance(cloud["xyz"], ())
    assert info["points"] / (6 * 80 * 60) >= 0.9  # observed 0.93
    assert err.max() < 1e-3 and np.median(err) < 2e-4  # pixel footprint ≈ 0.04
    assert cloud["normals"][:, 2].min() > 0.99  # world up, toward the cameras
    expected = bench.texture(cloud["xyz"][None])[0][:, ::-1]  # BGR → RGB
    # colours are averaged over the agreeing views, sampled bilinearly in the sources: on this
    # texture (checks 3 px wide) that blurs them by a median 14 grey levels (observed)
    assert np.median(np.abs(cloud["colors"].astype(int) - expected).max(1)) <= 16
    assert info["views_fused"] == 6 and info["views_missing"] == []


def test_spheres_points_on_surface_with_outward_normals(tmp_path):
    ws = bench.make_workspace(tmp_path / "ws", 6, 80, 60, arc=40)
    cloud, info = _fuse(ws, min_consistent_views=2)
    err = bench.surface_distance(cloud["xyz"])
    # Bilinear sampling across occlusion edges leaves a few points within max_depth_error
    # (observed p90 5e-4, p99 3e-3, max 1.3e-2 at depth ~3).
    assert np.median(err) < 2e-4 and np.quantile(err, 0.9) < 1e-3 and np.quantile(err, 0.99) < 5e-3
    cx, cy, cz, r = bench.SPHERES[0]
    radial = cloud["xyz"] - [cx, cy, cz]
    on = np.abs(np.linalg.norm(radial, axis=1) - r) < 1e-3
    assert on.sum() > 300
    cos = np.sum(cloud["normals"][on] * radial[on], 1) / r
    assert np.median(cos) > 0.98


def test_corrupted_depth_map_loses_its_points(tmp_path):
    ws = _plane(tmp_path)
    path = ws.depth_path("view_002")
    write_pfm(path, read_pfm(path) * 1.03)  # 3 % off: beyond max_depth_error = 1 %
    _, info = _fuse(ws, min_consistent_views=2)
    shares = info["kept_share"]
    assert shares["view_002"] < 0.01
    assert min(v for k, v in shares.items() if k != "view_002") > 0.75


@pytest.mark.parametrize("key,values", [("min_consistent_views", (1, 2, 3, 4, 5)),
                                        ("max_depth_error", (0.02, 0.01, 0.005, 0.002)),
                                        ("max_reproj_error", (1.0, 0.1, 0.03, 0.01))])
def test_stricter_thresholds_keep_fewer_points(tmp_path, key, values):
    ws = _plane(tmp_path, noise=0.003)
    counts = [_fuse(ws, **{"min_consistent_views": 2, key: v})[1]["points"] for v in values]
    assert all(a > b for a, b in zip(counts, counts[1:], strict=False)), counts


def test_missing_depth_maps_warn_and_the_rest_is_fused(tmp_path, log_records):
    ws = _plane(tmp_path)
    os.remove(ws.depth_path("view_003"))
    cloud, info = _fuse(ws, min_consistent_views=2)
    assert info["views_missing"] == ["view_003"] and info["views_fused"] == 5
    assert "view_003" not in info["kept_share"] and info["points"] > 0.8 * 5 * 80 * 60
    assert bench.surface_distance(cloud["xyz"], ()).max() < 1e-3
    warned = [r.getMessage() for r in log_records if r.levelno == logging.WARNING]
    assert any("missing" in m and "view_003" in m for m in warned)
    for stem in [f"view_{i:03d}" for i in range(6) if i != 3]:
        os.remove(ws.depth_path(stem))
    with pytest.raises(PatchreconError, match="no depth maps"):
        fusion.main(FusionConfig(), ws.root, overwrite=True)


def test_confidence_threshold_is_respected(tmp_path, log_records):
    ws = _plane(tmp_path)
    base = _fuse(ws, min_consistent_views=2)[1]["kept_share"]["view_000"]
    conf = read_pfm(ws.conf_path("view_000"))
    conf[:, :40] = 0.3  # left half below the threshold
    write_pfm(ws.conf_path("view_000"), conf)
    half = _fuse(ws, min_consistent_views=2, conf_threshold=0.5)[1]["kept_share"]
    assert 0.25 < half["view_000"] <= 0.5 and half["view_000"] < base - 0.3
    assert _fuse(ws, min_consistent_views=2, conf_threshold=0.2)[1]["kept_share"]["view_000"] == base
    assert _fuse(ws, min_consistent_views=2, conf_threshold=0.95)[1]["points"] == 0
    os.remove(ws.conf_path("view_000"))  # missing → confidence 1, said once
    info = _fuse(ws, min_consistent_views=2)[1]
    assert info["kept_share"]["view_000"] == base and info["views_without_confidence"] == ["view_000"]
    warned = [r.getMessage() for r in log_records if "confidence" in r.getMessage()]
    assert len(warned) == 1 and "view_000" in warned[0]


def test_depth_maps_smaller_than_the_images(tmp_path):
    ws = _plane(tmp_path, depth_scale=0.5)
    assert read_pfm(ws.depth_path("view_000")).shape == (30, 40)
    cloud, info = _fuse(ws, min_consistent_views=2)
    assert info["points"] / (6 * 40 * 30) > 0.85
    assert bench.surface_distance(cloud["xyz"], ()).max() < 2e-3


def test_resume_and_cli(tmp_path):
    ws = _plane(tmp_path)
    assert cli_main(["fuse", str(ws.root), "--min-consistent-views", "2", "--max-reproj-error", "1",
                     "--max-depth-error", "0.01", "--conf-threshold", "0.5"]) == 0
    info = ws.read_summary()["fuse"]
    # merged by default: one point per surface element, ~ the 80x60 pixels of the plane seen by all
    assert info["thresholds"]["min_consistent_views"] == 2 and 5000 < info["points"] < 8000
    assert {"seconds", "peak_rss_mb", "kept_share", "views_fused"} <= set(info)
    stamp = ws.fused_ply.stat().st_mtime_ns
    assert fusion.main(FusionConfig(), ws.root) == ws.fused_ply  # finished: skipped
    assert ws.fused_ply.stat().st_mtime_ns == stamp and ws.is_done("fuse")
    assert cli_main(["fuse", str(tmp_path / "nowhere")]) == 1


def test_normals_from_depth_of_a_tilted_plane():
    K = np.array([[70.0, 0, 39.5], [0, 70, 29.5], [0, 0, 1]])
    E = bench.look_at(np.array([2.0, 1.0, 2.5]), np.array([0.0, 0.0, 0.0]))
    depth, _ = bench.render_depth(K, E, 80, 60, ())
    n = normals_from_depth(depth, K)
    expected = E[:, :3] @ [0.0, 0.0, 1.0]  # world up in the camera frame: faces the camera
    cos = n.reshape(-1, 3) @ expected
    assert cos.min() > 0.99999
    jump = depth.copy()
    jump[:, 40:] *= 1.5
    nj = normals_from_depth(jump, K)
    assert not nj[:, 39:41].any() and (np.linalg.norm(nj[:, :38], axis=-1) > 0.999).all()
    hole = depth.copy()
    hole[10, 10] = 0
    assert not normals_from_depth(hole, K)[10, 10].any() and not normals_from_depth(hole, K)[10, 11].any()


def test_averaged_tangents_make_noisy_normals_usable():
    K = np.array([[300.0, 0, 159.5], [0, 300, 119.5], [0, 0, 1]])
    E = bench.look_at(np.array([2.0, 1.0, 2.5]), np.array([0.0, 0.0, 0.0]))
    depth, _ = bench.render_depth(K, E, 320, 240, ())
    noisy = depth * (1 + 0.003 * np.random.default_rng(0).standard_normal(depth.shape)).astype(np.float32)
    up = E[:, :3] @ [0.0, 0.0, 1.0]

    def median_error(n):
        return np.degrees(np.median(np.arccos(np.clip(n.reshape(-1, 3) @ up, -1, 1))))

    raw = median_error(normals_from_depth(noisy, K, step=2))
    averaged = median_error(normals_from_depth(noisy, K, step=3, smooth=3))
    assert raw > 10 and averaged < 2, (raw, averaged)  # observed 13° and 0.7°
    assert median_error(normals_from_depth(depth, K, step=3, smooth=3)) < 0.01  # exact without noise


def _default_fuse(ws, **kw):
    path = fusion.main(FusionConfig(**kw), ws.root, overwrite=True)
    return read_ply(path), ws.read_summary()["fuse"]


def test_adaptive_rule_follows_the_views_that_see_a_point(tmp_path):
    # 3 views on a 40° arc: every point is seen by ≤ 2 sources → the rule asks for 2, like N2 = 2
    sparse = bench.make_workspace(tmp_path / "sparse", 3, 80, 60, arc=40, spheres=())
    adaptive = _default_fuse(sparse, merge=False, outlier_neighbors=0)[1]
    fixed2 = _fuse(sparse, min_consistent_views=2)[1]
    fixed4 = _fuse(sparse, min_consistent_views=4)[1]
    assert fixed4["points"] == 0 and adaptive["points"] == fixed2["points"] > 0.5 * 3 * 80 * 60
    # 12 views on a 40° arc, 10 sources each: the centre of the plane is seen by all 10 → N2 = 3;
    # corrupting 8 of a reference's sources by 3 % leaves 2 agreeing: N2 = 2 would keep it
    dense = bench.make_workspace(tmp_path / "dense", 12, 80, 60, arc=40, spheres=())
    from patchrecon.scene import Scene

    scene = Scene.from_json(dense.scene_json)
    for s in scene.views[0].sources[2:10]:
        p = dense.depth_path(scene.views[s].stem)
        write_pfm(p, read_pfm(p) * 1.03)
    shares = {n: _fuse(dense, min_consistent_views=n)[1]["kept_share"]["view_000"] for n in (2, 3)}
    share = _default_fuse(dense, merge=False, outlier_neighbors=0)[1]["kept_share"]["view_000"]
    # kept only near the image border, where fewer sources see the plane
    assert shares[2] > 0.5 and shares[3] < 0.05 and share < 0.4 * shares[2], (shares, share)


def test_merge_gives_one_point_per_surface_element(tmp_path):
    ws = bench.make_workspace(tmp_path / "ws", 10, 80, 60, arc=40, spheres=(), noise=0.001)
    per_pixel, info_pp = _fuse(ws, min_consistent_views=2)
    merged, info = _default_fuse(ws, min_consistent_views=2, outlier_neighbors=0)
    assert info["points"] < 0.3 * info_pp["points"], (info["points"], info_pp["points"])  # 10 copies → ~1
    assert merged["views"] is not None and merged["views"].min() >= 3 and np.median(merged["views"]) >= 5
    err = bench.surface_distance(merged["xyz"], ())
    assert np.median(err) < 1e-3  # observed 4e-4 (depth noise σ ≈ 3e-3, averaged over the views)
    # the union of the views is still covered: every per-pixel point has a merged one within 2 footprints
    from scipy.spatial import cKDTree

    near = per_pixel["xyz"][np.linalg.norm(per_pixel["xyz"], axis=1) < 1.5]  # footprint ≈ 0.04 there
    gap, _ = cKDTree(merged["xyz"]).query(near)
    assert np.quantile(gap, 0.99) < 0.08, np.quantile(gap, 0.99)
    voxel = 0.05
    vox, info_v = _default_fuse(ws, min_consistent_views=2, outlier_neighbors=0, voxel_size=voxel)
    nearest, _ = cKDTree(vox["xyz"]).query(vox["xyz"], k=2)
    assert nearest[:, 1].min() >= voxel and info_v["points_after_voxel"] == info_v["points"]
    assert vox["views"].sum() >= merged["views"].sum() * 0.5  # support is summed, not dropped wholesale


def test_outlier_removal_drops_stray_points_and_reports_them(tmp_path):
    from patchrecon.fusion.merge import Cloud, remove_outliers

    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.linspace(0, 1, 100), np.linspace(0, 1, 100)), -1).reshape(-1, 2)
    surface = np.c_[g, np.zeros(len(g))]
    strays = np.c_[rng.uniform(-1, 2, (50, 2)), rng.uniform(0.3, 2, 50)]
    xyz = np.r_[surface, strays]
    cloud = Cloud(xyz, np.zeros((len(xyz), 3), np.float32), np.zeros((len(xyz), 3), np.float32),
                  np.ones(len(xyz), np.int32))
    kept, removed = remove_outliers(cloud, 16, 3.0)
    assert np.abs(kept.xyz[:, 2]).max() < 1e-9  # every stray point is gone
    assert removed >= 50 and removed < 50 + 0.02 * len(surface)  # and almost no surface point
    ws = _plane(tmp_path)
    info = _default_fuse(ws, min_consistent_views=2)[1]
    assert info["outliers_removed"] == info["points_after_voxel"] - info["points"]


def test_visibility_rule_needs_a_share_of_the_views_that_see_the_point():
    from patchrecon.fusion.geometry import RoundTrip
    from patchrecon.fusion.rules import dynamic, visibility

    def trips(seen, agree):  # one pixel per column: sources that see it, sources that agree
        n = len(seen)
        out = []
        for s in range(10):
            good = np.array([s < a for a in agree])
            sees = np.array([s < k for k in seen])
            err = np.where(good, 0.2, np.inf).astype(np.float32)
            out.append(RoundTrip(good, np.ones(n, np.float32), err, err * 0.01, np.zeros(n, np.int64),
                                 np.zeros((2, n), np.float32), np.ones(n, np.float32), sees))
        return out

    conf = FusionConfig(adaptive_share=0.4)  # 10 seen → 4, 7 → 3, 5 → 2
    keep, agree = visibility(trips([10, 10, 5, 5, 2, 7, 7], [4, 3, 2, 1, 2, 3, 2]), conf)
    assert keep.tolist() == [True, False, True, False, True, True, False]
    assert agree.sum(0).tolist() == [4, 3, 2, 1, 2, 3, 2]
    # share 0.25: 10 seen → 3, 8 → 2, 9 → 3
    keep, _ = visibility(trips([10, 10, 8, 9], [3, 2, 2, 2]), FusionConfig(adaptive_share=0.25))
    assert keep.tolist() == [True, False, True, False]
    # dynamic: 2 views at 0.2 px pass (within 2/4 of 1 px); 2 views at 0.7 px do not, 4 do
    t = trips([10] * 3, [2, 2, 4])
    for r in t:
        r.reproj[1:] = np.where(r.good[1:], 0.7, np.inf)
    assert dynamic(t, conf)[0].tolist() == [True, False, True]


def test_visibility_rule_weighs_agreement_by_triangulation_angle():
    from patchrecon.fusion.geometry import RoundTrip
    from patchrecon.fusion.rules import visibility

    def trips(angles, agree, seen=None):  # S sources × N pixels
        angles, agree = np.asarray(angles, np.float32), np.asarray(agree, bool)
        seen = agree if seen is None else np.asarray(seen, bool)
        n = angles.shape[1]
        z = np.zeros(n, np.float32)
        return [RoundTrip(g, z + 1, z, z, np.zeros(n, np.int64), np.zeros((2, n), np.float32), z + 1, s, a)
                for a, g, s in zip(angles, agree, seen, strict=True)]

    conf = FusionConfig(adaptive_share=0.4, adaptive_angle=15, adaptive_seen_angle=40)
    # 8 sources see pixel 0 at 30°, 8 at 6° (each 0.4 of a view): need 4 → 4 agreeing wide ones pass,
    # 4 agreeing narrow ones (1.6 views) do not; all 8 narrow ones agreeing (3.2) is all the evidence
    # those sources can give, so it passes
    ang = np.array([[30.0, 6.0, 6.0]] * 8)
    agree = np.array([[k < 4, k < 4, True] for k in range(8)])
    seen = np.ones((8, 3), bool)
    assert visibility(trips(ang, agree, seen), conf)[0].tolist() == [True, False, True]
    # the same 8 sources at 60°: beyond the seen angle they do not raise N2, so 2 agreeing suffice
    ang = np.full((8, 2), 60.0)
    agree = np.array([[k < 2, k < 1] for k in range(8)])
    assert visibility(trips(ang, agree, np.ones((8, 2), bool)), conf)[0].tolist() == [True, False]
    # only two narrow sources exist (3 photos 9° apart): both agreeing is all the evidence there is
    ang = np.full((2, 2), 9.0)
    agree = np.array([[True, True], [True, False]])
    assert visibility(trips(ang, agree, np.ones((2, 2), bool)), conf)[0].tolist() == [True, False]


def test_validated_depth_maps_are_the_kept_pixels_with_their_support(tmp_path):
    from patchrecon.fusion.store import MapStore
    from patchrecon.scene import Scene

    ws = bench.make_workspace(tmp_path / "ws", 6, 80, 60, arc=40, spheres=(), noise=0.002)
    scene = Scene.from_json(ws.scene_json)
    store = MapStore(ws, scene)
    conf = FusionConfig(min_consistent_views=2)
    depth, views = fusion.validated_depth(store, 0, scene.views[0].sources, conf)
    gt, _ = bench.render_depth(scene.views[0].K, scene.views[0].cam_from_world, 80, 60, ())
    kept = depth > 0
    assert kept.mean() > 0.8 and (views[kept] >= 3).all() and (views[~kept] == 0).all()
    raw = np.abs(read_pfm(ws.depth_path("view_000"))[kept] / gt[kept] - 1)
    fused = np.abs(depth[kept] / gt[kept] - 1)
    assert np.median(fused) < 0.7 * np.median(raw)  # averaged over the agreeing views
    # the depth-only path (no colours, normals, marks) is fusion's own verdict, depth for depth
    cloud, full = fusion.fuse_view(store, 0, scene.views[0].sources, conf)
    z = (cloud.xyz @ scene.views[0].R.T + scene.views[0].t)[:, 2]
    np.testing.assert_array_equal(kept.ravel(), full)
    np.testing.assert_array_equal(depth.ravel()[full], z.astype(np.float32))
    np.testing.assert_array_equal(views.ravel()[full], cloud.views)


def test_black_pixels_carry_no_signal_and_are_not_fused(tmp_path):
    import cv2

    from patchrecon.fusion.store import MapStore
    from patchrecon.scene import Scene

    ws = _plane(tmp_path)
    path = ws.images / "view_000.png"
    img = cv2.imread(str(path))
    img[:, :40] = 0  # the left half of the reference is underexposed: pure black
    img[:, 40:44] = 10  # and a dim band beside it, above 2 grey levels but not above 16
    cv2.imwrite(str(path), img)
    scene = Scene.from_json(ws.scene_json)
    kept = {lvl: fusion.fuse_view(MapStore(ws, scene), 0, scene.views[0].sources,
                                  FusionConfig(min_consistent_views=2, min_signal=lvl))[1].reshape(60, 80)
            for lvl in (0, 2, 16)}
    assert kept[0][:, :40].mean() > 0.85  # the depth maps are fine there: without the rule it is fused
    assert not kept[2][:, :40].any() and (kept[2][:, 40:] == kept[0][:, 40:]).all()  # the pixel's own level
    assert not kept[16][:, :44].any() and (kept[16][:, 44:] == kept[0][:, 44:]).all()

def test_round_trip_limit_is_an_angle_so_a_telephoto_keeps_what_a_normal_lens_keeps(tmp_path):
    from patchrecon.fusion.store import MapStore
    from patchrecon.scene import Scene

    kept, err = {}, {}
    for focal in (0.9, 4.5):  # the same relative depth noise, a 58° lens and a telephoto (dinoSR: 5.2)
        ws = bench.make_workspace(tmp_path / f"f{focal}", 6, 80, 60, arc=120, spheres=(), noise=0.005,
                                  focal=focal)
        scene = Scene.from_json(ws.scene_json)
        for scale in (False, True):
            conf = FusionConfig(min_consistent_views=2, reproj_focal_scale=scale)
            cloud, mask = fusion.fuse_view(MapStore(ws, scene), 0, scene.views[0].sources, conf)
            kept[focal, scale] = mask.mean()
            err[focal, scale] = np.median(bench.surface_distance(cloud.xyz, ()))
    assert kept[0.9, False] == kept[0.9, True]  # f < W: the limit stays 1 px
    # at a fixed 1 px the telephoto loses pixels a 58° lens keeps (observed 0.57 vs 0.82); scaled to
    # the same angle (4.5 px) it keeps nearly as much (0.73), and its points are no less accurate
    assert kept[4.5, False] < kept[0.9, True] - 0.15 and kept[4.5, True] > kept[4.5, False] + 0.1
    assert err[4.5, True] < 1.1 * err[4.5, False]


def test_points_on_a_dark_backdrop_are_carved_when_the_photos_have_one(tmp_path):
    import cv2

    from patchrecon.evaluation.masks import project_pixels
    from patchrecon.scene import Scene

    def darken(ws, columns):
        for path in ws.images.iterdir():
            img = cv2.imread(str(path))
            img[:, :columns] = 0  # the black cloth: the left of every photo
            cv2.imwrite(str(path), img)

    ws = _plane(tmp_path, noise=0.002)
    darken(ws, 32)  # 40 % of every photo
    keep, keep_info = _fuse(ws, min_consistent_views=2, backdrop="keep")
    carve, info = _fuse(ws, min_consistent_views=2)
    assert not keep_info["backdrop"]["carving"] and info["backdrop"] == {
        "mode": "auto", "dark_share": 0.4, "carving": True}
    views = Scene.from_json(ws.scene_json).views

    def on_backdrop(xyz, margin=3):
        hit = np.zeros(len(xyz), bool)
        for v in views:
            inside, _, col, _ = project_pixels(xyz, v, v.height, v.width)
            hit |= inside & (col < 32 - margin)  # deep inside the black columns
        return hit

    lands = on_backdrop(keep["xyz"])
    assert lands.mean() > 0.05  # lit pixels of one photo fall on another's cloth (observed 0.08)
    assert not on_backdrop(carve["xyz"]).any() and info["backdrop_carved"] > 0
    assert len(carve["xyz"]) >= (~lands).sum()  # nothing else is removed (the edge band stays)
    # a few dark pixels are not a backdrop: nothing is carved
    ws2 = _plane(tmp_path / "b", noise=0.002)
    darken(ws2, 8)
    _, info2 = _fuse(ws2, min_consistent_views=2)
    assert not info2["backdrop"]["carving"] and info2["backdrop_carved"] == 0


def test_unknown_backdrop_mode_is_one_line(tmp_path):
    with pytest.raises(PatchreconError, match="fusion.backdrop must be one of auto, carve, keep"):
        _fuse(_plane(tmp_path), backdrop="off")
