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
    if not paths and not broken_links(folder):
        raise PatchreconError(f"no images (.jpg, .png, .tif, ...) in {folder}{_subfolder_hint(folder)}")
    sizes, skipped = {}, {}
    for p in broken_links(folder):
        skipped[p.name] = "broken symbolic link"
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


def _subfolder_hint(folder: Path) -> str:
    """'; its subfolders hold images: a (5), b (2). Pass one of them …' for the subfolders of
    ``folder`` that hold images (at most 3 named; photos are not searched below the folder given),
    '' when none does."""
    try:
        held = {d.name: len(list_images(d)) for d in sorted(folder.iterdir()) if d.is_dir()}
    except OSError:  # (a subfolder we may not list: no hint)
        return ""
    held = {name: n for name, n in held.items() if n}
    if not held:
        return ""
    named = ", ".join(f"{name} ({n})" for name, n in list(held.items())[:3])
    named += ", ..." if len(held) > 3 else ""
    return f"; its subfolders hold images: {named}. Pass one of them (subfolders are not searched)"


MAX_PIXELS = 1 << 28
"""Photos whose header claims more pixels than this (268 Mpx) are skipped before decoding."""


def broken_links(folder: Path) -> list[Path]:
    """Symbolic links with an image extension whose target is missing (``list_images`` passes them over)."""
    from ..utils import IMAGE_EXTS

    return sorted(p for p in Path(folder).iterdir()
                  if p.is_symlink() and not p.exists() and p.suffix.lower() in IMAGE_EXTS)


def probe_image(path: Path) -> tuple[tuple[int, int] | None, str]:
    """((width, height), '') for an image pycolmap can read, else (None, reason)."""
    try:
        claimed = header_size(path)
    except OSError as e:
        return None, f"unreadable ({e.strerror or e})"
    if claimed is not None and claimed[0] * claimed[1] > MAX_PIXELS:
        return None, f"{claimed[0]}x{claimed[1]} pixels claimed: more than {MAX_PIXELS}"
    if claimed is not None and 0 in claimed:
        return None, "zero-size image"
    if path.suffix.lower() == ".png" and not _png_complete(path):  # (before libpng reports it on stderr)
        return None, "truncated PNG"
    try:
        bitmap = pycolmap.Bitmap.read(path, False)
    except Exception as e:  # noqa: BLE001 - any reader failure means unreadable
        return None, str(e) or "unreadable"
    if bitmap is None or bitmap.width == 0 or bitmap.height == 0:
        return None, "unreadable"
    if path.suffix.lower() in (".jpg", ".jpeg") and not _jpeg_complete(path):
        return None, "truncated JPEG"
    return (int(bitmap.width), int(bitmap.height)), ""


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_complete(path: Path) -> bool:
    """False when the PNG's chunks (length, type, data, CRC each) run out before its IEND chunk: a
    cut-off file, which libpng decodes in part (the rows it has, the rest blank). Files without the
    PNG signature: True (the decoder decides). Reads only the chunks' 8-byte headers."""
    size = Path(path).stat().st_size
    with open(path, "rb") as f:
        if f.read(len(PNG_SIGNATURE)) != PNG_SIGNATURE:
            return True
        pos = len(PNG_SIGNATURE)
        while pos + 8 <= size:
            f.seek(pos)
            head = f.read(8)
            if head[4:] == b"IEND":
                return True
            pos += 12 + int.from_bytes(head[:4], "big")
    return False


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


def header_size(path: Path) -> tuple[int, int] | None:
    """(width, height) a PNG or JPEG header claims, without decoding; None for other files.

    Example:
        >>> import tempfile, struct
        >>> p = Path(tempfile.mkdtemp()) / "a.png"
        >>> _ = p.write_bytes(b"\\x89PNG\\r\\n\\x1a\\n" + struct.pack(">I4sII", 13, b"IHDR", 70000, 50000))
        >>> header_size(p)
        (70000, 50000)
    """
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR" and len(head) >= 24:
        return tuple(int.from_bytes(head[i:i + 4], "big") for i in (16, 20))
    if head[:2] == b"\xff\xd8":
        return _jpeg_frame_size(head)
    return None


def _jpeg_frame_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of the first SOFn segment (baseline, progressive, lossless ...)."""
    pos = 2
    while pos + 9 <= len(data) and data[pos] == 0xFF:
        marker = data[pos + 1]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[pos + 7:pos + 9], "big"), int.from_bytes(data[pos + 5:pos + 7], "big")
        if marker == 0xFF:
            pos += 1
        elif marker == 0x01 or 0xD0 <= marker <= 0xD7:
            pos += 2
        else:
            pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    return None
