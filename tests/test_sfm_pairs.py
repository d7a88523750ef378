"""Known-camera matching: frustum pair selection (sfm/pairs.py), epipolar candidate windows and
matches (sfm/epipolar.py), and the known-camera path with both modes on a small rendered scene."""

from __future__ import annotations

import numpy as np
import pytest

from patchrecon import sfm
from patchrecon.errors import PatchreconError
from patchrecon.io.colmap import read_model
from patchrecon.sfm.epipolar import _features, band_candidates, epipolar_matches
from patchrecon.sfm.pairs import (
    axis_angles,
    frustum_pairs,
    frustum_samples,
    ring_cameras,
    scene_depths,
    select_pairs,
    shared_share,
)
from patchrecon.synthetic.cameras import look_at
from patchrecon.workspace import Workspace

from .test_sfm import box_surface_distance, fast_conf, make_scene

K640 = np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])  # 65° horizontal field of view


def cams(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(poses)
    return np.tile(K640, (n, 1, 1)), poses, np.tile([640.0, 480.0], (n, 1))


def strip_cameras(n: int) -> np.ndarray:
    """n cameras 1 apart on the x axis, all looking along +y."""
    return np.stack([look_at(np.array([x, 0.0, 0.0]), np.array([x, 1.0, 0.0])) for x in range(n)])


def as_set(pairs: np.ndarray) -> set[tuple[int, int]]:
    return {(int(a), int(b)) for a, b in pairs}


# -- frustum pairs ----------------------------------------------------------------------------------
def test_ring_pairs_neighbours_not_opposite():
    """12 cameras 30° apart on a ring looking at its centre: the two neighbours on each side (30°,
    60°) are paired, cameras 90° or more apart (the opposite one above all) are not."""
    K, E, sizes = cams(ring_cameras(12, radius=3.0))
    np.testing.assert_allclose(axis_angles(E)[0], [0, 30, 60, 90, 120, 150, 180, 150, 120, 90, 60, 30],
                               atol=1e-6)
    pairs = as_set(frustum_pairs(K, E, sizes, max_angle=65.0, min_overlap=0.1, max_per_image=0))
    assert pairs == {tuple(sorted((i, (i + d) % 12))) for i in range(12) for d in (1, 2)}
    assert len(pairs) == 24 and (0, 6) not in pairs and (0, 3) not in pairs


def test_ring_pairs_per_image_limit_keeps_the_closest():
    K, E, sizes = cams(ring_cameras(12, radius=3.0))
    pairs = as_set(frustum_pairs(K, E, sizes, max_angle=65.0, min_overlap=0.1, max_per_image=2))
    assert pairs == {tuple(sorted((i, (i + 1) % 12))) for i in range(12)}  # 30° beats 60°


def test_ring_share_falls_with_angle_but_opposite_sees_the_volume():
    K, E, sizes = cams(ring_cameras(12, radius=3.0))
    share = shared_share(K, E, sizes, frustum_samples(K, E, sizes, scene_depths(E)))
    score = (share + share.T) / 2
    np.testing.assert_allclose(score[0, [0, 1, 2, 3]], [1.0, 0.82, 0.78, 0.69], atol=0.01)
    assert score[0, 6] > 0.5  # the shared volume alone cannot tell: the angle test rejects it


def test_scene_depth_is_the_ring_radius_and_a_strip_falls_back_to_the_spread():
    np.testing.assert_allclose(scene_depths(ring_cameras(7, radius=2.5)), 2.5, atol=1e-9)
    # parallel axes: the mean distance of the centres to their centroid
    np.testing.assert_allclose(scene_depths(strip_cameras(5)), 1.2)


def test_strip_pairs_only_overlapping_neighbours():
    """5 cameras 1 apart on a line, all looking the same way (scene depth 1.2): neighbours share 34 %
    of their frusta, cameras 2 apart 9 %, 3 apart nothing."""
    K, E, sizes = cams(strip_cameras(5))
    share = shared_share(K, E, sizes, frustum_samples(K, E, sizes, scene_depths(E)))
    np.testing.assert_allclose(share[2], [0.09, 0.34, 1.0, 0.34, 0.09], atol=0.01)
    assert share[0, 3] == 0
    assert as_set(frustum_pairs(K, E, sizes)) == {(0, 1), (1, 2), (2, 3), (3, 4)}
    assert len(frustum_pairs(K, E, sizes, min_overlap=0.05)) == 7


def test_back_to_back_cameras_share_nothing():
    K, E, sizes = cams(np.stack([look_at(np.zeros(3), np.array([0, 1.0, 0])),
                                 look_at(np.zeros(3), np.array([0, -1.0, 0]))]))
    share = shared_share(K, E, sizes, frustum_samples(K, E, sizes, np.ones(2)))
    np.testing.assert_array_equal(share, np.eye(2))
    assert len(frustum_pairs(K, E, sizes, max_angle=180.0)) == 0


def test_select_pairs_union_of_each_images_best():
    score = np.array([[1, .9, .5, .1], [.9, 1, .8, .4], [.5, .8, 1, .7], [.1, .4, .7, 1]])
    assert select_pairs(score, np.zeros((4, 4)), 90.0, 0.2, 1).tolist() == [[0, 1], [1, 2], [2, 3]]
    assert select_pairs(score, np.zeros((4, 4)), 90.0, 0.2, 0).tolist() == [[0, 1], [0, 2], [1, 2], [1, 3],
                                                                            [2, 3]]
    angles = np.full((4, 4), 70.0)
    assert select_pairs(score, angles, 60.0, 0.2, 0).tolist() == []


# -- epipolar matching ------------------------------------------------------------------------------
def test_band_windows_contain_every_point_near_its_line():
    """Lines through an epipole inside the image (the hard case: points at every direction and
    distance): the windows hold all brute-force pairs within 3 px, and not many more."""
    rng = np.random.default_rng(1)
    epipole = np.array([300.0, 200.0, 1.0])
    points = np.c_[rng.uniform(0, 640, (3000, 2)), np.ones(3000)]
    through = np.c_[rng.uniform(0, 640, (500, 2)), np.ones(500)]
    lines = np.cross(epipole, through)
    dist = np.abs(lines @ points.T) / np.linalg.norm(lines[:, :2], axis=1)[:, None]
    truth = set(zip(*np.nonzero(dist <= 3.0), strict=True))
    I, J = band_candidates(lines, points, epipole, 3.0)
    found = set(zip(I.tolist(), J.tolist(), strict=True))
    assert truth <= found and len(found) == len(I)  # no pair twice
    assert len(truth) > 10_000 and len(found) < 5 * len(truth)


def test_band_windows_with_the_epipole_at_infinity():
    """Pure sideways motion: parallel horizontal lines; candidates are the points within 2 rows."""
    rng = np.random.default_rng(2)
    points = np.c_[rng.uniform(0, 640, (2000, 2)), np.ones(2000)]
    rows = rng.uniform(0, 480, 300)
    lines = np.stack([np.zeros(300), np.ones(300), -rows], 1)
    truth = set(zip(*np.nonzero(np.abs(points[:, 1][None] - rows[:, None]) <= 2.0), strict=True))
    I, J = band_candidates(lines, points, np.array([1.0, 0.0, 0.0]), 2.0)
    assert truth <= set(zip(I.tolist(), J.tolist(), strict=True)) and len(I) < 3 * len(truth)


def test_epipolar_matches_find_true_correspondences_under_noise():
    """300 points, a rotated and translated second camera, 0.5 px noise, random SIFT-like
    descriptors with noise: (nearly) all true matches found, none wrong."""
    rng = np.random.default_rng(3)
    X = rng.uniform([-2, -1.5, 5], [2, 1.5, 9], (300, 3))
    E2 = look_at(np.array([1.5, 0.2, 0.5]), np.array([0.0, 0.0, 7.0]), up=np.array([0.0, -1.0, 0.0]))
    R, t = E2[:, :3], E2[:, 3]
    desc = rng.integers(0, 120, (300, 128))
    noisy = lambda d: np.clip(d + rng.normal(0, 8, d.shape), 0, 255).astype(np.uint8)  # noqa: E731

    def view(Xc):
        px = Xc @ K640.T
        px = px[:, :2] / px[:, 2:] + rng.normal(0, 0.5, (len(Xc), 2))
        return (np.c_[px, np.ones(len(px))] @ np.linalg.inv(K640).T)[:, :2]

    order = rng.permutation(300)  # photo 2 lists the points in another order
    f1 = _features(view(X), K640, noisy(desc))
    f2 = _features(view((X @ R.T + t)[order]), K640, noisy(desc[order]))
    m = epipolar_matches(f1, f2, R, t, 4.0, 0.8, 0.7)
    assert len(m) >= 295
    np.testing.assert_array_equal(order[m[:, 1]], m[:, 0])


# -- the known-camera path --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("pairs_scene")
    make_scene(root, num_views=8, odd_size=None)
    return root


def _known_points(small_scene, out, **conf) -> tuple[np.ndarray, dict]:
    sfm.main(fast_conf(max_image_size=320, **conf), small_scene / "images", out,
             cameras=small_scene / "gt_colmap")
    rec = read_model(Workspace(out).sparse)
    return np.array([p.xyz for p in rec.points3D.values()]), Workspace(out).read_summary()["sfm"]


def test_frustum_epipolar_as_good_as_exhaustive_pycolmap(small_scene, tmp_path):
    """8 views on a 70° arc (every pair within 75°): nearly as many points (a 320 px scene, the one
    case measured with fewer), as accurate."""
    new, s_new = _known_points(small_scene, tmp_path / "new")
    old, s_old = _known_points(small_scene, tmp_path / "old", known_pair_selection="matcher",
                               known_matching="pycolmap")
    assert s_new["matcher"] == "frustum+epipolar" and s_old["matcher"] == "exhaustive+pycolmap"
    # measured 1687–1688 against 1726–1746 (pycolmap's threaded RANSAC varies from run to run)
    assert len(new) >= 0.95 * len(old) and len(old) > 1500, (len(new), len(old))
    d_new, d_old = box_surface_distance(new), box_surface_distance(old)  # the scene is ~6 units wide
    assert np.median(d_new) < 0.01 and s_new["mean_reproj_error"] <= s_old["mean_reproj_error"]
    assert np.quantile(d_new, 0.9) <= 1.1 * np.quantile(d_old, 0.9)


def test_unknown_known_camera_modes_fail_before_any_work(small_scene, tmp_path):
    for field, value in (("known_pair_selection", "nearest"), ("known_matching", "lightglue")):
        with pytest.raises(PatchreconError, match=f"unknown known-camera .*'{value}'"):
            sfm.main(fast_conf(**{field: value}), small_scene / "images", tmp_path / field,
                     cameras=small_scene / "gt_colmap")
