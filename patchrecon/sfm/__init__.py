"""SfM front end: photos → pycolmap SfM → undistorted COLMAP dense workspace (``images/``, ``sparse/``).

Three ways in, one way out::

    photos ──extract──▶ match ──map (incremental | global)──▶ largest model ─┐
    photos + known cameras ──extract (dense)──▶ match ──triangulate──▶ model ─┼─▶ undistort → OUT/
    photos + existing model (--sparse) ──────────────────────────────────────┘

Scratch (database, models, pycolmap's staging) lives in ``OUT/.sfm/``, pycolmap's log in ``OUT/logs/``.
The photos are only read. ``main()`` is resumable and refuses to replace another run's result.
"""

from __future__ import annotations

from pathlib import Path

import pycolmap

from ..config import SfMConfig
from ..errors import PatchreconError
from ..io.colmap import model_stats, write_model
from ..log import logger
from ..utils import timed
from ..workspace import Workspace
from . import steps
from .known import fit_cameras_to_photos, load_model_for_photos, triangulate_known
from .photos import MIN_IMAGES, PhotoSet, collect_photos
from .progress import StageProgress
from .state import STAGE, SfMPaths, check_photos_outside, install_undistorted, prepare, run_key, sfm_paths

__all__ = ["main", "collect_photos", "summary_line"]

LOW_REGISTRATION_SHARE = 0.5
"""Below this share of registered photos the run warns and points to ``--cameras``."""


def main(conf: SfMConfig, images: Path, out: Path, cameras: Path | None = None, sparse: Path | None = None,
         overwrite: bool = False) -> Path:
    """Photos in ``images`` → workspace ``out`` with ``images/`` (undistorted) and ``sparse/`` (PINHOLE).

    ``cameras``: a COLMAP model (text or binary) of known cameras: poses are not estimated, points are
    triangulated with them fixed. ``sparse``: an existing SfM model of these photos, reused as it is.
    Returns the workspace root. Raises PatchreconError for bad input and failed SfM.
    """
    if cameras is not None and sparse is not None:
        raise PatchreconError("give either --cameras (known cameras) or --sparse (an SfM result), not both")
    steps.check_config(conf)
    ws = Workspace(Path(out))
    photos = collect_photos(images)
    check_photos_outside(photos, ws)
    if prepare(ws, run_key(photos, conf, cameras, sparse), overwrite):
        logger.info(f"sfm: {ws.sparse} is complete for these photos, skipping (--overwrite to redo)")
        return ws.root
    steps.redirect_pycolmap_log(ws.logs)
    with timed() as info, StageProgress() as progress:
        rec, how = _reconstruct(conf, photos, sfm_paths(ws), cameras, sparse, progress)
        registered = sorted(im.name for im in rec.images.values() if im.has_pose)
        steps.undistort(sfm_paths(ws).model, photos, registered, sfm_paths(ws).staging, conf, progress)
        install_undistorted(sfm_paths(ws).staging, ws)
    result = _summary(rec, photos, how, conf, info, progress)
    ws.update_summary(STAGE, result)
    ws.mark_done(STAGE)
    logger.info(summary_line(result))
    return ws.root


def _reconstruct(conf: SfMConfig, photos: PhotoSet, paths: SfMPaths, cameras: Path | None,
                 sparse: Path | None, progress: StageProgress) -> tuple[pycolmap.Reconstruction, dict]:
    """The model to undistort (saved to ``paths.model``) and how it was made ({mode, matcher, mapper})."""
    if sparse is not None:
        rec, posed = load_model_for_photos(sparse, photos, "SfM model")
        # checked here: a mismatch made pycolmap's undistortion abort the process
        fit_cameras_to_photos(rec, posed, "camera in the SfM model")
        write_model(rec, paths.model)
        return rec, {"mode": "sparse"}
    if cameras is not None:
        known, posed = load_model_for_photos(cameras, photos, "known cameras")
        rec, matcher = triangulate_known(known, posed, paths, conf, progress)
        return rec, {"mode": "known_cameras", "matcher": matcher}
    return _run_sfm(conf, photos, paths, progress)


def _run_sfm(conf: SfMConfig, photos: PhotoSet, paths: SfMPaths,
             progress: StageProgress) -> tuple[pycolmap.Reconstruction, dict]:
    steps.extract(paths.database, photos, conf, progress)
    matcher = steps.match(paths.database, conf, progress)
    rec = steps.map_images(paths.database, photos, paths.models, conf, progress)
    registered = rec.num_reg_images() if rec is not None else 0
    if rec is not None:
        write_model(rec, paths.model)
    if registered < MIN_IMAGES:
        raise PatchreconError(
            f"SfM registered {registered} of {len(photos)} images (at least {MIN_IMAGES} needed): the photos "
            "may lack texture or overlap; if the cameras are known, pass them with --cameras DIR")
    if registered < LOW_REGISTRATION_SHARE * len(photos):
        logger.warning(f"SfM registered only {registered} of {len(photos)} images (weak texture or little "
                       "overlap?); if the cameras are known, --cameras DIR uses them instead")
    return rec, {"mode": "sfm", "matcher": matcher, "mapper": conf.mapper}


def _summary(rec: pycolmap.Reconstruction, photos: PhotoSet, how: dict, conf: SfMConfig, info: dict,
             progress: StageProgress) -> dict:
    stats = model_stats(rec)
    return {**how, "registered": stats["registered"], "images": len(photos) + len(photos.skipped),
            "usable_images": len(photos), "points": stats["points"],
            "mean_reproj_error": round(stats["mean_reproj_error"], 3), "max_image_size": conf.max_image_size,
            "skipped": sorted(photos.skipped), "steps": progress.timings, **info}


def summary_line(s: dict) -> str:
    """`registered X of Y images, P points, mean reprojection error E px, S s`."""
    return (f"registered {s['registered']} of {s['usable_images']} images, {s['points']} points, "
            f"mean reprojection error {s['mean_reproj_error']:.2f} px, {s['seconds']:.1f} s")
