"""The SfM workspace's sparse model as flat arrays: cameras and the (point, image) incidence."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..scene import colmap_to_opencv_K


@dataclass
class SparseModel:
    """Cameras and the (point, image) incidence of a sparse model, views sorted by name."""

    names: list[str]
    K: np.ndarray
    """(N, 3, 3) OpenCV pixel centres."""
    cam_from_world: np.ndarray
    """(N, 3, 4)."""
    sizes: np.ndarray
    """(N, 2) width, height."""
    points: np.ndarray
    """(P, 3)."""
    obs_point: np.ndarray
    """(M,) point index per observation."""
    obs_image: np.ndarray
    """(M,) view index per observation."""

    @property
    def centers(self) -> np.ndarray:
        return -np.einsum("nji,nj->ni", self.cam_from_world[:, :, :3], self.cam_from_world[:, :, 3])


def _pose_matrix(image) -> np.ndarray:
    pose = image.cam_from_world
    return np.asarray((pose() if callable(pose) else pose).matrix(), dtype=np.float64)


def load_sparse(path: Path) -> SparseModel:
    """Read a COLMAP model (binary or text) of undistorted pinhole cameras with pycolmap."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise PatchreconError(f"{path} not found: run `patchrecon sfm` first (or use --from-mvsnet)")
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as e:  # pycolmap raises plain RuntimeError/ValueError on a bad model
        raise PatchreconError(f"cannot read the COLMAP model in {path}: {e}") from e
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise PatchreconError(f"the COLMAP model in {path} has no registered images")
    for im in images:
        model = rec.cameras[im.camera_id].model.name
        if model not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise PatchreconError(f"{path}: image {im.name} has a {model} camera; MVS needs undistorted "
                                  "PINHOLE cameras (the sfm stage writes them)")
    return _sparse_from_rec(rec, images)


def _sparse_from_rec(rec, images) -> SparseModel:
    cams = [rec.cameras[im.camera_id] for im in images]
    index = {im.image_id: k for k, im in enumerate(images)}
    # The one per-point loop reads pycolmap's objects; all geometry on them is vectorised.
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    tracks = [[index.get(e.image_id, -1) for e in p.track.elements] for p in pts]
    lengths = np.array([len(t) for t in tracks], dtype=np.int64)
    obs_image = np.array([k for t in tracks for k in t], dtype=np.int64)
    obs_point = np.repeat(np.arange(len(pts)), lengths)
    keep = obs_image >= 0
    return SparseModel(
        names=[im.name for im in images],
        K=np.stack([colmap_to_opencv_K(c.calibration_matrix()) for c in cams]),
        cam_from_world=np.stack([_pose_matrix(im) for im in images]),
        sizes=np.array([[c.width, c.height] for c in cams], dtype=np.int64),
        points=xyz, obs_point=obs_point[keep], obs_image=obs_image[keep])
