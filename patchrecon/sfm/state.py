"""Resuming SfM: which inputs made an output folder, and moving finished results into place.

``OUT/.sfm/`` holds the database, the mapped (distorted) model, the staging copy of the undistorted
workspace and ``inputs.json`` (a key of the photos, known cameras/model and config). A finished run
is marked ``OUT/.done/sfm``; an output folder made from other inputs is never replaced without
``--overwrite``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from ..config import SfMConfig, to_dict
from ..errors import PatchreconError
from ..io.colmap import find_model_dir, is_model_dir
from ..workspace import Workspace, write_json_atomic
from .photos import PhotoSet

STAGE = "sfm"
UNDISTORTED_EXTRAS = ("run-colmap-geometric.sh", "run-colmap-photometric.sh")
"""Scripts pycolmap writes beside the dense workspace (kept: COLMAP users run them)."""


@dataclass(frozen=True)
class SfMPaths:
    """Scratch paths of one SfM run inside ``OUT/.sfm``."""

    root: Path

    database = property(lambda self: self.root / "database.db")
    models = property(lambda self: self.root / "models")
    """Everything the mapper wrote (numbered models)."""
    model = property(lambda self: self.root / "model")
    """The model that was undistorted (largest SfM model, or the known cameras with their points)."""
    staging = property(lambda self: self.root / "undistorted")
    inputs = property(lambda self: self.root / "inputs.json")


def sfm_paths(ws: Workspace) -> SfMPaths:
    return SfMPaths(ws.root / ".sfm")


def run_key(photos: PhotoSet, conf: SfMConfig, cameras: Path | None, sparse: Path | None) -> dict:
    """What identifies the inputs of a run (threads excluded: they do not change the result)."""
    conf_d = {k: v for k, v in to_dict(conf).items() if k != "num_threads"}
    return {"images": str(photos.root.resolve()), "photos": photos.fingerprint(),
            "num_photos": len(photos), "cameras": _model_key(cameras), "sparse": _model_key(sparse),
            "config": conf_d}


def _model_key(path: Path | None) -> str | None:
    if path is None:
        return None
    model_dir = find_model_dir(path)
    h = hashlib.sha1(str(model_dir.resolve()).encode())
    for f in sorted(model_dir.iterdir()):
        if f.is_file():
            h.update(f"{f.name}:{f.stat().st_size};".encode())
    return h.hexdigest()


def read_key(paths: SfMPaths) -> dict | None:
    try:
        return json.loads(paths.inputs.read_text())
    except (OSError, ValueError):
        return None


def is_complete(ws: Workspace) -> bool:
    """The sfm marker is set and the workspace model and images are there."""
    return ws.is_done(STAGE) and is_model_dir(ws.sparse) and ws.images.is_dir()


def prepare(ws: Workspace, key: dict, overwrite: bool) -> bool:
    """Decide what to do with ``ws``: True = finished with these inputs (skip the stage).

    Clears earlier SfM outputs when ``overwrite``; refuses to replace another run's finished result
    or foreign ``images/``/``sparse/`` folders without it. Scratch files of an interrupted run with the
    same inputs are kept (pycolmap resumes extraction and matching from the database).
    """
    paths = sfm_paths(ws)
    if overwrite:
        clear(ws)
    elif is_complete(ws):
        if read_key(paths) == key:
            return True
        raise PatchreconError(f"{ws.root} holds an SfM result of other inputs (photos, cameras or "
                              "settings differ): rerun with --overwrite to replace it, or choose another OUT")
    elif read_key(paths) == key:
        pass  # this run, interrupted: resume (pycolmap skips photos and pairs already in the database)
    elif ws.sparse.exists() or ws.images.exists():
        raise PatchreconError(f"{ws.root} already has images/ or sparse/ from an unfinished or foreign run: "
                              "rerun with --overwrite to replace them, or choose another OUT")
    elif paths.root.exists():
        shutil.rmtree(paths.root)  # scratch of an interrupted run with other inputs: nothing finished
    paths.root.mkdir(parents=True, exist_ok=True)
    write_json_atomic(paths.inputs, key)
    return False


def clear(ws: Workspace) -> None:
    """Remove what SfM writes (workspace images/sparse, stereo configs, scratch, marker)."""
    ws.clear_done(STAGE)
    for d in (ws.sparse, ws.images, sfm_paths(ws).root):
        if d.exists():
            shutil.rmtree(d)
    stereo_files = [ws.stereo / n for n in ("patch-match.cfg", "fusion.cfg")]
    for f in [*stereo_files, *(ws.root / n for n in UNDISTORTED_EXTRAS)]:
        f.unlink(missing_ok=True)


def install_undistorted(staging: Path, ws: Workspace) -> None:
    """Move the undistorted workspace from ``staging`` into ``ws``: images first, ``sparse/`` last.

    ``stereo/`` files are merged (a later stage's depth maps there are not touched).
    """
    for d in (ws.images, ws.sparse):
        if d.exists():
            shutil.rmtree(d)
    (staging / "images").rename(ws.images)
    ws.stereo.mkdir(parents=True, exist_ok=True)
    for f in (staging / "stereo").glob("*"):
        if f.is_file():
            f.replace(ws.stereo / f.name)
    for name in UNDISTORTED_EXTRAS:
        if (staging / name).exists():
            (staging / name).replace(ws.root / name)
    (staging / "sparse").rename(ws.sparse)
    shutil.rmtree(staging, ignore_errors=True)


def check_photos_outside(photos: PhotoSet, ws: Workspace) -> None:
    """The photos must not live in a folder this stage writes or removes."""
    src = photos.root.resolve()
    for managed in (ws.images, ws.sparse, sfm_paths(ws).root):
        m = managed.resolve()
        if src == m or m in src.parents:
            raise PatchreconError(f"the photos in {photos.root} are inside {managed}, which SfM rewrites: "
                                  "copy them elsewhere or choose another OUT")
