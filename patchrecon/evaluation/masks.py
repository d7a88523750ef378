"""Foreground masks: the share of reconstructed points inside the visual hull of the masks.

A point is inside the hull when every view it projects into (in front of the camera, inside the
image) has foreground at its pixel, and at least ``min_views`` views see it that way; a point that
no view sees is outside. ``dilate`` grows the masks by that many pixels first (silhouette tolerance).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..log import logger
from ..scene import colmap_to_opencv_K, scale_K


@dataclass
class Camera:
    name: str
    K: np.ndarray
    """(3, 3) OpenCV pixel centres, at (width, height)."""
    cam_from_world: np.ndarray
    """(3, 4)."""
    width: int
    height: int


def project_pixels(points: np.ndarray, cam, height: int, width: int) -> tuple[np.ndarray, ...]:
    """World points (N, 3) into a camera's image at (height, width) → (inside (N,) bool, row (N,),
    col (N,) rounded pixel indices as float, z (N,) camera depth). ``cam`` has K (at cam.width ×
    cam.height), cam_from_world (3, 4), width, height (a Camera, a report ViewEntry, a scene View)."""
    K = scale_K(cam.K, width / cam.width, height / cam.height)
    X = (cam.cam_from_world[:, :3] @ points.T).T + cam.cam_from_world[:, 3]
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * X[:, 0] / z + K[0, 1] * X[:, 1] / z + K[0, 2]
        v = K[1, 1] * X[:, 1] / z + K[1, 2]
    col, row = np.rint(u), np.rint(v)
    inside = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    return inside, row, col, z


def _dilate(mask: np.ndarray, pixels: int) -> np.ndarray:
    if pixels <= 0:
        return mask
    import cv2

    kernel = np.ones((2 * pixels + 1, 2 * pixels + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def visual_hull_share(points: np.ndarray, cameras: list[Camera], masks: list[np.ndarray],
                      min_views: int = 1, dilate: int = 0) -> dict:
    """Share of ``points`` (N, 3) inside the visual hull of ``masks`` (each (h, w) bool, any size with
    the camera's aspect ratio). Returns {inside_share, seen_share, points, outside_per_view{name: n}}.

    Example:
        >>> cam = Camera("a", np.array([[10., 0, 4.5], [0, 10, 4.5], [0, 0, 1]]), np.eye(3, 4), 10, 10)
        >>> m = np.zeros((10, 10), bool); m[3:7, 3:7] = True
        >>> visual_hull_share(np.array([[0., 0, 1], [0.4, 0, 1]]), [cam], [m])["inside_share"]
        0.5
    """
    points = np.asarray(points, dtype=np.float64)
    outside = np.zeros(len(points), dtype=bool)
    seen = np.zeros(len(points), dtype=np.int64)
    per_view = {}
    for cam, mask in zip(cameras, masks, strict=True):
        mask = _dilate(np.asarray(mask, dtype=bool), dilate)
        inside, row, col, _ = project_pixels(points, cam, *mask.shape)
        idx = np.flatnonzero(inside)
        fg = mask[row[idx].astype(np.int64), col[idx].astype(np.int64)]
        outside[idx[~fg]] = True
        seen[idx[fg]] += 1
        per_view[cam.name] = int((~fg).sum())
    hull = ~outside & (seen >= min_views)
    n = max(len(points), 1)
    return {"inside_share": float(hull.sum() / n), "seen_share": float((seen >= min_views).sum() / n),
            "points": len(points), "views": len(cameras), "min_views": min_views, "dilate": dilate,
            "outside_per_view": per_view}


def load_cameras(path: Path) -> list[Camera]:
    """Cameras of a scene.json, a workspace (its scene.json or sparse/), or a COLMAP model folder
    (text or binary; pinhole intrinsics are used, distortion is ignored with a warning)."""
    path = Path(path)
    if path.is_file() and path.suffix == ".json":
        return _scene_cameras(path)
    if path.is_dir() and (path / "scene.json").is_file():
        return _scene_cameras(path / "scene.json")
    if path.is_dir() and (path / "sparse").is_dir() and not _is_colmap(path):
        path = path / "sparse"
    if not _is_colmap(path):
        raise PatchreconError(f"{path} is neither a scene.json nor a COLMAP model (cameras/images .txt/.bin)")
    return _colmap_cameras(path)


def _is_colmap(path: Path) -> bool:
    return path.is_dir() and any((path / f"images.{e}").is_file() for e in ("txt", "bin"))


def _scene_cameras(path: Path) -> list[Camera]:
    from ..scene import Scene

    scene = Scene.from_json(path)
    return [Camera(v.name, v.K, v.cam_from_world, v.width, v.height) for v in scene.views]


def _colmap_cameras(path: Path) -> list[Camera]:
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as e:  # pycolmap raises plain exceptions for bad models
        raise PatchreconError(f"cannot read COLMAP model {path}: {e}") from e
    cams, warned = [], False
    for image_id in sorted(rec.images):
        image = rec.images[image_id]
        cam = rec.cameras[image.camera_id]
        if cam.model.name not in ("PINHOLE", "SIMPLE_PINHOLE") and not warned:
            logger.warning(f"{path}: camera model {cam.model.name}: lens distortion is ignored")
            warned = True
        E = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        K = colmap_to_opencv_K(cam.calibration_matrix())
        cams.append(Camera(image.name, K, np.asarray(E.matrix()), cam.width, cam.height))
    return cams


def _mask_file(folder: Path, name: str) -> Path | None:
    stem = Path(name).with_suffix("").as_posix().replace("/", "__")
    for cand in (folder / f"{stem}.png", folder / f"{name}.png", folder / name):
        if cand.is_file():
            return cand
    return None


def load_masks(folder: Path, cameras: list[Camera]) -> tuple[list[Camera], list[np.ndarray]]:
    """The masks (> 127 = foreground) of the cameras that have one: ``<stem>.png``, COLMAP's
    ``<image name>.png`` or the image name itself. An error if no camera has a mask."""
    import cv2

    folder = Path(folder)
    if not folder.is_dir():
        raise PatchreconError(f"mask folder {folder} not found")
    found = [(c, _mask_file(folder, c.name)) for c in cameras]
    found = [(c, p) for c, p in found if p is not None]
    if not found:
        example = cameras[0].name if cameras else "?"
        raise PatchreconError(f"no mask in {folder} matches the camera image names (e.g. '{example}')")
    if len(found) < len(cameras):
        logger.warning(f"{len(cameras) - len(found)} of {len(cameras)} cameras have no mask in {folder}")
    masks = []
    for _, p in found:
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise PatchreconError(f"cannot read mask {p}")
        masks.append(m > 127)
    return [c for c, _ in found], masks
