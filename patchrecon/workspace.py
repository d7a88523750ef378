"""Every on-disk path of an output folder, atomic writes, stage markers and the run summary.

An output folder is also a COLMAP dense workspace::

    OUT/
      images/                 undistorted photos (PINHOLE)
      sparse/                 COLMAP model (cameras/images/points3D .bin) of the undistorted images
      stereo/depth_maps/      <image name>.geometric.bin (COLMAP dense format)
      stereo/normal_maps/     <image name>.geometric.bin
      scene.json              cameras, sources, best source, depth ranges (see scene.py)
      cams/ pair.txt          MVSNet export of the same scene
      depth/                  <stem>.depth.pfm, <stem>.conf.pfm, <stem>.depth.png previews
      checkpoints/            network weights adapted on this scene
      fused.ply mesh.ply      results
      config.yaml             the resolved config of the latest run
      summary.json            what each stage did (counts, wall time, peak memory)
      logs/                   third-party logs (pycolmap)
      .lock                   the pid of the `run` working in the folder (see ``Workspace.lock``)
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import PatchreconError

DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
LOW_SPACE = 1 << 20
"""A write that fails without an errno while less than this is free counts as a full disk."""


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    A killed or failed write never leaves a half-written file under the final name; a full disk
    becomes a PatchreconError naming the file and the free space (``disk_full_as_error``).
    The temp name keeps the suffix so libraries that dispatch on it (cv2, open3d) still work.
    """
    path = Path(path)
    with disk_full_as_error(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        try:
            yield tmp_path
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600 files; outputs get the usual mode
            os.replace(tmp_path, path)
        except Exception as e:
            if not isinstance(e, OSError) and free_bytes(path.parent) < LOW_SPACE:
                # writers that report failure without errno (cv2.imwrite, open3d) on a full disk
                raise OSError(errno.ENOSPC, f"{type(e).__name__}: {e}") from e
            raise
        finally:
            if tmp_path.exists():
                tmp_path.unlink()


@contextmanager
def disk_full_as_error(path: Path) -> Iterator[None]:
    """Turn a full disk (ENOSPC / EDQUOT) while writing ``path`` into one PatchreconError line.

    Example:
        >>> try:
        ...     with disk_full_as_error(Path("/tmp/x.pfm")):
        ...         raise OSError(errno.ENOSPC, "No space left on device")
        ... except PatchreconError as e:
        ...     print(str(e).split(":")[0])
        disk full writing /tmp/x.pfm
    """
    try:
        yield
    except OSError as e:
        if e.errno not in DISK_FULL:
            raise
        raise PatchreconError(f"disk full writing {path}: {free_space(Path(path).parent)} free "
                              "(free some space, then rerun the same command to continue)") from e


def free_bytes(folder: Path) -> float:
    """Bytes free for unprivileged users on the file system of ``folder`` (or its nearest existing
    parent); inf when it cannot be told."""
    folder = Path(folder)
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        st = os.statvfs(folder)
    except OSError:
        return float("inf")
    return float(st.f_bavail * st.f_frsize)


def free_space(folder: Path) -> str:
    """Free space of the file system holding ``folder`` (its nearest existing parent), e.g. '1.5 MiB'.

    Example:
        >>> free_space(Path("/")).split()[-1] in ("B", "KiB", "MiB", "GiB", "TiB")
        True
    """
    free = float(free_bytes(folder))
    if free == float("inf"):
        return "unknown"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if free < 1024:
            return f"{free:.3g} {unit}"
        free /= 1024
    return f"{free:.3g} TiB"


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


@dataclass(frozen=True)
class Workspace:
    """Paths of one output folder. Creating the object touches nothing on disk; a ``root`` that is
    a file is a PatchreconError."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        if self.root.exists() and not self.root.is_dir():
            raise PatchreconError(f"{self.root} is a file, not a workspace folder")

    images = property(lambda self: self.root / "images")
    sparse = property(lambda self: self.root / "sparse")
    stereo = property(lambda self: self.root / "stereo")
    depth_maps = property(lambda self: self.root / "stereo" / "depth_maps")
    normal_maps = property(lambda self: self.root / "stereo" / "normal_maps")
    scene_json = property(lambda self: self.root / "scene.json")
    cams = property(lambda self: self.root / "cams")
    pair_txt = property(lambda self: self.root / "pair.txt")
    depth = property(lambda self: self.root / "depth")
    checkpoints = property(lambda self: self.root / "checkpoints")
    fused_ply = property(lambda self: self.root / "fused.ply")
    mesh_ply = property(lambda self: self.root / "mesh.ply")
    config_yaml = property(lambda self: self.root / "config.yaml")
    summary_json = property(lambda self: self.root / "summary.json")
    logs = property(lambda self: self.root / "logs")
    markers = property(lambda self: self.root / ".done")
    lock_file = property(lambda self: self.root / ".lock")

    def depth_path(self, stem: str) -> Path:
        """Depth map of view ``stem`` (PFM, float32, 0 = invalid)."""
        return self.depth / f"{stem}.depth.pfm"

    def conf_path(self, stem: str) -> Path:
        """Confidence map of view ``stem`` (PFM, float32 in [0, 1])."""
        return self.depth / f"{stem}.conf.pfm"

    def preview_path(self, stem: str) -> Path:
        return self.depth / f"{stem}.depth.png"

    # -- stage markers -------------------------------------------------------------------------
    def is_done(self, stage: str) -> bool:
        return (self.markers / stage).exists()

    def mark_done(self, stage: str) -> None:
        self.markers.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.markers / stage, "done\n")

    def clear_done(self, stage: str) -> None:
        (self.markers / stage).unlink(missing_ok=True)

    # -- one run at a time ----------------------------------------------------------------------
    @contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the folder for one run: ``.lock`` carries this process's pid under an exclusive flock.

        A second holder gets a PatchreconError naming the owner's pid. The kernel drops the flock of a
        dead process (even after ``kill -9``), so a lock file left behind is taken over (one warning).
        """
        fd = _acquire_lock(self.lock_file)
        try:
            yield
        finally:
            self.lock_file.unlink(missing_ok=True)
            os.close(fd)

    def remove_stale_temps(self) -> list[Path]:
        """Delete the temporary files ``atomic_path`` left behind in a killed run (``.<stem>.*.tmp*``).

        Call it only while holding ``lock()``: then no writer of this folder is alive.
        """
        stale = [p for p in self.root.rglob(".*.tmp*") if p.is_file() and _is_atomic_temp(p.name)]
        for p in stale:
            p.unlink(missing_ok=True)
        return stale

    # -- summary -------------------------------------------------------------------------------
    def read_summary(self) -> dict:
        if self.summary_json.exists():
            return json.loads(self.summary_json.read_text())
        return {}

    def update_summary(self, stage: str, info: dict) -> None:
        """Record what ``stage`` did (counts, seconds, peak_rss_mb, outputs) in summary.json."""
        summary = self.read_summary()
        summary[stage] = info
        write_json_atomic(self.summary_json, summary)


def _is_atomic_temp(name: str) -> bool:
    """``.<stem>.<8 random chars>.tmp<suffix>``, the names ``atomic_path`` gives its temporary files.

    Example:
        >>> _is_atomic_temp(".003.depth.k2j_8x1a.tmp.pfm"), _is_atomic_temp(".gitignore")
        (True, False)
    """
    head, sep, _ = name.rpartition(".tmp")
    return name.startswith(".") and bool(sep) and len(head.rsplit(".", 1)[-1]) == 8


def _acquire_lock(path: Path) -> int:
    """An open descriptor of ``path`` holding its exclusive flock, with our pid written in it."""
    import fcntl

    from .log import logger

    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(10):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = _read_pid(fd)
            os.close(fd)
            raise PatchreconError(f"{path.parent} is in use by another patchrecon run (pid {owner or '?'}, "
                                  f"lock file {path}): wait for it to finish or stop it") from None
        except OSError as e:  # a file system without flock (some network mounts): run unlocked
            logger.warning(f"cannot lock {path} ({e.strerror or e}): a second run here would not be stopped")
            return fd
        if not path.exists() or os.stat(path).st_ino != os.fstat(fd).st_ino:
            os.close(fd)  # the holder removed the file while we waited for it: lock the new one
            continue
        old = _read_pid(fd)
        if old and old != os.getpid():
            logger.warning(f"taking over the lock {path} of pid {old}, which is no longer running")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return fd
    raise PatchreconError(f"cannot take the lock {path}: it keeps changing (another run starting?)")


def _read_pid(fd: int) -> int | None:
    text = os.pread(fd, 64, 0).decode(errors="replace").strip()
    return int(text) if text.isdigit() else None
