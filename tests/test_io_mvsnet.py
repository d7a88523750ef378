"""MVSNet cam.txt / pair.txt I/O, the depth-line convention, and ``views --from-mvsnet``."""

from __future__ import annotations

import numpy as np
import pytest

from patchrecon.config import ViewsConfig
from patchrecon.errors import PatchreconError
from patchrecon.io.mvsnet import (
    cam_depth_range,
    detect_cam_format,
    format_cam,
    read_cam,
    read_image_names,
    read_pair,
    write_cam,
    write_pair,
)
from patchrecon.scene import Scene
from patchrecon.views import main
from patchrecon.views.mvsnet_import import centre_depths, match_intrinsics
from tests.test_views import ring_model, synthetic_workspace

K = np.array([[361.54, 0, 82.9], [0, 360.39, 66.38], [0, 0, 1]])
E = np.array([[0.970, 0.00747, 0.241, -191.0], [-0.0147, 0.999, 0.0282, 3.29],
              [-0.241, -0.0309, 0.970, 22.6], [0, 0, 0, 1]])


def test_cam_round_trip_mvsnet(tmp_path):
    write_cam(tmp_path / "00000000_cam.txt", K, E[:3], 425.0, 935.0, depth_num=205)
    cam = read_cam(tmp_path / "00000000_cam.txt")
    np.testing.assert_allclose(cam.extrinsic, E, rtol=1e-9)
    np.testing.assert_allclose(cam.K, K, rtol=1e-9)
    assert cam.depth_values == (425.0, 2.5, 205.0, 935.0)          # MIN INTERVAL NUM MAX
    assert cam_depth_range(cam, "mvsnet") == (425.0, 935.0)
    assert cam_depth_range(cam, "patchmatchnet") == (425.0, 935.0)  # 4 values: both read min/max


def test_cam_round_trip_patchmatchnet_and_text_layout(tmp_path):
    text = format_cam(K, E, 425.0, 935.0, cam_format="patchmatchnet")
    lines = text.splitlines()
    assert lines[0] == "extrinsic" and lines[5] == "" and lines[6] == "intrinsic" and lines[10] == ""
    assert lines[11] == "425 935"
    (tmp_path / "c.txt").write_text(text)
    cam = read_cam(tmp_path / "c.txt")
    assert cam_depth_range(cam, "patchmatchnet") == (425.0, 935.0)
    assert cam_depth_range(cam, "mvsnet", depth_num=192) == (425.0, 425.0 + 935.0 * 191)
    with pytest.raises(PatchreconError, match="--cam-format mvsnet"):
        cam_depth_range(read_cam_text(tmp_path, "425 2.5"), "patchmatchnet")


def read_cam_text(tmp_path, depth_line: str):
    text = format_cam(K, E, 1, 2, cam_format="patchmatchnet").rsplit("\n", 2)[0] + f"\n{depth_line}\n"
    (tmp_path / "x_cam.txt").write_text(text)
    return read_cam(tmp_path / "x_cam.txt")


def test_bad_cam_file_is_a_user_error(tmp_path):
    (tmp_path / "bad_cam.txt").write_text("extrinsic\n1 2 3\n")
    with pytest.raises(PatchreconError, match="bad_cam.txt"):
        read_cam(tmp_path / "bad_cam.txt")


@pytest.mark.parametrize("line, centre, fmt", [
    ("425 2.5", 650.0, "mvsnet"), ("425 935", 650.0, "patchmatchnet"),      # DTU-like, centre 650 away
    ("0.1 0.2", 15.0, "mvsnet"),          # interval > min, but tiny beside the scene depth: an interval
    ("0.1 20", 15.0, "patchmatchnet"), ("425 2.5 192", 650.0, "mvsnet"),
    ("425 2.5 192 902.5", 650.0, "mvsnet")])
def test_detect_convention_from_scene_depth(tmp_path, line, centre, fmt):
    cams = [read_cam_text(tmp_path, line)] * 5
    assert detect_cam_format(cams, np.full(5, centre)) == fmt


def test_ambiguous_depth_line_asks_for_the_flag(tmp_path):
    cams = [read_cam_text(tmp_path, "425 935")] * 3
    with pytest.raises(PatchreconError, match="--cam-format mvsnet\\|patchmatchnet"):
        detect_cam_format(cams, None)                                # no geometry to decide with
    with pytest.raises(PatchreconError, match="--cam-format"):
        detect_cam_format(cams, np.full(3, 2000.0))                  # neither reading fits the scene
    assert detect_cam_format([read_cam_text(tmp_path, "425 2.5")] * 3, None) == "mvsnet"  # max <= min


def test_pair_round_trip_and_variants(tmp_path):
    pairs = {0: ([1, 2], [1234.5, 0.25]), 2: ([0], [3.0]), 1: ([], [])}
    write_pair(tmp_path / "pair.txt", pairs)
    assert read_pair(tmp_path / "pair.txt") == pairs
    assert list(read_pair(tmp_path / "pair.txt")) == [0, 2, 1]       # file order kept
    (tmp_path / "p2.txt").write_text("2\n0\n2 1 5\n\n1\n1 0\n")       # ids without scores, blank lines
    p2 = read_pair(tmp_path / "p2.txt")
    assert p2[0][0] == [1, 5] and p2[1][0] == [0] and np.isnan(p2[0][1][0])
    (tmp_path / "p3.txt").write_text("1\n0\n3 1 2.0\n")
    with pytest.raises(PatchreconError, match="p3.txt"):
        read_pair(tmp_path / "p3.txt")


