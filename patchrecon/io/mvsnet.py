"""MVSNet dataset files: ``cams/<id>_cam.txt`` (camera + depth range) and ``pair.txt`` (sources).

``cam.txt``::

    extrinsic
    r11 r12 r13 t1          4x4 world→camera
    ...
    0 0 0 1

    intrinsic
    fx 0 cx                 3x3 K
    0 fy cy
    0 0 1

    DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM DEPTH_MAX]      (MVSNet)
    DEPTH_MIN DEPTH_MAX                                 (PatchmatchNet's reading of the line)

With 4 values both conventions agree (min = first, max = last); with 3 only MVSNet makes sense; with
2 the line is ambiguous and ``detect_cam_format`` decides from the scene geometry or refuses.
patchrecon writes the 4-value MVSNet line, which both families read correctly.
K is written and read as is: patchrecon's K uses OpenCV pixel centres, as MVSNet's warping does.

``pair.txt``: the number of views, then per view a line with its id and a line
``N src score src score ...`` sorted by decreasing score.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..workspace import write_text_atomic

CAM_FORMATS = ("auto", "mvsnet", "patchmatchnet")


@dataclass
class MVSNetCam:
    """One parsed cam.txt; ``depth_values`` is the raw last line (0 to 4 numbers)."""

    extrinsic: np.ndarray
    """(4, 4) world→camera."""
    K: np.ndarray
    """(3, 3) intrinsics."""
    depth_values: tuple[float, ...] = ()

    @property
    def cam_from_world(self) -> np.ndarray:
        """(3, 4) [R|t]."""
        return self.extrinsic[:3]


def cam_name(index: int) -> str:
    """MVSNet file name of view ``index``.

    Example:
        >>> cam_name(7)
        '00000007_cam.txt'
    """
    return f"{index:08d}_cam.txt"


def _fmt(x: float) -> str:
    return f"{float(x):.10g}"


def format_cam(K: np.ndarray, cam_from_world: np.ndarray, depth_min: float, depth_max: float,
               depth_num: int = 192, cam_format: str = "mvsnet") -> str:
    """cam.txt text; ``cam_format`` 'mvsnet' writes ``MIN INTERVAL NUM MAX``, 'patchmatchnet' ``MIN MAX``."""
    E = np.eye(4)
    E[:3] = np.asarray(cam_from_world, dtype=np.float64).reshape(-1, 4)[:3]
    rows = ["extrinsic", *(" ".join(_fmt(x) for x in r) for r in E), "", "intrinsic",
            *(" ".join(_fmt(x) for x in r) for r in np.asarray(K, dtype=np.float64).reshape(3, 3)), ""]
    if cam_format == "mvsnet":
        interval = (depth_max - depth_min) / max(depth_num - 1, 1)
        rows.append(f"{_fmt(depth_min)} {_fmt(interval)} {int(depth_num)} {_fmt(depth_max)}")
    elif cam_format == "patchmatchnet":
        rows.append(f"{_fmt(depth_min)} {_fmt(depth_max)}")
    else:
        raise PatchreconError(f"unknown cam format '{cam_format}' (choose mvsnet or patchmatchnet)")
    return "\n".join(rows) + "\n"


def write_cam(path: Path, K: np.ndarray, cam_from_world: np.ndarray, depth_min: float, depth_max: float,
              depth_num: int = 192, cam_format: str = "mvsnet") -> None:
    """Write one cam.txt atomically (see ``format_cam``)."""
    write_text_atomic(Path(path), format_cam(K, cam_from_world, depth_min, depth_max, depth_num, cam_format))


def read_cam(path: Path) -> MVSNetCam:
    """Parse a cam.txt (tolerant of blank lines and spacing); raises PatchreconError naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise PatchreconError(f"cannot read {path}: {e}") from e
    try:
        tokens = text.split()
        e0, i0 = tokens.index("extrinsic"), tokens.index("intrinsic")
        E = np.array(tokens[e0 + 1:e0 + 17], dtype=np.float64).reshape(4, 4)
        K = np.array(tokens[i0 + 1:i0 + 10], dtype=np.float64).reshape(3, 3)
        depth = tuple(float(x) for x in tokens[i0 + 10:])
    except ValueError as e:
        raise PatchreconError(f"{path} is not an MVSNet cam.txt ({e})") from e
    if len(depth) > 4:
        raise PatchreconError(f"{path}: the depth line has {len(depth)} values (expected 2 to 4)")
    return MVSNetCam(extrinsic=E, K=K, depth_values=depth)


