"""Pose evaluation: Umeyama Sim(3) fit, centre and rotation errors, registered share."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from patchrecon.errors import PatchreconError
from patchrecon.evaluation.poses import camera_center, evaluate_poses, rotation_angle_deg, umeyama


def random_poses(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = {}
    for i in range(n):
        R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        c = rng.normal(size=3) * 5
        poses[f"im{i:02d}.jpg"] = np.hstack([R, (-R @ c)[:, None]])
    return poses


def to_other_world(poses: dict, s: float, R_w: np.ndarray, t_w: np.ndarray) -> dict:
    """The same cameras in a world where X_new = (R_wᵀ (X − t_w)) / s, i.e. X_old = s·R_w·X_new + t_w."""
    out = {}
    for n, E in poses.items():
        R, c = E[:, :3], camera_center(E)
        c_new = R_w.T @ (c - t_w) / s
        R_new = R @ R_w
        out[n] = np.hstack([R_new, (-R_new @ c_new)[:, None]])
    return out


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    R = Rotation.from_euler("xyz", [10, -40, 75], degrees=True).as_matrix()
    s, R_fit, t = umeyama(src, 0.37 * src @ R.T + [4.0, -2.0, 9.0])
    assert s == pytest.approx(0.37)
    np.testing.assert_allclose(R_fit, R, atol=1e-10)
    np.testing.assert_allclose(t, [4.0, -2.0, 9.0], atol=1e-10)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(10, 3))
    _, R, _ = umeyama(src, src * [1, 1, -1])  # mirrored target
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_exact_poses_in_another_world_have_zero_error():
    gt = random_poses(6)
    R_w = Rotation.from_euler("zyx", [30, 20, -60], degrees=True).as_matrix()
    est = to_other_world(gt, 0.25, R_w, np.array([1.0, 2.0, 3.0]))
    r = evaluate_poses(est, gt)
    assert r["registered"] == 6 and r["registered_share"] == 1.0
    assert r["max_center_error"] < 1e-9 and r["max_rotation_error_deg"] < 1e-6
    assert r["scale"] == pytest.approx(0.25)


def test_errors_of_a_perturbed_camera_and_registered_share():
    gt = random_poses(8, seed=1)
    est = {n: E.copy() for n, E in gt.items() if n != "im07.jpg"}  # one image not registered
    dR = Rotation.from_rotvec([0, 0, np.radians(2.0)]).as_matrix()
    est["im02.jpg"][:, :3] = dR @ est["im02.jpg"][:, :3]  # turn the camera 2° about its axis...
    est["im02.jpg"][:, 3] = dR @ est["im02.jpg"][:, 3]  # ...keeping its centre
    r = evaluate_poses(est, gt)
    assert (r["registered"], r["num_gt"]) == (7, 8) and r["registered_share"] == pytest.approx(7 / 8)
    assert r["per_image"]["im02.jpg"]["rotation_error_deg"] == pytest.approx(2.0, abs=1e-6)
    assert r["median_rotation_error_deg"] < 1e-6 and r["max_center_error"] < 1e-9


def test_centre_error_in_percent_of_extent():
    gt = random_poses(12, seed=2)
    names = sorted(gt)
    centers = np.stack([camera_center(gt[n]) for n in names])
    extent = np.sqrt(((centers[:, None] - centers[None]) ** 2).sum(-1)).max()
    est = {n: E.copy() for n, E in gt.items()}
    R = est[names[0]][:, :3]
    shift = np.array([0.0, 0.0, 0.01 * extent])
    est[names[0]][:, 3] -= R @ shift  # move one centre by 1 % of the extent
    r = evaluate_poses(est, gt)
    assert r["extent"] == pytest.approx(extent)
    # the fit spreads the shift; the moved camera keeps most of it
    assert 0.5 < r["per_image"][names[0]]["center_error"] / (0.01 * extent) < 1.0
    assert r["max_center_error_pct"] == pytest.approx(100 * r["max_center_error"] / extent)


def test_too_few_shared_images_is_an_error():
    gt = random_poses(4)
    with pytest.raises(PatchreconError, match=">= 3 images"):
        evaluate_poses({n: gt[n] for n in list(gt)[:2]}, gt)


def test_rotation_angle():
    assert rotation_angle_deg(Rotation.from_rotvec([0, 0.5, 0]).as_matrix()) == pytest.approx(np.degrees(0.5))
    assert rotation_angle_deg(np.eye(3)) == 0.0
