"""COLMAP sparse models through pycolmap: read/write (text or binary), image-name matching, known cameras.

A COLMAP model folder holds ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``; pycolmap 4
adds ``rigs`` and ``frames``). ``cam_from_world`` here is the 3x4 world→camera [R|t] as in
patchrecon's Scene; intrinsics stay in COLMAP's pixel convention (see ``scene.colmap_to_opencv_K``).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import PatchreconError

MODEL_FILES = ("cameras", "images", "points3D")


def is_model_dir(path: Path) -> bool:
    """True when ``path`` holds a complete COLMAP model, binary or text."""
    path = Path(path)
    return any(all((path / f"{f}{ext}").is_file() for f in MODEL_FILES) for ext in (".bin", ".txt"))


def find_model_dir(path: Path) -> Path:
    """The model folder at ``path``, or its largest numbered sub-model (``sparse/0``, ``sparse/1``...).

    Raises PatchreconError when neither exists.
    """
    path = Path(path)
    if not path.is_dir():
        raise PatchreconError(f"COLMAP model folder {path} not found")
    if is_model_dir(path):
        return path
    subs = [p for p in sorted(path.iterdir()) if p.is_dir() and is_model_dir(p)]
    if not subs:
        raise PatchreconError(f"{path} holds no COLMAP model (cameras, images, points3D as .bin or .txt)")
    return max(subs, key=lambda p: sum(f.stat().st_size for f in p.iterdir() if f.is_file()))


def read_model(path: Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model (text or binary; a parent of numbered models takes the largest)."""
    model_dir = find_model_dir(path)
    try:
        return pycolmap.Reconstruction(model_dir)
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with its check message
        raise PatchreconError(f"cannot read COLMAP model {model_dir}: {e}") from e


def write_model(rec: pycolmap.Reconstruction, path: Path, text: bool = False) -> Path:
    """Write ``rec`` into folder ``path`` (binary unless ``text``), replacing it atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        rec.write_text(tmp) if text else rec.write_binary(tmp)
        replace_dir(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def replace_dir(src: Path, dst: Path) -> None:
    """Move folder ``src`` onto ``dst`` (an existing ``dst`` is removed first)."""
    dst = Path(dst)
    if dst.exists():
        shutil.rmtree(dst)
    Path(src).rename(dst)


# -- image names ------------------------------------------------------------------------------------
def _keys(name: str) -> tuple[str, str, str]:
    p = Path(name)
    return name, p.name.lower(), p.stem.lower()


def match_image_names(model_names: list[str], photo_names: list[str]) -> dict[str, str]:
    """Map model image names to photo names: exact, else same file name, else same stem (no case).

    A looser key is used only where it is unique on both sides, so a match is never a guess.

    Example:
        >>> match_image_names(["images/a.png", "B.png", "c.png"], ["a.png", "b.png", "d.png"])
        {'images/a.png': 'a.png', 'B.png': 'b.png'}
    """
    mapping: dict[str, str] = {}
    for level in range(3):
        left = [m for m in model_names if m not in mapping]
        taken = set(mapping.values())
        right = [p for p in photo_names if p not in taken]
        model_keys = _unique_index(left, level)
        photo_keys = _unique_index(right, level)
        for key, m in model_keys.items():
            if key in photo_keys:
                mapping[m] = photo_keys[key]
    return mapping


def _unique_index(names: list[str], level: int) -> dict[str, str]:
    index: dict[str, str | None] = {}
    for n in names:
        key = _keys(n)[level]
        index[key] = None if key in index else n
    return {k: v for k, v in index.items() if v is not None}


def check_name_match(mapping: dict[str, str], model_names: list[str], photo_names: list[str],
                     what: str, min_images: int = 3) -> None:
    """PatchreconError when fewer than ``min_images`` model images match a photo; lists a few names."""
    if len(mapping) >= min_images:
        return
    show = lambda names: ", ".join(sorted(names)[:4]) + (" ..." if len(names) > 4 else "")  # noqa: E731
    raise PatchreconError(
        f"image names of {what} do not match the photos ({len(mapping)} of {len(model_names)} match): "
        f"model has {show(model_names) or 'no images'}; photos are {show(photo_names) or 'none'}")


# -- poses and statistics ---------------------------------------------------------------------------
def poses_by_name(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """Registered image name → (3, 4) world→camera [R|t]."""
    return {im.name: np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
            for im in rec.images.values() if im.has_pose}


def model_stats(rec: pycolmap.Reconstruction) -> dict:
    """Counts of a model: registered images, points, observations, mean reprojection error (px)."""
    return {"registered": int(rec.num_reg_images()), "images": int(rec.num_images()),
            "points": int(rec.num_points3D()), "observations": int(rec.compute_num_observations()),
            "mean_reproj_error": float(rec.compute_mean_reprojection_error())}


def largest_model(recs: dict[int, pycolmap.Reconstruction]) -> pycolmap.Reconstruction | None:
    """The model with most registered images (ties: most points); None for no model."""
    if not recs:
        return None
    return max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))


# -- known cameras ----------------------------------------------------------------------------------
def _copy_camera(cam: pycolmap.Camera, camera_id: int) -> pycolmap.Camera:
    return pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height,
                           params=np.asarray(cam.params), camera_id=camera_id)


def write_known_cameras_to_database(db_path: Path, known: pycolmap.Reconstruction,
                                    photo_to_model: dict[str, str]) -> None:
    """Set the database camera of each photo to its known intrinsics (prior focal length on).

    Geometric verification then uses calibrated (essential-matrix) geometry.
    """
    by_name = {im.name: im for im in known.images.values()}
    with pycolmap.Database.open(db_path) as db:
        for im in db.read_all_images():
            model_im = by_name.get(photo_to_model.get(im.name, ""))
            if model_im is None:
                continue
            cam = _copy_camera(known.cameras[model_im.camera_id], im.camera_id)
            cam.has_prior_focal_length = True
            db.update_camera(cam)


def reconstruction_from_known(db_path: Path, known: pycolmap.Reconstruction,
                              photo_to_model: dict[str, str]) -> pycolmap.Reconstruction:
    """A reconstruction (no points) with the database's image and camera ids and the known poses.

    ``photo_to_model`` maps database (photo) names to model names; database images without a known
    pose are left out. Every image gets its own camera and a trivial rig/frame, as in the database.
    """
    by_name = {im.name: im for im in known.images.values() if im.has_pose}
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(db_path) as db:
        images = db.read_all_images()
    for im in images:
        model_im = by_name.get(photo_to_model.get(im.name, ""))
        if model_im is None:
            continue
        if not rec.exists_camera(im.camera_id):
            rec.add_camera_with_trivial_rig(_copy_camera(known.cameras[model_im.camera_id], im.camera_id))
        new = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(new, model_im.cam_from_world())
    return rec
