"""Point-cloud PLY files: ``x y z nx ny nz red green blue`` (float32 ×6, uchar ×3), binary, with
optional extra scalar properties (fusion writes ``views``, the count of views supporting a point).

A small numpy writer rather than open3d, because points can be streamed to disk in parts
(``PlyWriter.append``), the properties are exactly the ones COLMAP's ``fused.ply`` has (open3d would
write doubles) plus the extras, and the file appears atomically. open3d, COLMAP and MeshLab read these files.
``read_ply`` reads the vertex element of binary or ASCII PLY files (also those open3d writes).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..workspace import atomic_path, disk_full_as_error

CHUNK_BYTES = 64 << 20
"""Binary vertex data is read this many bytes at a time."""

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _vertex_dtype(normals: bool, colors: bool, extras: dict[str, str] | None = None) -> np.dtype:
    fields = [(n, "<f4") for n in ("x", "y", "z")]
    if normals:
        fields += [(n, "<f4") for n in ("nx", "ny", "nz")]
    if colors:
        fields += [(n, "u1") for n in ("red", "green", "blue")]
    fields += [(n, np.dtype(t).newbyteorder("<").str) for n, t in (extras or {}).items()]
    return np.dtype(fields)


class PlyWriter:
    """Stream points into a binary PLY; the file appears (atomically) when the block ends cleanly.

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "c.ply"
        >>> with PlyWriter(p, normals=False, colors=True) as w:
        ...     w.append(np.zeros((2, 3)), colors=np.full((2, 3), 255))
        ...     w.append(np.ones((1, 3)), colors=np.zeros((1, 3)))
        >>> read_ply(p)["xyz"].shape, w.count
        ((3, 3), 3)
    """

    def __init__(self, path: Path, normals: bool = True, colors: bool = True,
                 extras: dict[str, str] | None = None):
        """``extras``: more scalar properties after the colours, name → numpy type ('u1', 'f4'...)."""
        self.path = Path(path)
        self.extras = dict(extras or {})
        self.dtype = _vertex_dtype(normals, colors, self.extras)
        self.normals, self.colors = normals, colors
        self.count = 0
        self._body = None

    def __enter__(self) -> PlyWriter:
        with disk_full_as_error(self.path):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._body = tempfile.TemporaryFile(dir=self.path.parent)
        return self

    def append(self, xyz: np.ndarray, normals: np.ndarray | None = None,
               colors: np.ndarray | None = None, **extras: np.ndarray) -> None:
        """Add points: xyz (N, 3); normals (N, 3); colors (N, 3) in 0..255; each extra (N,)."""
        xyz = np.asarray(xyz).reshape(-1, 3)
        rec = np.empty(len(xyz), self.dtype)
        for i, n in enumerate("xyz"):
            rec[n] = xyz[:, i]
        if self.normals:
            nrm = np.asarray(normals).reshape(-1, 3)
            for i, n in enumerate(("nx", "ny", "nz")):
                rec[n] = nrm[:, i]
        if self.colors:
            col = np.clip(np.rint(np.asarray(colors, dtype=np.float32).reshape(-1, 3)), 0, 255)
            for i, n in enumerate(("red", "green", "blue")):
                rec[n] = col[:, i]
        for n in self.extras:
            rec[n] = np.asarray(extras[n]).reshape(-1)
        with disk_full_as_error(self.path):  # the points wait in a temporary file beside the PLY
            self._body.write(rec.tobytes())
        self.count += len(rec)

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._finish()
        finally:
            self._body.close()

    def _finish(self) -> None:
        self._body.flush()
        self._body.seek(0)
        with atomic_path(self.path) as tmp:
            with open(tmp, "wb") as f:
                f.write(_header(self.dtype, self.count))
                shutil.copyfileobj(self._body, f, 16 << 20)
                f.flush()
                os.fsync(f.fileno())


def _header(dtype: np.dtype, count: int) -> bytes:
    names = {"<f4": "float", "|u1": "uchar", "<u2": "ushort", "<i4": "int", "<u4": "uint", "<f8": "double"}
    props = "".join(f"property {names[dtype[n].str]} {n}\n" for n in dtype.names)
    return (f"ply\nformat binary_little_endian 1.0\ncomment written by patchrecon\n"
            f"element vertex {count}\n{props}end_header\n").encode("ascii")


def write_ply(path: Path, xyz: np.ndarray, normals: np.ndarray | None = None,
              colors: np.ndarray | None = None) -> None:
    """Write a point cloud, atomically: xyz (N, 3), optional normals (N, 3), colors (N, 3) 0..255."""
    with PlyWriter(path, normals=normals is not None, colors=colors is not None) as w:
        w.append(xyz, normals, colors)


def read_ply(path: Path, max_points: int | None = None) -> dict:
    """Read the vertices of a PLY file, optionally only ``max_points`` of them (evenly strided).

    Returns ``{"xyz": (N, 3) float64, "normals": (N, 3) float64 or None,
    "colors": (N, 3) uint8 or None, "views": (N,) int64 or None (fusion's count of supporting
    views), "count": vertices in the file}`` (float colours in [0, 1] are
    scaled to 0..255). Binary files are read in chunks, so a subsample of a cloud larger than the
    memory costs only the subsample.
    """
    try:
        with open(path, "rb") as f:
            fmt, elements = _read_header(f)
            count = elements[0][1] if elements else 0
            keep = None
            if max_points is not None and count > max_points:
                keep = np.linspace(0, count - 1, max_points).astype(np.int64)
            vertex = _read_vertices(f, fmt, elements, keep)
    except (OSError, ValueError, UnicodeDecodeError, MemoryError) as e:
        raise PatchreconError(f"cannot read PLY {path}: {e}") from e
    return {**_unpack(vertex), "count": count}


def _read_header(f) -> tuple[str, list]:
    """Format and [(element name, count, [(prop name, dtype str)])] up to end_header."""
    if f.readline().strip() != b"ply":
        raise ValueError("not a PLY file")
    fmt, elements = None, []
    for _ in range(10000):
        line = f.readline().decode("ascii").strip()
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if len(words) < {"format": 2, "element": 3, "property": 3}.get(words[0], 1) \
                or words[0] == "property" and words[1] not in _PLY_TYPES and words[1] != "list":
            raise ValueError(f"bad header line '{line[:80]}'")
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if words[1] == "list":
                elements[-1][2].append((words[-1], "list"))
            else:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    else:
        raise ValueError("no end_header")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ValueError(f"unsupported format {fmt}")
    return fmt, elements


def _read_vertices(f, fmt: str, elements: list, keep: np.ndarray | None) -> np.ndarray:
    """The vertex records (all, or the sorted indices ``keep``) as a structured array."""
    if not elements or elements[0][0] != "vertex":
        raise ValueError("the first element is not 'vertex'")
    _, count, props = elements[0]
    if any(t == "list" for _, t in props):
        raise ValueError("list properties in the vertex element are not supported")
    if fmt == "ascii":
        dtype = np.dtype([(n, t) for n, t in props])
        rows = np.loadtxt(f, dtype=np.float64, max_rows=count, ndmin=2)
        if rows.shape[1:] != (len(props),) and rows.size:
            raise ValueError(f"ASCII vertices have {rows.shape[1]} values, the header "
                             f"{len(props)} properties")
        rows = rows.reshape(-1, len(props))
        if len(rows) != max(count, 0):
            raise ValueError(f"expected {count} vertices, found {len(rows)}")
        out = np.empty(len(rows), dtype)
        for i, n in enumerate(dtype.names):
            out[n] = rows[:, i]
        return out if keep is None else out[keep]
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(n, order + t) for n, t in props])
    parts, chunk = [], max(1, CHUNK_BYTES // dtype.itemsize)
    for start in range(0, count, chunk):
        n = min(chunk, count - start)
        data = np.frombuffer(f.read(n * dtype.itemsize), dtype=dtype)
        if len(data) != n:
            raise ValueError(f"expected {count} vertices, found {start + len(data)}")
        if keep is not None:
            lo, hi = np.searchsorted(keep, [start, start + n])
            data = data[keep[lo:hi] - start]
        parts.append(data.copy() if keep is not None else data)
    return np.concatenate(parts) if parts else np.empty(0, dtype)


def _unpack(v: np.ndarray) -> dict:
    names = v.dtype.names

    def stack(keys):
        return np.stack([v[k].astype(np.float64) for k in keys], 1) if all(k in names for k in keys) else None

    xyz = stack(("x", "y", "z"))
    if xyz is None:
        raise PatchreconError("PLY has no x y z vertex properties")
    colors = stack(("red", "green", "blue"))
    if colors is not None and v["red"].dtype.kind == "f":
        colors = colors * 255.0
    if colors is not None:
        colors = np.clip(np.rint(colors), 0, 255).astype(np.uint8)
    views = v["views"].astype(np.int64) if "views" in names else None
    return {"xyz": xyz, "normals": stack(("nx", "ny", "nz")), "colors": colors, "views": views}
