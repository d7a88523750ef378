"""View selection: co-visibility score, source ranking, depth ranges, weak-texture fallbacks, the stage."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pycolmap
import pytest

from patchrecon.config import ViewsConfig
from patchrecon.scene import Scene
from patchrecon.synthetic.cameras import look_at as synthetic_look_at
from patchrecon.views import main, select_views
from patchrecon.views.covisibility import covisibility, g_theta, ranked_row, segment_pairs, track_pair_chunks
from patchrecon.views.sparse_model import SparseModel, load_sparse


# -- helpers ---------------------------------------------------------------------------------------------
def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 4) world→camera of a camera at ``center`` looking at ``target`` (world y up)."""
    return synthetic_look_at(center, target, up=np.array([0.0, 1.0, 0.0]))


def ring_model(n: int = 12, radius: float = 5.0, points: np.ndarray | None = None, size=(64, 48),
               f: float = 60.0, seen_by: list[list[int]] | None = None) -> SparseModel:
    """n cameras on a horizontal circle looking at the origin; points seen by all (or by ``seen_by``)."""
    angles = 2 * np.pi * np.arange(n) / n
    centers = radius * np.stack([np.cos(angles), np.zeros(n), np.sin(angles)], axis=1)
    cfw = np.stack([look_at(c, np.zeros(3)) for c in centers])
    K = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1]])
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=float)
    tracks = seen_by if seen_by is not None else [list(range(n))] * len(pts)
    return SparseModel(names=[f"{i:03d}.png" for i in range(n)], K=np.stack([K] * n), cam_from_world=cfw,
                       sizes=np.array([size] * n), points=pts,
                       obs_point=np.repeat(np.arange(len(pts)), [len(t) for t in tracks]).astype(int),
                       obs_image=np.array([i for t in tracks for i in t], dtype=int))


def slow_covisibility(centers, points, obs_point, obs_image, conf):
    """Reference: explicit loops over view pairs and points."""
    n = len(centers)
    score = np.zeros((n, n))
    seen = {(int(p), int(i)) for p, i in zip(obs_point, obs_image, strict=True)}
    for i, j in itertools.permutations(range(n), 2):
        for p in range(len(points)):
            if (p, i) in seen and (p, j) in seen:
                a, b = centers[i] - points[p], centers[j] - points[p]
                cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
                score[i, j] += g_theta(np.degrees(np.arccos(np.clip(cos, -1, 1))), conf.theta0,
                                       conf.sigma1, conf.sigma2)
    return score


def synthetic_workspace(tmp_path, num_points=60, track_length=5, frames=6, width=64, height=48):
    """A workspace with pycolmap's synthetic PINHOLE reconstruction in sparse/ and stand-in images."""
    o = pycolmap.SyntheticDatasetOptions()
    o.num_points3D, o.track_length, o.num_frames_per_rig = num_points, track_length, frames
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_width, o.camera_height = width, height
    o.camera_params = [60.0, 60.0, width / 2, height / 2]
    rec = pycolmap.synthesize_dataset(o)
    (tmp_path / "sparse").mkdir(parents=True)
    rec.write_binary(str(tmp_path / "sparse"))
    (tmp_path / "images").mkdir()
    for im in rec.images.values():
        (tmp_path / "images" / im.name).write_bytes(b"stand-in")
    return tmp_path, rec


# -- the score -------------------------------------------------------------------------------------------
def test_g_theta_piecewise_gaussian():
    g = g_theta(np.array([3.0, 4.0, 5.0, 15.0, 25.0]))
    np.testing.assert_allclose(g, np.exp([-2.0, -0.5, 0.0, -0.5, -2.0]))


def test_score_on_hand_computed_angles():
    # Cameras A, B, C at distance 10 from the origin; B is 5°, C is 15° from A seen from the origin.
    def at(deg):
        return 10 * np.array([np.sin(np.radians(deg)), 0.0, -np.cos(np.radians(deg))])

    centers = np.stack([at(0), at(5), at(15)])
    points = np.zeros((2, 3))
    obs_point = np.array([0, 0, 0, 1, 1])      # point 0 seen by A, B, C; point 1 by A and C
    obs_image = np.array([0, 1, 2, 0, 2])
    score, shared = covisibility(centers, points, obs_point, obs_image, ViewsConfig())
    S = score.toarray()
    assert S[0, 1] == pytest.approx(1.0)                            # G(5°) = 1
    assert S[0, 2] == pytest.approx(2 * np.exp(-0.5))              # 2 × G(15°)
    assert S[1, 2] == pytest.approx(np.exp(-25 / 200))             # G(10°), σ2 = 10
    np.testing.assert_allclose(S, S.T)
    np.testing.assert_array_equal(shared.toarray(), [[0, 1, 2], [1, 0, 1], [2, 1, 0]])


