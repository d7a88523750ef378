"""COLMAP sparse models through pycolmap: read/write (text or binary), image-name matching, known cameras.

A COLMAP model folder holds ``cameras``, ``images`` and ``points3D`` (``.bin`` or ``.txt``; pycolmap 4
adds ``rigs`` and ``frames``). ``cam_from_world`` here is the 3x4 world→camera [R|t] as in
patchrecon's Scene; intrinsics stay in COLMAP's pixel convention (see ``scene.colmap_to_opencv_K``).
"""

from __future__ import annotations

import shutil
import struct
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
    """Read a COLMAP model (text or binary; a parent of numbered models takes the largest).

    A binary model's layout is checked first (``check_binary_model``): pycolmap loops forever on a
    cut-off image name and allocates whatever a count claims.
    """
    model_dir = find_model_dir(path)
    try:
        if all((model_dir / f"{f}.bin").is_file() for f in MODEL_FILES):
            check_binary_model(model_dir)
        return pycolmap.Reconstruction(model_dir)
    except (Exception, MemoryError) as e:  # pycolmap raises ValueError/RuntimeError with its check message
        raise PatchreconError(f"cannot read COLMAP model {model_dir}: {e}") from e


# -- the binary layout (COLMAP's reconstruction_io_binary) -------------------------------------------
class _Cursor:
    """Little-endian reads from a file's bytes; ValueError at the first read past the end."""

    def __init__(self, path: Path) -> None:
        self.name, self.data, self.pos = path.name, path.read_bytes(), 0

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise ValueError(f"{self.name} ends at byte {len(self.data)} inside a record")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def skip(self, count: int, size: int) -> None:
        if count * size > len(self.data) - self.pos:
            raise ValueError(f"{self.name} announces {count} entries of {size} bytes, holds "
                             f"{len(self.data) - self.pos}")
        self.pos += count * size

    def count(self, record_size: int) -> int:
        """A u64 count of records of at least ``record_size`` bytes that must fit in the rest."""
        (n,) = self.take("Q")
        self.skip(n, record_size)
        self.pos -= n * record_size
        return n

    def name_z(self) -> None:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise ValueError(f"{self.name}: an image name has no terminating NUL")
        self.pos = end + 1

    def done(self) -> None:
        if self.pos != len(self.data):
            raise ValueError(f"{self.name}: {len(self.data) - self.pos} bytes after the last record")


def _num_params(model_id: int) -> int:
    try:
        model = pycolmap.CameraModelId(model_id)
        return len(pycolmap.Camera.create_from_model_id(1, model, 1.0, 1, 1).params)
    except (ValueError, TypeError, RuntimeError) as e:
        raise ValueError(f"cameras.bin: unknown camera model id {model_id}") from e


def _check_cameras(c: _Cursor) -> None:
    for _ in range(c.count(24)):
        _, model_id, _, _ = c.take("IiQQ")
        c.skip(_num_params(model_id), 8)


def _check_images(c: _Cursor) -> None:
    for _ in range(c.count(69)):
        c.take("I7dI")
        c.name_z()
        (n,) = c.take("Q")
        c.skip(n, 24)


def _check_points(c: _Cursor) -> None:
    for _ in range(c.count(51)):
        c.take("Q3d3BdQ")
        c.pos -= 8
        (n,) = c.take("Q")
        c.skip(n, 8)


def _check_rigs(c: _Cursor) -> None:
    for _ in range(c.count(8)):
        _, sensors = c.take("II")
        if sensors:
            c.take("iI")
        for _ in range(max(sensors - 1, 0)):
            _, _, has_pose = c.take("iIB")
            if has_pose:
                c.take("7d")


def _check_frames(c: _Cursor) -> None:
    for _ in range(c.count(64)):
        c.take("II7d")
        (n,) = c.take("I")
        c.skip(n, 16)


_BINARY_CHECKS = {"cameras": _check_cameras, "images": _check_images, "points3D": _check_points,
                  "rigs": _check_rigs, "frames": _check_frames}


def check_binary_model(model_dir: Path) -> None:
    """ValueError naming the file when a binary model's counts, names or sizes do not add up."""
    for name, check in _BINARY_CHECKS.items():
        path = Path(model_dir) / f"{name}.bin"
        if path.is_file():
            cursor = _Cursor(path)
            check(cursor)
            cursor.done()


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
