"""COLMAP dense maps (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

Format (COLMAP ``mvs/mat.h``): an ASCII header ``width&height&channels&`` followed directly by
little-endian float32 values, one channel plane after another, each plane row by row. Depth maps
have 1 channel (0 = invalid), normal maps 3 (unit normals in the *camera* frame, facing the camera).
The values are indexed by pixel, so COLMAP's +0.5 pixel-centre offset does not matter here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..workspace import atomic_path

_MAX_HEADER = 64


def dense_map_name(image_name: str, kind: str = "geometric") -> str:
    """File name COLMAP uses for the map of ``image_name`` (``kind``: 'geometric' or 'photometric').

    Example:
        >>> dense_map_name("sub/img01.jpg")
        'sub/img01.jpg.geometric.bin'
    """
    return f"{image_name}.{kind}.bin"


def write_colmap_array(path: Path, array: np.ndarray) -> None:
    """Write an (H, W) or (H, W, C) array as a COLMAP dense ``.bin`` map, atomically.

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "d.bin"
        >>> write_colmap_array(p, np.zeros((2, 3), np.float32))
        >>> p.read_bytes()[:6]
        b'3&2&1&'
    """
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3:
        raise ValueError(f"COLMAP maps are (H, W) or (H, W, C), got {array.shape}")
    h, w, c = array.shape
    planes = np.ascontiguousarray(array.transpose(2, 0, 1)).astype("<f4")  # (C, H, W)
    with atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as f:
            f.write(f"{w}&{h}&{c}&".encode("ascii"))
            f.write(planes.tobytes())


def read_colmap_array(path: Path) -> np.ndarray:
    """Read a COLMAP dense ``.bin`` map → float32 (H, W) for 1 channel, else (H, W, C)."""
    try:
        raw = Path(path).read_bytes()
        w, h, c, offset = _parse_header(raw)
        data = np.frombuffer(raw, dtype="<f4", offset=offset)
        if data.size != w * h * c:
            raise ValueError(f"expected {w * h * c} values for {w}x{h}x{c}, found {data.size}")
    except (OSError, ValueError) as e:
        raise PatchreconError(f"cannot read COLMAP map {path}: {e}") from e
    planes = data.reshape(c, h, w)
    return planes[0].copy() if c == 1 else np.ascontiguousarray(planes.transpose(1, 2, 0))


def _parse_header(raw: bytes) -> tuple[int, int, int, int]:
    """(width, height, channels, byte offset of the data) from the ``w&h&c&`` header."""
    head = raw[:_MAX_HEADER]
    fields = head.split(b"&", 3)
    if len(fields) < 4:
        raise ValueError("no 'width&height&channels&' header")
    try:
        w, h, c = (int(x) for x in fields[:3])
    except ValueError as e:
        raise ValueError(f"bad header {head[:32]!r}") from e
    if w <= 0 or h <= 0 or c <= 0:
        raise ValueError(f"bad size {w}x{h}x{c}")
    offset = sum(len(x) for x in fields[:3]) + 3
    return w, h, c, offset
