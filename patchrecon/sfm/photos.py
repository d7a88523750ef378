"""The photos of an SfM run: which files are images, which can be read, their sizes.

The user's folder is only read: the run works from this staging list, and pycolmap reads the
photos in place (``image_names``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap

from ..errors import PatchreconError
from ..log import logger
from ..utils import list_images

MIN_IMAGES = 3
_JPEG_TAIL = 4096


@dataclass
class PhotoSet:
    """Usable photos of a folder (names relative to ``root``, sorted) and what was skipped."""

    root: Path
    names: list[str]
    sizes: dict[str, tuple[int, int]]
    """name → (width, height)."""
    skipped: dict[str, str] = field(default_factory=dict)
    """name → why it was skipped (unreadable, truncated)."""

    def __len__(self) -> int:
        return len(self.names)

    def fingerprint(self) -> str:
        """Hash of the folder, the names, sizes and byte counts: tells one run's inputs from another's."""
        h = hashlib.sha1(str(self.root.resolve()).encode())
        for n in self.names:
            h.update(f"{n}:{self.sizes[n]}:{(self.root / n).stat().st_size};".encode())
        return h.hexdigest()


def collect_photos(folder: Path, min_images: int = MIN_IMAGES) -> PhotoSet:
    """List and check the photos in ``folder``; unreadable ones are skipped with one warning.

    Raises PatchreconError for a missing folder, no images, or fewer than ``min_images`` usable ones.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise PatchreconError(f"image folder {folder} does not exist")
    paths = list_images(folder)
    if not paths:
        raise PatchreconError(f"no images (.jpg, .png, .tif, ...) in {folder}")
    sizes, skipped = {}, {}
    for p in paths:
        size, why = probe_image(p)
        if size is None:
            skipped[p.name] = why
        else:
            sizes[p.name] = size
    if skipped:
        logger.warning(f"skipped {len(skipped)} unreadable image(s): "
                       + ", ".join(f"{n} ({w})" for n, w in skipped.items()))
    if len(sizes) < min_images:
        raise PatchreconError(f"{len(sizes)} usable image(s) in {folder}: SfM needs at least {min_images}")
    return PhotoSet(root=folder, names=sorted(sizes), sizes=sizes, skipped=skipped)


def probe_image(path: Path) -> tuple[tuple[int, int] | None, str]:
    """((width, height), '') for an image pycolmap can read, else (None, reason)."""
    try:
        bitmap = pycolmap.Bitmap.read(path, False)
    except Exception as e:  # noqa: BLE001 - any reader failure means unreadable
        return None, str(e) or "unreadable"
    if bitmap is None or bitmap.width == 0 or bitmap.height == 0:
        return None, "unreadable"
    if path.suffix.lower() in (".jpg", ".jpeg") and not _jpeg_complete(path):
        return None, "truncated JPEG"
    return (int(bitmap.width), int(bitmap.height)), ""


def _jpeg_complete(path: Path) -> bool:
    """A JPEG ends with an end-of-image marker (FF D9), possibly followed by a little trailer."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        size = f.tell()
        f.seek(max(0, size - _JPEG_TAIL))
        tail = f.read()
    return b"\xff\xd9" in tail