def test_vectorised_score_equals_slow_loop():
    rng = np.random.default_rng(3)
    n, p = 7, 40
    centers, points = rng.normal(size=(n, 3)) * 5, rng.normal(size=(p, 3))
    seen = rng.random((p, n)) < 0.45
    obs_point, obs_image = np.nonzero(seen)
    conf = ViewsConfig()
    score, _ = covisibility(centers, points, obs_point, obs_image, conf)
    slow = slow_covisibility(centers, points, obs_point, obs_image, conf)
    np.testing.assert_allclose(score.toarray(), slow, rtol=1e-10, atol=1e-12)
    assert (slow > 0).sum() > 30                               # the random scene has many co-visible pairs


def test_track_pairs_chunked_like_whole():
    rng = np.random.default_rng(0)
    obs_point = rng.permutation(np.repeat(np.arange(30), rng.integers(1, 7, 30)))
    whole = sorted(zip(*(x.tolist() for x in next(track_pair_chunks(obs_point, 10**9))), strict=True))
    chunks = [pair for a, b in track_pair_chunks(obs_point, 7) for pair in zip(a.tolist(), b.tolist(),
                                                                             strict=True)]
    assert sorted(chunks) == whole
    assert all(obs_point[a] == obs_point[b] and a != b for a, b in whole)
    counts = np.bincount(obs_point)
    assert len(whole) == int((counts * (counts - 1) // 2).sum())
    assert segment_pairs(np.array([2, 0, 2]))[0].tolist() == [0, 2]


def test_ranked_row_orders_best_first_ties_by_index():
    from scipy import sparse

    M = sparse.csr_matrix(np.array([[9.0, 1.0, 3.0, 3.0, 0.0, 0.5]] + [[0.0] * 6] * 5))
    cols, vals = ranked_row(M, 0, 3)
    assert cols.tolist() == [2, 3, 1] and vals.tolist() == [3.0, 3.0, 1.0]   # self and zero excluded
    assert ranked_row(M, 0, 10)[0].tolist() == [2, 3, 1, 5]


# -- selection on a ring -------------------------------------------------------------------------------
def test_textured_ring_uses_covisibility_and_neighbours():
    rng = np.random.default_rng(1)
    model = ring_model(points=rng.uniform(-1, 1, (300, 3)))
    # Each point is seen by 4 consecutive cameras: neighbours share the most points.
    starts = rng.integers(0, 12, 300)
    tracks = [[(s + k) % 12 for k in range(4)] for s in starts]
    model = ring_model(points=model.points, seen_by=tracks)
    scene = select_views(model, ViewsConfig())
    for i, v in enumerate(scene.views):
        assert v.source_kind == "covisibility" and v.range_kind == "sparse"
        assert set(v.sources[:2]) == {(i - 1) % 12, (i + 1) % 12}
        assert v.scores == sorted(v.scores, reverse=True) and i not in v.sources


def test_depth_ranges_contain_true_depths(tmp_path):
    ws, rec = synthetic_workspace(tmp_path, num_points=80)
    model = load_sparse(ws / "sparse")
    assert model.K[0, 0, 2] == pytest.approx(31.5)            # COLMAP 32 → OpenCV pixel centres
    scene = select_views(model, ViewsConfig())
    for im in rec.images.values():
        v = scene.views[scene.index(im.name)]
        E = im.cam_from_world().matrix()
        z = np.array([(E[:, :3] @ rec.points3D[p.point3D_id].xyz + E[:, 3])[2]
                      for p in im.points2D if p.has_point3D()])
        assert v.range_kind == "sparse"
        assert v.depth_min <= z.min() and z.max() <= v.depth_max
        assert 0.6 * z.min() < v.depth_min and v.depth_max < 1.4 * z.max()      # stretch 0.25 + percentiles


def test_weak_texture_falls_back_and_every_view_gets_sources():
    model = ring_model(points=np.zeros((3, 3)))                 # 3 points: starved everywhere
    conf = ViewsConfig()
    scene = select_views(model, conf)
    for i, v in enumerate(scene.views):
        assert v.source_kind == "geometric" and v.range_kind == "scene"
        assert len(v.sources) >= 4 and i not in v.sources
        assert set(v.sources[:2]) == {(i - 1) % 12, (i + 1) % 12}   # 30° apart: the best angle on offer
        assert v.depth_min < 5.0 < v.depth_max                  # the scene centre is 5 away
    assert scene.meta["bounds_kind"] == "cameras"


def test_one_starved_view_alone_falls_back():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1, 1, (200, 3))
    tracks = [[k for k in range(12) if k != 7] for _ in range(200)]
    tracks[:3] = [list(range(12))] * 3                          # view 7 sees only 3 points
    model = ring_model(points=pts, seen_by=tracks)
    scene = select_views(model, ViewsConfig(range_from_sources=False))
    kinds = [(v.source_kind, v.range_kind) for v in scene.views]
    assert kinds[7] == ("geometric", "scene")
    assert all(k == ("covisibility", "sparse") for i, k in enumerate(kinds) if i != 7)
    assert scene.meta["bounds_kind"] == "points" and len(scene.views[7].sources) >= 4
    assert scene.views[7].depth_min < 5.0 < scene.views[7].depth_max
    # By default the sources' points inside view 7 give it a range of its own, close to the others'.
    v7 = select_views(model, ViewsConfig()).views[7]
    assert (v7.source_kind, v7.range_kind) == ("geometric", "sparse")
    assert (v7.depth_min, v7.depth_max) == pytest.approx((scene.views[6].depth_min, scene.views[6].depth_max),
                                                         rel=0.1)


def test_two_views_still_get_each_other():
    scene = select_views(ring_model(n=2, radius=5.0), ViewsConfig())
    assert [v.sources for v in scene.views] == [[1], [0]]


# -- the stage -------------------------------------------------------------------------------------------
def test_stage_writes_scene_export_and_resumes(tmp_path):
    ws, _ = synthetic_workspace(tmp_path / "ws", num_points=300)
    path = main(ViewsConfig(), ws)
    scene = Scene.from_json(path)
    assert len(scene) == 12 and all(len(v.sources) >= 4 for v in scene.views)
    assert sorted((ws / "cams").glob("*_cam.txt"))[-1].name == "00000011_cam.txt"
    names = (ws / "cams" / "image_names.txt").read_text().splitlines()[1:]
    assert names[3] == f"00000003 {scene.views[3].name}"
    assert (ws / "pair.txt").read_text().split()[0] == "12"
    summary = json.loads((ws / "summary.json").read_text())["views"]
    assert summary["views"] == 12 and summary["geometric_sources"] == 0 and "seconds" in summary
    mtime = path.stat().st_mtime_ns
    main(ViewsConfig(), ws)
    assert path.stat().st_mtime_ns == mtime                    # resumed: nothing redone
    main(ViewsConfig(num_sources=3), ws, overwrite=True)
    assert max(len(v.sources) for v in Scene.from_json(path).views) == 3


def test_stage_errors_are_one_line(tmp_path):
    from patchrecon.cli import main as cli

    assert cli(["views", str(tmp_path / "nothing")]) == 1
    ws, _ = synthetic_workspace(tmp_path / "ws")
    next((ws / "images").iterdir()).unlink()
    assert cli(["views", str(ws)]) == 1
    assert not (ws / "scene.json").exists()


@pytest.mark.realdata
def test_dino_gt_cameras_without_points_get_ring_neighbours(tmp_path):
    from tests.conftest import shared_scene

    data = shared_scene("middlebury_dinoSR")
    (tmp_path / "sparse").symlink_to(data / "gt_colmap")
    (tmp_path / "images").symlink_to(data / "images")
    scene = Scene.from_json(main(ViewsConfig(), tmp_path))
    centers = np.stack([v.center for v in scene.views])
    for i, v in enumerate(scene.views):
        assert v.source_kind == "geometric" and v.range_kind == "scene" and len(v.sources) >= 4
        nearest = np.argsort(np.linalg.norm(centers - centers[i], axis=1))[1:3]
        assert v.best_source in nearest.tolist()
        # The dino sits where the optical axes meet, ~0.65 m from every camera.
        centre = np.mean(scene.meta["bounds"], axis=0)
        z = (v.R @ centre + v.t)[2]
        assert v.depth_min < z < v.depth_max and v.depth_max < 2 * v.depth_min


def test_near_end_of_the_range_reaches_the_ground_without_points():
    from patchrecon.views.geometry import ground_near_depths, world_up

    # three cameras 1.5 above a ground z = 0, looking at a wall 10 ahead; sparse points only on the wall
    K = np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    E = np.stack([synthetic_look_at(np.array([x, 0, 1.5]), np.array([x, 10, 1.5])) for x in (-1, 0, 1)])
    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(-5, 5, 300), np.full(300, 10.0), rng.uniform(0, 5, 300)]
    assert np.allclose(world_up(E), [0, 0, 1])
    near = ground_near_depths(np.stack([K] * 3), E, np.array([[640, 480]] * 3), wall)
    # the ground is at the lowest points' height (1st percentile); the bottom image row descends
    # 239.5 / 500 per unit of depth
    height = 1.5 - np.percentile(wall[:, 2], 1)
    assert np.allclose(near, height * 500 / 239.5, rtol=1e-6)
    model = SparseModel(names=["a.png", "b.png", "c.png"], K=np.stack([K] * 3), cam_from_world=E,
                        sizes=np.array([[640, 480]] * 3), points=wall,
                        obs_point=np.tile(np.arange(300), 3), obs_image=np.repeat(np.arange(3), 300))
    plain = select_views(model, ViewsConfig(ground_near=False))
    ground = select_views(model, ViewsConfig(ground_near=True))
    assert all(v.depth_min > 7 for v in plain.views)  # from the wall's points only
    assert all(2.2 < v.depth_min < 2.3 for v in ground.views)  # 2.99 × (1 − 0.25), ≥ far / 10
    assert ground.meta["ground_near_views"] == 3
