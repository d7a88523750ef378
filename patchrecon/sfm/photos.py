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
    """False when the main image's scan data has no end-of-image marker (FF D9): a cut-off file.

    Segments before the scan (EXIF with its thumbnail, ...) are skipped by their lengths, so data
    appended after the image (motion photos) does not count against it. Unparsable headers: True
    (the decoder already read the file).
    """
    data = Path(path).read_bytes()
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return True
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
        elif marker == 0xDA:  # start of scan: entropy-coded data never holds FF D9 before the end
            return b"\xff\xd9" in data[pos:]
        elif marker == 0x01 or 0xD0 <= marker <= 0xD7:
            pos += 2
        else:
            pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return False
