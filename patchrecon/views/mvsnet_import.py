"""``--from-mvsnet DIR``: a workspace scene from an MVSNet-format dataset (cams/, pair.txt, images/).

Ids come from the cam file names (``00000012_cam.txt`` → 12); the image of id i is the one named in
``cams/image_names.txt`` when present (patchrecon's own export), else ``images/<8-digit id>.*``.
The depth-line convention is detected over the whole dataset (``io.mvsnet.detect_cam_format``, using
the depth of the optical axes' meeting point) or given with ``--cam-format``. Sources come from
``pair.txt`` (``DIR/pair.txt`` or ``DIR/cams/pair.txt``; ``source_kind='pair.txt'``), else from the
geometric score; the range from cam.txt (``range_kind='cam.txt'``), else from the cameras.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from ..config import ViewsConfig
from ..errors import PatchreconError
from ..io.mvsnet import CAM_FORMATS, cam_depth_range, detect_cam_format, read_cam, read_image_names, read_pair
from ..log import logger
from ..scene import Scene, View
from ..utils import IMAGE_EXTS
from ..workspace import Workspace
from .geometry import axes_centre, bounds_depth_range, camera_bounds
from .selection import choose_sources, tan_half_fov
from .sparse_model import SparseModel


def find_cams(data: Path) -> dict[int, Path]:
    """{id: cam file} of ``data/cams`` sorted by id."""
    cams_dir = Path(data) / "cams"
    if not cams_dir.is_dir():
        raise PatchreconError(f"{cams_dir} not found: an MVSNet dataset has cams/, images/ and pair.txt")
    cams = {}
    for f in cams_dir.glob("*_cam.txt"):
        try:
            cams[int(f.name.split("_")[0])] = f
        except ValueError:
            logger.warning(f"views: ignoring {f.name} (no numeric id)")
    if not cams:
        raise PatchreconError(f"no *_cam.txt files in {cams_dir}")
    return dict(sorted(cams.items()))


def find_images(data: Path, ids: list[int]) -> dict[int, Path]:
    """{id: image file}: from cams/image_names.txt, else images/<8-digit id>.<ext>."""
    images_dir = Path(data) / "images"
    names = read_image_names(Path(data) / "cams") or {}
    found = {}
    for i in ids:
        cands = [images_dir / names[i]] if i in names else [
            p for p in sorted(images_dir.glob(f"{i:08d}.*")) if p.suffix.lower() in IMAGE_EXTS]
        if not cands or not cands[0].is_file():
            raise PatchreconError(f"no image for cam {i:08d} in {images_dir} (expected {i:08d}.jpg or .png)")
        found[i] = cands[0]
    return found


def image_size(path: Path) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise PatchreconError(f"cannot read image {path}")
    return img.shape[1], img.shape[0]


def match_intrinsics(K: np.ndarray, width: int, height: int, name: str) -> np.ndarray:
    """K as is, or scaled by 2, 4 or 8 when its principal point says it is for a smaller image (MVSNet's
    DTU training cams are for 1/4 of the images' size)."""
    sx, sy = width / (2 * K[0, 2]), height / (2 * K[1, 2])
    for s in (2.0, 4.0, 8.0):
        if abs(sx / s - 1) < 0.15 and abs(sy / s - 1) < 0.15:
            logger.warning(f"views: K of {name} is for a {s:g}x smaller image; scaled to {width}x{height}")
            K = K.copy()
            K[:2] *= s
            return K
    return K


def centre_depths(cam_from_world: np.ndarray) -> np.ndarray:
    """(N,) camera-z of the optical axes' meeting point (NaN when it is ill-posed)."""
    centers = -np.einsum("nji,nj->ni", cam_from_world[:, :, :3], cam_from_world[:, :, 3])
    c = axes_centre(centers, cam_from_world[:, 2, :3])
    if c is None:
        return np.full(len(cam_from_world), np.nan)
    return cam_from_world[:, 2, :3] @ c + cam_from_world[:, 2, 3]


def read_sources(data: Path, ids: list[int], conf: ViewsConfig) -> dict[int, tuple[list[int], list[float]]]:
    """pair.txt entries in scene indices; sources without a cam file are dropped (with a warning)."""
    path = next((p for p in (Path(data) / "pair.txt", Path(data) / "cams" / "pair.txt") if p.exists()), None)
    if path is None:
        logger.warning(f"views: no pair.txt in {data}; sources come from the geometric score")
        return {}
    index = {k: i for i, k in enumerate(ids)}
    out, dropped = {}, 0
    for ref, (srcs, scores) in read_pair(path).items():
        if ref not in index:
            continue
        keep = [(index[s], w) for s, w in zip(srcs, scores, strict=True) if s in index and s != ref]
        dropped += len(srcs) - len(keep)
        keep = keep[: conf.num_sources]
        out[index[ref]] = ([s for s, _ in keep], [0.0 if np.isnan(w) else w for _, w in keep])
    if dropped:
        logger.warning(f"views: {dropped} sources in {path} name views without a cam file; dropped")
    return out


def scene_from_mvsnet(conf: ViewsConfig, data: Path, ws: Workspace, cam_format: str = "auto") -> Scene:
    """Scene of an MVSNet-format dataset; its images are linked (or copied) into the workspace."""
    if cam_format not in CAM_FORMATS:
        raise PatchreconError(f"unknown --cam-format '{cam_format}' (choose {', '.join(CAM_FORMATS)})")
    data = Path(data)
    cam_files = find_cams(data)
    ids = list(cam_files)
    images = find_images(data, ids)
    cams = [read_cam(cam_files[i]) for i in ids]
    sizes = np.array([image_size(images[i]) for i in ids], dtype=np.int64)
    K = np.stack([match_intrinsics(c.K, *sizes[k], cam_files[i].name) for k, (i, c) in
                  enumerate(zip(ids, cams, strict=True))])
    cfw = np.stack([c.cam_from_world for c in cams])
    fmt = cam_format if cam_format != "auto" else detect_cam_format(cams, centre_depths(cfw),
                                                                    conf.mvsnet_depth_num)
    model = SparseModel(names=[images[i].name for i in ids], K=K, cam_from_world=cfw, sizes=sizes,
                        points=np.zeros((0, 3)), obs_point=np.zeros(0, int), obs_image=np.zeros(0, int))
    ranges, range_kinds, bounds = _ranges(cams, model, fmt, conf)
    pairs = read_sources(data, ids, conf)
    views = []
    for k, name in enumerate(model.names):
        srcs, scores = pairs.get(k, ([], []))
        kind = "pair.txt"
        if not srcs:
            srcs, scores, kind = choose_sources(k, None, None, model, ranges, conf)
        views.append(View(name=name, width=int(sizes[k, 0]), height=int(sizes[k, 1]), K=K[k],
                          cam_from_world=cfw[k], depth_min=float(ranges[k, 0]), depth_max=float(ranges[k, 1]),
                          sources=srcs, scores=scores, source_kind=kind, range_kind=range_kinds[k]))
    link_images(images, ids, ws.images)
    meta = {"from_mvsnet": str(data.resolve()), "cam_format": fmt, "mvsnet_ids": ids,
            "mvsnet_names": list(model.names), "points": 0, "bounds": bounds.tolist()}
    return Scene(views=views, meta=meta)


def _ranges(cams, model: SparseModel, fmt: str,
            conf: ViewsConfig) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(N, 2) depth ranges from the cam files (or the camera box), their kinds, and the camera box."""
    bounds = camera_bounds(model.centers, model.cam_from_world[:, 2, :3], tan_half_fov(model.K, model.sizes))
    ranges, kinds = np.zeros((len(cams), 2)), []
    for k, c in enumerate(cams):
        r = cam_depth_range(c, fmt, conf.mvsnet_depth_num)
        ranges[k] = r if r is not None else bounds_depth_range(model.cam_from_world[k], bounds)
        kinds.append("cam.txt" if r is not None else "scene")
    return ranges, kinds, bounds


def link_images(images: dict[int, Path], ids: list[int], dest: Path) -> None:
    """Hard-link (else copy) the dataset's images into the workspace; never touches the originals."""
    dest.mkdir(parents=True, exist_ok=True)
    for i in ids:
        src, dst = images[i], dest / images[i].name
        if dst.exists() and os.path.samefile(src, dst):
            continue
        dst.unlink(missing_ok=True)
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