def cam_depth_range(cam: MVSNetCam, cam_format: str, depth_num: int = 192) -> tuple[float, float] | None:
    """(depth_min, depth_max) of a cam under a resolved convention; None when the file has no depth line.


    ``depth_num`` is MVSNet's DEPTH_NUM when the file gives only ``MIN INTERVAL``.

    Example:
        >>> c = MVSNetCam(np.eye(4), np.eye(3), (425.0, 2.5))
        >>> cam_depth_range(c, "mvsnet", 192)
        (425.0, 902.5)
        >>> cam_depth_range(MVSNetCam(np.eye(4), np.eye(3), (425.0, 935.0)), "patchmatchnet")
        (425.0, 935.0)
    """
    v = cam.depth_values
    if len(v) == 0:
        return None
    if len(v) == 1:
        raise PatchreconError("a cam.txt depth line with a single value cannot give a depth range")
    if len(v) == 4:
        return v[0], v[3]
    if len(v) == 3:
        return v[0], v[0] + v[1] * (v[2] - 1)
    if cam_format == "mvsnet":
        return v[0], v[0] + v[1] * (depth_num - 1)
    if cam_format == "patchmatchnet":
        if v[1] <= v[0]:
            raise PatchreconError(f"depth line '{v[0]:g} {v[1]:g}' read as DEPTH_MIN DEPTH_MAX has "
                                  "max <= min (an MVSNet DEPTH_INTERVAL? try --cam-format mvsnet)")
        return v[0], v[1]
    raise PatchreconError(f"unknown cam format '{cam_format}' (choose mvsnet or patchmatchnet)")


def detect_cam_format(cams: list[MVSNetCam], centre_depths: np.ndarray | None = None,
                      depth_num: int = 192, min_agree: float = 0.8) -> str:
    """Decide how a dataset's 2-value depth lines read: 'mvsnet' (MIN INTERVAL) or 'patchmatchnet' (MIN MAX).

    Lines with 3 or 4 values are unambiguous. For ``a b`` lines: ``b <= a`` cannot be a maximum, so it is
    MVSNet. Otherwise ``centre_depths`` (camera-z of the scene centre per cam, NaN where unknown, e.g.
    from the intersection of the optical axes) decides: a maximum must lie beyond the scene centre, an
    interval must be small beside it (< 10 %) with the centre inside ``a + (DEPTH_NUM - 1)·b``.
    Exactly one reading must fit at least ``min_agree`` of the cams, else PatchreconError asks for
    ``--cam-format``.
    """
    two = [i for i, c in enumerate(cams) if len(c.depth_values) == 2]
    if not two:
        return "mvsnet"
    a = np.array([cams[i].depth_values[0] for i in two])
    b = np.array([cams[i].depth_values[1] for i in two])
    if np.all(b <= a):
        return "mvsnet"
    z = np.full(len(two), np.nan) if centre_depths is None else np.asarray(centre_depths, float)[two]
    known = np.isfinite(z) & (z > 0)
    if known.mean() >= min_agree:
        zk, ak, bk = z[known], a[known], b[known]
        max_fit = np.mean((bk > ak) & (zk >= ak) & (zk <= bk))
        interval_fit = np.mean((bk < 0.1 * zk) & (zk >= ak) & (zk <= ak + (depth_num - 1) * bk))
        if max_fit >= min_agree and interval_fit < min_agree:
            return "patchmatchnet"
        if interval_fit >= min_agree and max_fit < min_agree:
            return "mvsnet"
    raise PatchreconError(
        f"cannot tell if the cam.txt depth lines ('{a[0]:g} {b[0]:g}' ...) mean DEPTH_MIN DEPTH_INTERVAL "
        "(MVSNet) or DEPTH_MIN DEPTH_MAX (PatchmatchNet): pass --cam-format mvsnet|patchmatchnet")


