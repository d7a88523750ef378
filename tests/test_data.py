"""Training samples: layouts, sources, resize/crop intrinsics, cross-view consistency, no GT depth."""

from __future__ import annotations

import builtins
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from patchrecon import data
from patchrecon.errors import PatchreconError
from patchrecon.io import mvsnet
from patchrecon.scene import Scene, View
from patchrecon.synthetic.cameras import look_at

torch.set_num_threads(1)


# -- a tiny exact scene: a textured plane z = 0 seen by cameras at z = -4 ------------------------


def _look_at(C: np.ndarray, target: np.ndarray) -> np.ndarray:
    """3x4 world→camera of a camera at C looking at target (world −y up)."""
    return look_at(C, target, up=np.array([0.0, -1.0, 0.0]))


def _texture(X: np.ndarray, Y: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth random RGB texture on the plane, (…, 3) in [0, 1]."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((256, 256, 3)).astype(np.float32), (0, 0), 2.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    u = ((X + 2) / 4 * 255).astype(np.float32)
    v = ((Y + 2) / 4 * 255).astype(np.float32)
    return cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def plane_points(K: np.ndarray, E: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera depth (h, w) and world points (h, w, 3) of the plane z = 0 at every pixel."""
    R, t = E[:3, :3], E[:3, 3]
    C = -R.T @ t
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).T)  # (3, N), z = 1
    rays = R.T @ rays_cam
    lam = -C[2] / rays[2]  # = camera depth, since rays_cam has z = 1
    return lam.reshape(h, w), (C[:, None] + rays * lam).T.reshape(h, w, 3)


def plane_depth(K: np.ndarray, E: np.ndarray, h: int, w: int) -> np.ndarray:
    return plane_points(K, E, h, w)[0]


def make_plane_scene(root: Path, n_views: int = 5, width: int = 80, height: int = 64,
                     sources: bool = False) -> Path:
    """Workspace-like folder: images/, scene.json (exact cameras, ranges), and a gt_depth/ trap."""
    (root / "images").mkdir(parents=True)
    (root / "gt_depth").mkdir()
    K = np.array([[70.0, 0, (width - 1) / 2], [0, 70.0, (height - 1) / 2], [0, 0, 1]])
    views = []
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        C = np.array([0.6 * np.cos(a), 0.6 * np.sin(a), -4.0])
        E = _look_at(C, np.array([0.1 * np.cos(a), 0.0, 0.0]))
        d, pts = plane_points(K, E, height, width)
        img = _texture(pts[..., 0], pts[..., 1])
        name = f"{i:03d}.png"
        cv2.imwrite(str(root / "images" / name), cv2.cvtColor((img * 255).round().astype(np.uint8),
                                                             cv2.COLOR_RGB2BGR))
        (root / "gt_depth" / f"{i:03d}.pfm").write_bytes(b"not a pfm: must never be opened")
        views.append(View(name=name, width=width, height=height, K=K, cam_from_world=E,
                          depth_min=float(d.min() * 0.8), depth_max=float(d.max() * 1.2)))
    if sources:
        for i, v in enumerate(views):
            v.sources = [(i + k) % n_views for k in range(1, n_views)]
            v.scores = [1.0] * (n_views - 1)
    Scene(views=views, meta={"kind": "plane"}).to_json(root / "scene.json")
    return root


@pytest.fixture
def plane(tmp_path: Path) -> Path:
    return make_plane_scene(tmp_path / "plane")


# -- tests -------------------------------------------------------------------------------------


def test_sample_shapes_and_best_source(plane: Path) -> None:
    ds = data.build_dataset([plane], num_sources=3, height=32, width=64, max_image_size=0)
    s = ds[0]
    assert len(ds) == 5
    assert s["images"].shape == (4, 3, 32, 64) and s["best_images"].shape == (4, 3, 32, 64)
    assert s["K"].shape == (4, 3, 3) and s["cam_from_world"].shape == (4, 4, 4)
    assert 0.0 <= float(s["images"].min()) and float(s["images"].max()) <= 1.0
    assert float(s["depth_min"]) < float(s["depth_max"])
    # best_images[0] is images[1] (same crop, same intrinsics, same camera)
    assert torch.equal(s["best_images"][0], s["images"][1])
    assert torch.equal(s["best_K"][0], s["K"][1])
    assert torch.equal(s["best_cam_from_world"][0], s["cam_from_world"][1])
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    assert batch["images"].shape == (2, 4, 3, 32, 64) and batch["depth_min"].shape == (2,)


def test_resize_crop_moves_projection_by_offset() -> None:
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    E = np.hstack([np.eye(3), [[0.1], [-0.2], [0.3]]])
    X = np.array([0.4, 0.3, 5.0])
    uv, _ = data.project(K, E, X)
    img = np.zeros((480, 640, 3), np.float32)
    small, K2 = data.resize_view(img, K, 0.5)
    assert small.shape == (240, 320, 3)
    uv2, _ = data.project(K2, E, X)
    np.testing.assert_allclose(uv2, (uv + 0.5) * 0.5 - 0.5, atol=1e-9)
    crop, K3 = data.crop_view(small, K2, 17, 9, 128, 96)
    assert crop.shape == (96, 128, 3)
    uv3, _ = data.project(K3, E, X)
    np.testing.assert_allclose(uv3, uv2 - [17, 9], atol=1e-9)


def test_crop_pixels_match_resized_image(plane: Path) -> None:
    """The sample's pixels are the resized image's pixels at (crop offset + index)."""
    ds = data.build_dataset([plane], num_sources=2, height=64, width=96, max_image_size=0)
    s = ds.sample(0, 0, np.random.default_rng(3))
    full = data.read_image(plane / "images" / "000.png")
    scale = data.resize_scale(80, 64, 0, (64, 96))
    big, Kbig = data.resize_view(full, ds.scenes[0].views[0].K, scale)
    x0, y0 = round(Kbig[0, 2] - float(s["K"][0, 0, 2])), round(Kbig[1, 2] - float(s["K"][0, 1, 2]))
    ref = s["images"][0].permute(1, 2, 0).numpy()
    np.testing.assert_array_equal(ref, big[y0:y0 + 64, x0:x0 + 96])


def _warp_error(s: dict, key: str = "") -> float:
    """Mean |ref − source warped with the exact plane depth| over valid pixels, all sources."""
    imgs, Ks, Es = s[f"{key}images"].numpy(), s[f"{key}K"].numpy(), s[f"{key}cam_from_world"].numpy()
    _, _, h, w = imgs.shape
    d = plane_depth(Ks[0].astype(np.float64), Es[0].astype(np.float64), h, w)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    X = np.linalg.solve(Ks[0], np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).T) * d.reshape(1, -1)
    Xw = Es[0][:3, :3].T @ (X - Es[0][:3, 3:])
    errs = []
    for j in range(1, len(imgs)):
        x = Ks[j] @ (Es[j][:3, :3] @ Xw + Es[j][:3, 3:])
        mu = (x[0] / x[2]).reshape(h, w).astype(np.float32)
        mv = (x[1] / x[2]).reshape(h, w).astype(np.float32)
        warped = cv2.remap(imgs[j].transpose(1, 2, 0), mu, mv, cv2.INTER_LINEAR)
        ok = (mu > 1) & (mu < w - 2) & (mv > 1) & (mv < h - 2)
        assert ok.mean() > 0.3, "source crops must overlap the reference crop"
        errs.append(np.abs(warped - imgs[0].transpose(1, 2, 0))[ok].mean())
    return float(np.mean(errs))


def test_views_are_geometrically_consistent(plane: Path) -> None:
    """Warping each source crop into the reference crop with the exact depth reproduces it, for the
    reference group and the best-source group, after resize and random crops."""
    ds = data.build_dataset([plane], num_sources=3, height=64, width=96, max_image_size=0)
    s = ds.sample(0, 2, np.random.default_rng(5))
    assert _warp_error(s) < 0.03 and _warp_error(s, "best_") < 0.03
    shuffled = dict(s)
    shuffled["cam_from_world"] = s["cam_from_world"][[0, 2, 3, 1]]  # wrong cameras → large error
    assert _warp_error(shuffled) > 2 * _warp_error(s)


def test_deterministic_per_seed_epoch_index(plane: Path) -> None:
    ds = data.build_dataset([plane], num_sources=2, height=32, width=32, max_image_size=0, seed=7)
    a, b = ds[1], ds[1]
    assert torch.equal(a["images"], b["images"]) and torch.equal(a["K"], b["K"])
    crops = set()
    for e in range(6):
        ds.set_epoch(e)
        crops.add(tuple(ds[1]["K"][0, :2, 2].tolist()))
    assert len(crops) > 1  # crops are random across epochs


def test_geometric_sources_when_scene_has_none(plane: Path) -> None:
    scene = data.read_workspace(plane)
    assert all(not v.sources for v in scene.views)
    data.prepare_scene(scene, 2)
    for i, v in enumerate(scene.views):
        assert len(v.sources) == 2 and i not in v.sources and v.source_kind == "geometric"


def test_fewer_sources_are_repeated_and_missing_ranges_filled(tmp_path: Path) -> None:
    root = make_plane_scene(tmp_path / "p", n_views=3, sources=True)
    scene = Scene.from_json(root / "scene.json")
    scene.views[1].depth_min = scene.views[1].depth_max = None
    scene.to_json(root / "scene.json")
    ds = data.build_dataset([root], num_sources=4, height=32, width=64, max_image_size=0)
    s = ds.sample(0, 1, np.random.default_rng(0))
    assert s["images"].shape[0] == 5
    assert ds.scenes[0].views[1].range_kind == "scene"
    lo = min(v.depth_min for v in ds.scenes[0].views)
    assert float(s["depth_min"]) == pytest.approx(lo)


def test_never_opens_ground_truth_depth(plane: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[str] = []
    real_open, real_imread = builtins.open, cv2.imread
    monkeypatch.setattr(builtins, "open",
                        lambda f, *a, **k: (opened.append(str(f)), real_open(f, *a, **k))[1])
    monkeypatch.setattr(cv2, "imread", lambda f, *a: (opened.append(str(f)), real_imread(f, *a))[1])
    monkeypatch.setattr(Path, "read_text", lambda p, *a, **k: (opened.append(str(p)),
                                                                real_open(p).read())[1])
    ds = data.build_dataset([plane], num_sources=2, height=32, width=64, max_image_size=0)
    for i in range(len(ds)):
        ds[i]
    assert opened and any("images" in p for p in opened)
    assert not [p for p in opened if "gt_depth" in p or p.endswith(".pfm")]


def test_bad_inputs(tmp_path: Path, plane: Path) -> None:
    with pytest.raises(PatchreconError, match="multiples of 32"):
        data.build_dataset([plane], height=30, width=64)
    (tmp_path / "empty").mkdir()
    with pytest.raises(PatchreconError, match="no scene found"):
        data.find_scenes([tmp_path / "empty"])
    (plane / "images" / "001.png").unlink()
    with pytest.raises(PatchreconError, match="missing"):
        data.find_scenes([plane])


def test_folder_of_scenes(tmp_path: Path) -> None:
    make_plane_scene(tmp_path / "many" / "a", n_views=3)
    make_plane_scene(tmp_path / "many" / "b", n_views=4)
    scenes = data.find_scenes([tmp_path / "many"])
    assert [s.name for s in scenes] == ["a", "b"] and [len(s) for s in scenes] == [3, 4]


def test_fit_K_to_quarter_resolution_cams() -> None:
    K = np.array([[361.5, 0, 82.0], [0, 361.5, 66.0], [0, 0, 1]])  # DTU training cams: 160x128
    K4 = data.fit_K_to_image(K, 640, 512, Path("cam.txt"))
    assert K4[0, 0] == pytest.approx(4 * 361.5) and K4[0, 2] == pytest.approx((82.0 + 0.5) * 4 - 0.5)
    full = np.array([[500.0, 0, 319.5], [0, 500.0, 255.5], [0, 0, 1]])
    assert np.array_equal(data.fit_K_to_image(full, 640, 512, Path("cam.txt")), full)


# -- MVSNet-format datasets ----------------------------------------------------------------------


def _export_mvsnet(plane: Path, root: Path, layout: str, cam_format: str = "mvsnet") -> Scene:
    """Write the plane scene as BlendedMVS / generic MVSNet / DTU-training layout (GT depth traps too)."""
    scene = Scene.from_json(plane / "scene.json")
    n = len(scene.views)
    pairs = {i: ([(i + k) % n for k in (1, 2, 3)], [3.0, 2.0, 1.0]) for i in range(n)}
    img_dir = {"blended": root / "blended_images", "generic": root / "images"}.get(layout)
    cam_dir = root / ("Cameras/train" if layout == "dtu" else "cams")
    cam_dir.mkdir(parents=True)
    for i, v in enumerate(scene.views):
        # DTU training cams describe a 4x smaller image than the photos
        K = v.scaled_K(v.width // 4, v.height // 4) if layout == "dtu" else v.K
        mvsnet.write_cam(cam_dir / mvsnet.cam_name(i), K, v.cam_from_world, v.depth_min, v.depth_max,
                         cam_format=cam_format)
        img = cv2.imread(str(plane / "images" / v.name))
        if layout == "dtu":
            for light in range(2):
                out = root / "Rectified" / "scan3_train" / f"rect_{i + 1:03d}_{light}_r5000.png"
                out.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(out), img)
            (root / "Depths" / "scan3_train").mkdir(parents=True, exist_ok=True)
            (root / "Depths" / "scan3_train" / f"depth_map_{i:04d}.pfm").write_bytes(b"trap")
        else:
            img_dir.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(img_dir / f"{i:08d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 100])
            if layout == "blended":
                cv2.imwrite(str(img_dir / f"{i:08d}_masked.jpg"), img * 0)
                (root / "rendered_depth_maps").mkdir(exist_ok=True)
                (root / "rendered_depth_maps" / f"{i:08d}.pfm").write_bytes(b"trap")
    pair_path = {"blended": cam_dir / "pair.txt", "generic": root / "pair.txt",
                 "dtu": root / "Cameras" / "pair.txt"}[layout]
    mvsnet.write_pair(pair_path, pairs)
    return scene


@pytest.mark.parametrize("layout", ["blended", "generic", "dtu"])
def test_mvsnet_layouts(tmp_path: Path, plane: Path, layout: str) -> None:
    root = tmp_path / "ds" / ("dtu" if layout == "dtu" else "scene1")
    ref = _export_mvsnet(plane, root, layout)
    scenes = data.find_scenes([tmp_path / "ds"] if layout != "dtu" else [root])
    assert len(scenes) == 1
    s = scenes[0]
    assert len(s) == 5 and [v.sources for v in s.views][0] == [1, 2, 3]
    assert len(s.images[0]) == (2 if layout == "dtu" else 1)
    assert all("masked" not in p.name for alts in s.images for p in alts)
    for v, r in zip(s.views, ref.views, strict=True):
        np.testing.assert_allclose(v.K, r.K, atol=1e-6)
        np.testing.assert_allclose(v.cam_from_world, r.cam_from_world, atol=1e-9)
        assert v.depth_min == pytest.approx(r.depth_min) and v.depth_max == pytest.approx(r.depth_max)
    ds = data.MVSDataset(scenes, num_sources=3, height=64, width=96, max_image_size=0)
    assert _warp_error(ds.sample(0, 1, np.random.default_rng(1))) < 0.03


def test_mvsnet_patchmatchnet_depth_lines(tmp_path: Path, plane: Path) -> None:
    ref = _export_mvsnet(plane, tmp_path / "scene", "generic", cam_format="patchmatchnet")
    s = data.find_scenes([tmp_path / "scene"])[0]
    assert s.views[0].depth_max == pytest.approx(ref.views[0].depth_max)
