"""Inputs that skip pose estimation: known cameras (``--cameras``) and an existing model (``--sparse``).

Weakly textured scenes often break SfM while their cameras are known. With known cameras the photos
get denser features (``known_*`` config fields), the database cameras take the known intrinsics, only
the pairs whose frusta overlap are matched (``pairs.py``), each along its known epipolar lines (no
RANSAC: the geometry is given), and points are triangulated with every pose and intrinsic held fixed.
The epipolar matcher is in ``epipolar.py``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap

from ..config import SfMConfig
from ..errors import PatchreconError
from ..io.colmap import (
    check_name_match,
    match_image_names,
    read_model,
    reconstruction_from_known,
    write_known_cameras_to_database,
    write_model,
)
from ..log import logger
from . import steps
from .epipolar import match_epipolar
from .pairs import frustum_pairs
from .photos import MIN_IMAGES, PhotoSet
from .progress import StageProgress
from .state import SfMPaths


def load_model_for_photos(path: Path, photos: PhotoSet,
                          what: str) -> tuple[pycolmap.Reconstruction, PhotoSet]:
    """Read the model at ``path``; rename its images to the photo names; keep the photos it poses.

    Returns the model and the subset of ``photos`` that has a registered image in it. Raises
    PatchreconError (listing a few names) when fewer than 3 photos match.
    """
    rec = read_model(path)
    posed = [im for im in rec.images.values() if im.has_pose]
    model_names = [im.name for im in posed]
    mapping = match_image_names(model_names, photos.names)
    check_name_match(mapping, model_names, photos.names, f"{what} {path}", MIN_IMAGES)
    for im in posed:
        if im.name in mapping:
            im.name = mapping[im.name]
    _warn_unmatched(mapping, model_names, photos.names, what)
    kept = [n for n in photos.names if n in set(mapping.values())]
    subset = replace(photos, names=kept, sizes={n: photos.sizes[n] for n in kept})
    return rec, subset


def _warn_unmatched(mapping: dict[str, str], model_names: list[str], photo_names: list[str],
                    what: str) -> None:
    no_photo = [m for m in model_names if m not in mapping]
    no_camera = sorted(set(photo_names) - set(mapping.values()))
    if no_photo:
        logger.warning(f"{len(no_photo)} image(s) of the {what} have no photo: {', '.join(no_photo[:5])}")
    if no_camera:
        logger.warning(f"{len(no_camera)} photo(s) have no camera in the {what} and are left out: "
                       f"{', '.join(no_camera[:5])}")


def fit_cameras_to_photos(rec: pycolmap.Reconstruction, photos: PhotoSet, what: str = "known camera") -> None:
    """Rescale the model's cameras to the photo sizes (same aspect ratio); a different shape is an error
    (``what`` names the camera in it)."""
    for im in rec.images.values():
        if im.name not in photos.sizes:
            continue
        cam = rec.cameras[im.camera_id]
        w, h = photos.sizes[im.name]
        if (cam.width, cam.height) == (w, h):
            continue
        if abs(cam.width / cam.height - w / h) > 1.0 / min(h, cam.height):
            raise PatchreconError(f"the {what} of {im.name} is {cam.width}x{cam.height} but the photo is "
                                  f"{w}x{h}: the cameras do not belong to these photos (an undistorted "
                                  "model, e.g. a workspace's sparse/, belongs to that workspace's images/)")
        logger.debug(f"{what} {im.camera_id} rescaled {cam.width}x{cam.height} → {w}x{h}")
        cam.rescale(w, h)


def triangulate_known(known: pycolmap.Reconstruction, photos: PhotoSet, paths: SfMPaths, conf: SfMConfig,
                      progress: StageProgress) -> tuple[pycolmap.Reconstruction, str]:
    """Denser features, matching, triangulation with the known poses fixed; (saved model, matcher)."""
    fit_cameras_to_photos(known, photos)
    # one camera per photo: the known model may hold a different camera per image
    steps.extract(paths.database, photos, replace(conf, single_camera=False), progress, known=True)
    name_map = {n: n for n in photos.names}  # the model images carry the photo names by now
    write_known_cameras_to_database(paths.database, known, name_map)
    rec = reconstruction_from_known(paths.database, known, name_map)
    if rec.num_images() < MIN_IMAGES:
        raise PatchreconError(f"only {rec.num_images()} photo(s) got features and a known camera")
    matcher = match_known(rec, paths.database, conf, progress)
    rec = steps.triangulate(rec, paths.database, photos, paths.models, conf, progress)
    if rec.num_points3D() == 0:
        raise PatchreconError("no point could be triangulated with the known cameras: "
                              "do they belong to these photos (same poses, world→camera)?")
    write_model(rec, paths.model)
    return rec, matcher


# -- matching with known poses ----------------------------------------------------------------------
def match_known(rec: pycolmap.Reconstruction, db: Path, conf: SfMConfig, progress: StageProgress) -> str:
    """Match the pairs of ``conf.known_pair_selection`` by ``conf.known_matching``; returns the matcher
    used ('frustum+epipolar', 'exhaustive+pycolmap', ...). 'matcher' + 'pycolmap' is the old path."""
    if conf.known_pair_selection == "matcher" and conf.known_matching == "pycolmap":
        return steps.match(db, conf, progress, guided=conf.known_guided_matching) + "+pycolmap"
    pairs, source = known_pairs(rec, db, conf)
    label = f"{source}+{conf.known_matching}"
    logger.debug(f"known cameras: {len(pairs)} pairs to match ({label})")
    if conf.known_matching == "pycolmap":
        names = [(rec.images[a].name, rec.images[b].name) for a, b in pairs]
        steps.match_pairs(db, names, conf, progress, guided=conf.known_guided_matching, label=label)
    else:
        match_epipolar(rec, db, pairs, conf, progress, label)
    return label


def known_pairs(rec: pycolmap.Reconstruction, db: Path, conf: SfMConfig) -> tuple[list[tuple[int, int]], str]:
    """Image-id pairs to match and where they come from ('frustum' or the pycolmap matcher's name)."""
    if conf.known_pair_selection != "frustum":
        return steps.matcher_pairs(db, conf)
    ids = sorted(rec.images)
    cams = [rec.cameras[rec.images[i].camera_id] for i in ids]
    K = np.stack([c.calibration_matrix() for c in cams])
    poses = np.stack([rec.images[i].cam_from_world().matrix() for i in ids])
    sizes = np.array([(c.width, c.height) for c in cams], dtype=np.float64)
    pairs = frustum_pairs(K, poses, sizes, conf.known_max_pair_angle, conf.known_min_overlap,
                          conf.known_max_pairs_per_image)
    alone = sorted(set(range(len(ids))) - set(pairs.ravel().tolist()))
    if alone:
        logger.warning(f"{len(alone)} photo(s) share no frustum with another one and get no points: "
                       f"{', '.join(rec.images[ids[k]].name for k in alone[:5])}")
    return [(ids[a], ids[b]) for a, b in pairs], "frustum"