def format_pair(pairs: dict[int, tuple[list[int], list[float]]]) -> str:
    """pair.txt text for ``{ref: (sources best first, scores)}``."""
    lines = [str(len(pairs))]
    for ref, (srcs, scores) in pairs.items():
        lines.append(str(int(ref)))
        items = [f"{int(s)} {float(w):.6g}" for s, w in zip(srcs, scores, strict=True)]
        lines.append(" ".join([str(len(srcs)), *items]))
    return "\n".join(lines) + "\n"


def write_pair(path: Path, pairs: dict[int, tuple[list[int], list[float]]]) -> None:
    """Write pair.txt atomically.

    Example:
        >>> import tempfile
        >>> p = Path(tempfile.mkdtemp()) / "pair.txt"
        >>> write_pair(p, {0: ([1, 2], [3.5, 1.0]), 1: ([0], [3.5]), 2: ([], [])})
        >>> read_pair(p)[0]
        ([1, 2], [3.5, 1.0])
    """
    for ref, (srcs, scores) in pairs.items():
        if len(srcs) != len(scores):
            raise ValueError(f"view {ref}: {len(srcs)} sources but {len(scores)} scores")
    write_text_atomic(Path(path), format_pair(pairs))


def read_pair(path: Path) -> dict[int, tuple[list[int], list[float]]]:
    """Parse pair.txt → ``{ref: (sources, scores)}`` in file order; lines without scores get NaN scores."""
    path = Path(path)
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
        count = int(lines[0][0])
        pairs: dict[int, tuple[list[int], list[float]]] = {}
        for k in range(count):
            ref = int(lines[1 + 2 * k][0])
            row = lines[2 + 2 * k]
            n = int(row[0])
            if len(row) == 2 * n + 1:
                pairs[ref] = ([int(x) for x in row[1::2]], [float(x) for x in row[2::2]])
            elif len(row) == n + 1:
                pairs[ref] = ([int(x) for x in row[1:]], [float("nan")] * n)
            else:
                raise ValueError(f"view {ref}: {n} sources announced, {len(row) - 1} values given")
    except (OSError, UnicodeDecodeError, IndexError, ValueError) as e:
        raise PatchreconError(f"{path} is not a valid pair.txt ({e})") from e
    return pairs


# -- the index → image name mapping and the whole export ----------------------------------------------
IMAGE_NAMES = "image_names.txt"
"""``cams/image_names.txt``: ``<8-digit id> <image name in ../images>`` per line. MVSNet loaders expect
``images/<id>.jpg``; patchrecon keeps the workspace images under their own names (COLMAP layout), and
this file tells which one each id is."""


def write_image_names(cams_dir: Path, names: list[str]) -> None:
    lines = ["# MVSNet id -> image file in ../images (written by patchrecon)"]
    lines += [f"{i:08d} {name}" for i, name in enumerate(names)]
    write_text_atomic(Path(cams_dir) / IMAGE_NAMES, "\n".join(lines) + "\n")


def read_image_names(cams_dir: Path) -> dict[int, str] | None:
    """The id → image name mapping of ``cams_dir``, or None when the folder has none."""
    path = Path(cams_dir) / IMAGE_NAMES
    if not path.exists():
        return None
    names = {}
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise PatchreconError(f"cannot read {path}: {e}") from e
    for ln in text.splitlines():
        if ln.strip() and not ln.lstrip().startswith("#"):
            key, _, name = ln.strip().partition(" ")
            try:
                names[int(key)] = name.strip()
            except ValueError as e:
                raise PatchreconError(f"{path}: bad line '{ln}'") from e
    return names


def write_mvsnet_export(scene, root: Path, depth_num: int = 192) -> None:
    """Write ``root/cams/<id>_cam.txt`` (4-value depth line), ``cams/image_names.txt`` and ``root/pair.txt``
    for a ``patchrecon.scene.Scene``; id i is ``scene.views[i]``. Stale cam files of a bigger scene go."""
    cams = Path(root) / "cams"
    cams.mkdir(parents=True, exist_ok=True)
    for old in cams.glob("*_cam.txt"):
        old.unlink()
    for i, v in enumerate(scene.views):
        write_cam(cams / cam_name(i), v.K, v.cam_from_world, v.depth_min, v.depth_max, depth_num)
    write_image_names(cams, [v.name for v in scene.views])
    pairs = {i: (list(v.sources), list(v.scores)) for i, v in enumerate(scene.views)}
    write_pair(Path(root) / "pair.txt", pairs)
