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
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    A killed or failed write never leaves a half-written file under the final name.
    The temp name keeps the suffix so libraries that dispatch on it (cv2, open3d) still work.
    """
    path = Path(path)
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
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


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
    """Paths of one output folder. Creating the object touches nothing on disk."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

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
