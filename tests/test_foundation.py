import json

import numpy as np
import pytest

from patchrecon.config import PipelineConfig, dump_yaml, load_yaml, preset, replace_path, to_dict
from patchrecon.errors import PatchreconError
from patchrecon.scene import Scene, View, colmap_to_opencv_K, opencv_to_colmap_K, scale_K
from patchrecon.workspace import Workspace, atomic_path


def test_config_yaml_round_trip(tmp_path):
    conf = preset("fast")
    replace_path(conf, "fusion.min_consistent_views", 3)
    dump_yaml(conf, tmp_path / "c.yaml")
    back = load_yaml(tmp_path / "c.yaml")
    assert to_dict(back) == to_dict(conf)
    assert back.fusion.min_consistent_views == 3
    assert back.model.num_depths == (48, 32, 8)


def test_unknown_config_key_is_a_user_error():
    with pytest.raises(PatchreconError, match="unknown config key"):
        replace_path(PipelineConfig(), "fusion.nope", 1)
    with pytest.raises(PatchreconError, match="unknown preset"):
        preset("turbo")


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "a.txt"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("disk full")
    assert list(tmp_path.iterdir()) == []
    with atomic_path(target) as tmp:
        tmp.write_text("whole")
    assert target.read_text() == "whole" and len(list(tmp_path.iterdir())) == 1


def test_scene_json_round_trip_and_camera_math(tmp_path):
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    t = np.array([1.0, 2.0, 3.0])
    v = View("a/b.png", 640, 480, [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]], np.c_[R, t],
             depth_min=1.0, depth_max=5.0, sources=[1], scores=[0.5])
    Scene([v, v], meta={"x": 1}).to_json(tmp_path / "scene.json")
    back = Scene.from_json(tmp_path / "scene.json")
    assert back.views[0].name == "a/b.png" and back.views[0].stem == "a__b"
    np.testing.assert_allclose(back.views[0].center, -R.T @ t)
    np.testing.assert_allclose(R @ back.views[0].center + t, 0, atol=1e-12)
    assert back.views[0].best_source == 1 and back.meta == {"x": 1}
    json.loads((tmp_path / "scene.json").read_text())


def test_pixel_conventions():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_allclose(opencv_to_colmap_K(colmap_to_opencv_K(K)), K)
    # Halving a 640-wide image: the centre of the image stays the centre.
    Kc = colmap_to_opencv_K(K)
    Kh = scale_K(Kc, 0.5, 0.5)
    assert Kh[0, 2] == pytest.approx((320 - 1) / 2) and Kh[0, 0] == 250


def test_workspace_markers_and_summary(tmp_path):
    ws = Workspace(tmp_path / "out")
    assert not ws.is_done("sfm")
    ws.mark_done("sfm")
    ws.update_summary("sfm", {"registered": 3, "seconds": 1.5})
    assert ws.is_done("sfm") and ws.read_summary()["sfm"]["registered"] == 3
    assert ws.depth_path("x").name == "x.depth.pfm"


def test_brightest_is_the_channel_maximum_on_every_layout():
    from patchrecon.utils import brightest

    rng = np.random.default_rng(5)
    for shape in ((7, 9, 3), (63, 3), (4, 5, 4)):
        for dtype in (np.uint8, np.float32):
            rgb = (rng.random(shape) * 255).astype(dtype)
            got = brightest(rgb)
            assert got.dtype == rgb.dtype and np.array_equal(got, rgb.max(axis=-1)), (shape, dtype)
