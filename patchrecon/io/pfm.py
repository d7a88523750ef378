"""PFM images (MVSNet depth maps): float32, 1 or 3 channels, stored bottom row first."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..workspace import atomic_path


def write_pfm(path: Path, image: np.ndarray) -> None:
    """Write an (H, W) or (H, W, 3) array as little-endian PFM, atomically.

    Example:
        >>> import tempfile, os
        >>> p = Path(tempfile.mkdtemp()) / "d.pfm"
        >>> write_pfm(p, np.arange(6, dtype=np.float32).reshape(2, 3))
        >>> read_pfm(p)[1].tolist()
        [3.0, 4.0, 5.0]
    """
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        header = b"Pf"
    elif image.ndim == 3 and image.shape[2] == 3:
        header = b"PF"
    else:
        raise ValueError(f"PFM needs (H, W) or (H, W, 3), got {image.shape}")
    h, w = image.shape[:2]
    with atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as f:
            f.write(header + b"\n" + f"{w} {h}\n".encode() + b"-1\n")
            f.write(np.ascontiguousarray(np.flipud(image)).astype("<f4").tobytes())


def read_pfm(path: Path) -> np.ndarray:
    """Read a PFM file → float32 (H, W) or (H, W, 3), top row first."""
    try:
        with open(path, "rb") as f:
            kind = f.readline().strip()
            dims = re.match(rb"^\s*(\d+)\s+(\d+)\s*$", f.readline())
            scale = float(f.readline().strip())
            if kind not in (b"Pf", b"PF") or dims is None:
                raise ValueError("bad header")
            w, h = int(dims.group(1)), int(dims.group(2))
            c = 3 if kind == b"PF" else 1
            data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
            if data.size != w * h * c:
                raise ValueError(f"expected {w * h * c} values, found {data.size}")
    except (OSError, ValueError) as e:
        raise PatchreconError(f"cannot read PFM {path}: {e}") from e
    image = data.reshape(h, w, c) if c == 3 else data.reshape(h, w)
    return np.flipud(image).astype(np.float32)