def test_intrinsics_for_a_quarter_size_image_are_scaled():
    K4 = match_intrinsics(K, 640, 512, "00000000_cam.txt")           # DTU training cams: 1/4 of 640x512
    assert K4[0, 0] == pytest.approx(4 * 361.54) and K4[1, 2] == pytest.approx(4 * 66.38)
    np.testing.assert_array_equal(match_intrinsics(K, 160, 128, "x"), K)


# -- --from-mvsnet ---------------------------------------------------------------------------------------
def mvsnet_dataset(root, depth_line=None, pair=True, n=8):
    """An MVSNet dataset of a ring of n cameras 5 away from the scene centre, 64x48 images."""
    import cv2

    model = ring_model(n=n)
    (root / "images").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"{i:08d}.png"), np.full((48, 64, 3), 30 * i % 255, np.uint8))
        text = format_cam(model.K[i], model.cam_from_world[i], 4.0, 6.0, depth_num=64)
        if depth_line is not None:
            text = text.rsplit("\n", 2)[0] + f"\n{depth_line}\n"
        (root / "cams").mkdir(exist_ok=True)
        (root / "cams" / f"{i:08d}_cam.txt").write_text(text)
    if pair:
        write_pair(root / "pair.txt", {i: ([(i + 1) % n, (i - 1) % n], [2.0, 1.0]) for i in range(n)})
    return model


def test_from_mvsnet_builds_a_workspace(tmp_path):
    model = mvsnet_dataset(tmp_path / "data")
    scene = Scene.from_json(main(ViewsConfig(), tmp_path / "ws", from_mvsnet=tmp_path / "data"))
    assert [v.name for v in scene.views] == [f"{i:08d}.png" for i in range(8)]
    v = scene.views[3]
    np.testing.assert_allclose(v.K, model.K[3])
    np.testing.assert_allclose(v.cam_from_world, model.cam_from_world[3], atol=1e-9)
    assert (v.depth_min, v.depth_max) == pytest.approx((4.0, 6.0))
    assert v.sources == [4, 2] and v.scores == [2.0, 1.0] and v.source_kind == "pair.txt"
    assert (tmp_path / "ws" / "images" / "00000003.png").stat().st_size > 0
    assert (tmp_path / "data" / "images" / "00000003.png").exists()      # the dataset is untouched
    assert read_image_names(tmp_path / "ws" / "cams")[3] == "00000003.png"
    assert read_cam(tmp_path / "ws" / "cams" / "00000003_cam.txt").depth_values[3] == pytest.approx(6.0)


def test_from_mvsnet_detects_patchmatchnet_and_falls_back_without_pair(tmp_path):
    mvsnet_dataset(tmp_path / "data", depth_line="4.0 6.0", pair=False)
    scene = Scene.from_json(main(ViewsConfig(), tmp_path / "ws", from_mvsnet=tmp_path / "data"))
    assert scene.meta["cam_format"] == "patchmatchnet"
    assert all((v.depth_min, v.depth_max) == (4.0, 6.0) for v in scene.views)
    assert all(v.source_kind == "geometric" and len(v.sources) >= 4 for v in scene.views)
    assert set(scene.views[0].sources[:2]) == {1, 7}


def test_from_mvsnet_ambiguous_needs_flag(tmp_path):
    from patchrecon.cli import main as cli

    data = tmp_path / "data"
    mvsnet_dataset(data, depth_line="4.0 6.0")
    for f in (data / "cams").glob("*_cam.txt"):                      # forward-facing: parallel axes
        cam = read_cam(f)
        i = int(f.name[:8])
        write_cam(f, cam.K, np.c_[np.eye(3), [-0.1 * i, 0, 0]], 4.0, 6.0, cam_format="patchmatchnet")
    cfw = np.stack([read_cam(f).cam_from_world for f in (data / "cams").glob("*_cam.txt")])
    assert np.isnan(centre_depths(cfw)).all()
    with pytest.raises(PatchreconError, match="--cam-format"):
        main(ViewsConfig(), tmp_path / "ws", from_mvsnet=data)
    assert not (tmp_path / "ws" / "scene.json").exists()
    args = ["views", str(tmp_path / "ws"), "--from-mvsnet", str(data), "--cam-format", "patchmatchnet"]
    assert cli(args) == 0
    assert Scene.from_json(tmp_path / "ws" / "scene.json").views[0].depth_max == 6.0


def test_export_then_import_round_trip(tmp_path):
    import cv2

    ws, _ = synthetic_workspace(tmp_path / "ws", num_points=300)
    for f in (ws / "images").iterdir():
        cv2.imwrite(str(f), np.zeros((48, 64, 3), np.uint8))
    first = Scene.from_json(main(ViewsConfig(), ws))
    second = Scene.from_json(main(ViewsConfig(), tmp_path / "ws2", from_mvsnet=ws))
    assert [v.name for v in second.views] == [v.name for v in first.views]     # via cams/image_names.txt
    for a, b in zip(first.views, second.views, strict=True):
        np.testing.assert_allclose(b.K, a.K, rtol=1e-8)
        np.testing.assert_allclose(b.cam_from_world, a.cam_from_world, rtol=1e-8, atol=1e-8)
        assert b.sources == a.sources
        assert (b.depth_min, b.depth_max) == pytest.approx((a.depth_min, a.depth_max))
