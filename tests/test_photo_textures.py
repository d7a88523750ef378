"""Synthetic scenes textured with crops of real photos (``generate(..., texture_dir=...)``, the
PHOTO_PRESETS): determinism, textures taken from the given folder, exact GT depth on the new shapes
(poles, slats, crate, bowl, steps, panels), weak masks that follow the texture, clear errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from patchrecon.cli import main as cli
from patchrecon.errors import PatchreconError
from patchrecon.io.pfm import read_pfm
from patchrecon.io.ply import read_ply
from patchrecon.scene import Scene
from patchrecon.synthetic import PHOTO_PRESETS, PRESETS, generate, needs_texture_dir
from patchrecon.synthetic.export import free_space_violations, visible_in
from patchrecon.synthetic.world import WORLDS

PALETTE = np.array([[200, 40, 40], [50, 180, 60], [60, 80, 210], [220, 200, 50]])
"""RGB of the solid-colour 'photos'."""
TINY = {"num_views": 3, "width": 96, "height": 72}


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def palette_dir(tmp_path_factory) -> Path:
    """Four solid-colour images (one in a subfolder: the search is recursive) and a stray text file."""
    root = tmp_path_factory.mktemp("palette")
    (root / "sub").mkdir()
    for i, rgb in enumerate(PALETTE):
        path = root / ("sub" if i == 3 else ".") / f"c{i}.{'jpg' if i == 1 else 'png'}"
        flags = [cv2.IMWRITE_JPEG_QUALITY, 100] if i == 1 else []
        cv2.imwrite(str(path), np.full((40, 60, 3), rgb[::-1], dtype=np.uint8), flags)
    (root / "notes.txt").write_text("not an image")
    return root


@pytest.fixture(scope="module")
def photo_dir(tmp_path_factory) -> Path:
    """Three richly textured 'photos' (smoothed colour noise at several scales)."""
    root = tmp_path_factory.mktemp("photos")
    rng = np.random.default_rng(0)
    for i in range(3):
        img = sum(cv2.resize(rng.random((s, s, 3), dtype=np.float32), (320, 240)) for s in (8, 32, 128))
        cv2.imwrite(str(root / f"p{i}.png"), np.clip(img / 3 * 255, 0, 255).astype(np.uint8))
    return root


@pytest.fixture(scope="module")
def clutter(tmp_path_factory, photo_dir) -> Path:
    return generate("photo_clutter", tmp_path_factory.mktemp("syn") / "clutter", seed=5, num_views=4,
                    width=200, height=150, texture_dir=photo_dir)


def test_photo_presets_are_listed_and_need_a_folder():
    assert set(PHOTO_PRESETS) <= set(PRESETS) and {"photo", "photo_clutter"} <= set(PHOTO_PRESETS)
    assert all(needs_texture_dir(p) for p in PHOTO_PRESETS) and not needs_texture_dir("rich")
    assert all("texture_dir" in PRESETS[p].description for p in PHOTO_PRESETS)


def test_same_seed_and_folder_give_byte_identical_files(tmp_path, photo_dir):
    a = files_of(generate("photo_clutter", tmp_path / "a", seed=3, texture_dir=photo_dir, **TINY))
    b = files_of(generate("photo_clutter", tmp_path / "b", seed=3, texture_dir=photo_dir, **TINY))
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    c = files_of(generate("photo_clutter", tmp_path / "c", seed=4, texture_dir=photo_dir, **TINY))
    assert a["images/000.png"] != c["images/000.png"]
    meta = Scene.from_json(tmp_path / "a" / "scene.json").meta
    assert meta["synthetic"]["texture_dir"] == str(photo_dir.resolve())
    assert {t["image"] for t in meta["textures"]} <= {"p0.png", "p1.png", "p2.png"}
    assert generate("photo_clutter", tmp_path / "a", seed=3, texture_dir=photo_dir, **TINY) == tmp_path / "a"


def test_surface_colours_come_from_the_folder(tmp_path, palette_dir):
    """'rich' + texture_dir: every surface a palette colour (Lambert, no highlights: the encoded
    pixel is the photo's colour times a scalar); solid colours have no texture, so all is weak."""
    out = generate("rich", tmp_path / "s", seed=2, num_views=2, width=120, height=90, texture_dir=palette_dir)
    meta = Scene.from_json(out / "scene.json").meta
    assert {t["image"] for t in meta["textures"]} <= {"c0.png", "c1.jpg", "c2.png", "sub/c3.png"}
    assert len({t["image"] for t in meta["textures"]}) >= 2
    image = cv2.imread(str(out / "images" / "000.png"))[..., ::-1].astype(float)
    fg = read_pfm(out / "gt_depth" / "000.pfm") > 0
    chroma = image[fg] / image[fg].sum(1, keepdims=True)
    ref = PALETTE / PALETTE.sum(1, keepdims=True)
    nearest = np.linalg.norm(chroma[:, None] - ref[None], axis=2).min(1)
    assert np.mean(nearest < 0.04) > 0.97
    weak = cv2.imread(str(out / "weak_masks" / "000.png"), cv2.IMREAD_GRAYSCALE) > 0
    np.testing.assert_array_equal(weak, fg)
    assert meta["weak_share"] > 0.5


def backproject(view, depth: np.ndarray) -> np.ndarray:
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    m = depth > 0
    cam = (np.linalg.inv(view.K) @ np.stack([u[m], v[m], np.ones(m.sum())]) * depth[m]).T
    return (view.R.T @ (cam - view.t).T).T


def distances(points: np.ndarray, meshes) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                            o3d.core.Tensor(m.triangles.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_gt_depth_is_exact_on_the_new_shapes(clutter):
    scene = Scene.from_json(clutter / "scene.json")
    world = WORLDS["clutter"](PRESETS["photo_clutter"].materials, 5)
    pts = np.concatenate([backproject(v, read_pfm(clutter / "gt_depth" / f"{v.stem}.pfm"))
                          for v in scene.views])
    assert np.percentile(distances(pts, world.meshes), 99) < 0.01  # mm
    for role in ("pole", "slats", "crate", "bowl", "steps", "panel"):  # each is seen, and exactly
        on = distances(pts, [m for m in world.meshes if m.role == role]) < 0.01
        assert on.sum() > 20, role
    gt = read_ply(clutter / "gt_points.ply")["xyz"]
    assert np.percentile(distances(gt, world.meshes), 99) < 0.01


def test_gt_depth_reprojects_between_views(clutter):
    """View 0's depth back-projected and projected into view 1 agrees with view 1's depth wherever both
    see the point, and never lands in space that view 1 sees as empty."""
    scene = Scene.from_json(clutter / "scene.json")
    a, b = scene.views[0], scene.views[1]
    pts = backproject(a, read_pfm(clutter / "gt_depth" / "000.pfm"))
    depth_b = read_pfm(clutter / "gt_depth" / "001.pfm")
    seen, _ = visible_in(pts, b.K, b.cam_from_world, depth_b)
    assert seen.mean() > 0.5
    assert free_space_violations(pts, b.K, b.cam_from_world, depth_b).mean() < 2e-3


def test_weak_masks_follow_the_texture(clutter, tmp_path, photo_dir):
    image = cv2.imread(str(clutter / "images" / "000.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    fg = read_pfm(clutter / "gt_depth" / "000.pfm") > 0
    assert (cv2.imread(str(clutter / "weak_masks" / "000.png"), cv2.IMREAD_GRAYSCALE) > 0).mean() < 0.1
    grad_photo = np.abs(np.diff(image, axis=1))[fg[:, 1:] & fg[:, :-1]].mean()
    out = generate("photo_clutter_weak", tmp_path / "w", seed=5, num_views=2, width=200, height=150,
                   texture_dir=photo_dir)
    image = cv2.imread(str(out / "images" / "000.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    weak = cv2.imread(str(out / "weak_masks" / "000.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert not weak[read_pfm(out / "gt_depth" / "000.pfm") == 0].any() and weak.mean() > 0.3
    inner = cv2.erode(weak.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert np.median(np.abs(np.diff(image, axis=1))[inner[:, 1:]]) <= 2.0 and grad_photo > 6.0


def test_bad_texture_folders_fail_clearly(tmp_path, photo_dir):
    empty, junk = tmp_path / "empty", tmp_path / "junk"
    empty.mkdir()
    junk.mkdir()
    (junk / "broken.png").write_bytes(b"not a png")
    cases = [("photo", None, "texture_dir"), ("photo", tmp_path / "missing", "does not exist"),
             ("photo_clutter", empty, "holds no images"), ("rich", junk, "cannot read texture image")]
    for preset, folder, match in cases:
        with pytest.raises(PatchreconError, match=match) as err:
            generate(preset, tmp_path / "out", texture_dir=folder, **TINY)
        assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".*partial*"))
    assert cli(["synth", str(tmp_path / "x"), "--preset", "photo", "--textures", str(empty)]) == 1
    assert cli(["synth", str(tmp_path / "y"), "--preset", "photo_facade", "--textures", str(photo_dir),
                "--views", "2", "--width", "48", "--height", "32"]) == 0
    assert not (tmp_path / "x").exists() and (tmp_path / "y" / "images" / "001.png").exists()


def test_other_presets_keep_their_parameters(tmp_path):
    out = generate("rich", tmp_path / "r", num_views=2, width=48, height=32)
    meta = Scene.from_json(out / "scene.json").meta
    assert "texture_dir" not in meta["synthetic"] and "textures" not in meta


@pytest.mark.realdata
def test_real_photos_texture_a_scene(tmp_path, shared_data):
    folders = sorted(shared_data.glob("*/images"))
    if not folders:
        pytest.skip("no */images folder in the shared data")
    out = generate("photo_clutter", tmp_path / "real", num_views=2, width=64, height=48,
                   texture_dir=folders[0])
    meta = Scene.from_json(out / "scene.json").meta
    assert all((folders[0] / t["image"]).is_file() for t in meta["textures"])
