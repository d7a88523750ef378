"""Scenes for training: the readers of every supported layout, source selection, depth ranges.

Only images, cameras, pairs and depth ranges are read: no ground-truth depth is ever opened.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import PatchreconError
from ..log import logger
from ..scene import Scene, View, scale_K
from ..utils import list_images

# ---------------------------------------------------------------------------------------------
# Scenes


@dataclass
class SceneData:
    """One scene as the loader sees it: cameras and image files only."""

    name: str
    views: list[View]
    images: list[list[Path]]
    """Per view, the image files showing it with the same camera (DTU: one per lighting)."""
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.views)


def read_workspace(root: Path) -> SceneData:
    """A patchrecon workspace or synthetic scene: ``scene.json`` + ``images/<view.name>``."""
    root = Path(root)
    scene = Scene.from_json(root / "scene.json")
    images = [[root / "images" / v.name] for v in scene.views]
    missing = [str(p[0]) for p in images if not p[0].exists()]
    if missing:
        raise PatchreconError(f"{root}: {len(missing)} images of scene.json are missing, e.g. {missing[0]}")
    return SceneData(name=root.name, views=scene.views, images=images, meta=scene.meta)


def read_cams(files: dict[int, Path], cam_format: str = "auto", depth_num: int = 192
              ) -> dict[int, tuple[np.ndarray, np.ndarray, float | None, float | None]]:
    """MVSNet ``cam.txt`` files → {id: (E (4, 4) world→camera, K (3, 3), depth_min, depth_max)}.

    The depth line's convention (MVSNet ``MIN INTERVAL`` or PatchmatchNet ``MIN MAX``) is detected
    from the scene geometry when ``cam_format='auto'`` (``io.mvsnet.detect_cam_format``).
    """
    from ..io import mvsnet

    cams = {vid: mvsnet.read_cam(f) for vid, f in files.items()}
    if cam_format == "auto":
        cam_format = mvsnet.detect_cam_format(list(cams.values()), _centre_depths(list(cams.values())),
                                              depth_num)
    out = {}
    for vid, cam in cams.items():
        rng = mvsnet.cam_depth_range(cam, cam_format, depth_num)
        out[vid] = (np.asarray(cam.extrinsic, np.float64), np.asarray(cam.K, np.float64),
                    *(rng if rng else (None, None)))
    return out


def _centre_depths(cams: list) -> np.ndarray:
    """Camera-z of the point nearest to all optical axes (NaN when the axes are near parallel)."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cams:
        R, t = c.extrinsic[:3, :3], c.extrinsic[:3, 3]
        z, C = R[2], -R.T @ t
        P = np.eye(3) - np.outer(z, z)
        A += P
        b += P @ C
    if np.linalg.cond(A) > 1e6:
        return np.full(len(cams), np.nan)
    X = np.linalg.solve(A, b)
    return np.array([(c.extrinsic[:3, :3] @ X + c.extrinsic[:3, 3])[2] for c in cams])


def _read_pair(path: Path) -> dict[int, list[tuple[int, float]]]:
    """MVSNet ``pair.txt`` → {view id: [(source id, score), ...] best first}."""
    from ..io import mvsnet

    return {int(k): list(zip(map(int, s), map(float, c), strict=True))
            for k, (s, c) in mvsnet.read_pair(path).items()}


_ID = re.compile(r"(\d+)")


def _numeric_id(path: Path) -> int | None:
    """The (first) integer in a file stem: '00000012' → 12, 'rect_013_3_r5000' → 13."""
    m = _ID.search(path.stem)
    return int(m.group(1)) if m else None


def fit_K_to_image(K: np.ndarray, width: int, height: int, where: Path) -> np.ndarray:
    """Cameras stored for a downsampled image (MVSNet's DTU training cams are at 1/4): rescale K.

    Detected from the principal point: a K whose (cx, cy) sits near the centre of an image 2, 4 or 8
    times smaller than the photo is scaled up by that factor (a warning says so).
    """
    ratio = width / max(2.0 * (K[0, 2] + 0.5), 1e-6)
    factor = min((2, 4, 8), key=lambda f: abs(np.log(ratio / f)))
    if ratio < 1.5 or abs(np.log(ratio / factor)) > 0.25:
        return K
    logger.warning(f"{where}: intrinsics look like those of a {factor}x smaller image; scaling them up")
    return scale_K(K, factor, factor)


def _views_from_cams(cam_files: dict[int, Path], image_files: dict[int, list[Path]],
                     pairs: dict[int, list[tuple[int, float]]], where: Path, cam_format: str = "auto"
                     ) -> tuple[list[View], list]:
    """Views for the ids that have a camera and at least one image; sources from ``pairs``."""
    ids = sorted(set(cam_files) & set(image_files))
    if not ids:
        raise PatchreconError(f"{where}: no view has both a cam.txt and an image")
    cams = read_cams({vid: cam_files[vid] for vid in ids}, cam_format)
    index = {vid: i for i, vid in enumerate(ids)}
    views, images = [], []
    for vid in ids:
        E, K, dmin, dmax = cams[vid]
        h, w = _image_size(image_files[vid][0])
        srcs = [(index[s], c) for s, c in pairs.get(vid, []) if s in index and s != vid]
        views.append(View(name=image_files[vid][0].name, width=w, height=h,
                          K=fit_K_to_image(K, w, h, cam_files[vid]), cam_from_world=E[:3],
                          depth_min=dmin, depth_max=dmax, sources=[s for s, _ in srcs],
                          scores=[c for _, c in srcs]))
        images.append(image_files[vid])
    return views, images


def _image_size(path: Path) -> tuple[int, int]:
    """(height, width) of an image file, reading only what is needed."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise PatchreconError(f"cannot read image {path}")
    return img.shape[:2]


def _ids(files: list[Path]) -> dict[int, list[Path]]:
    out: dict[int, list[Path]] = {}
    for f in files:
        vid = _numeric_id(f)
        if vid is not None:
            out.setdefault(vid, []).append(f)
    return out


MVSNET_IMAGE_DIRS = ("images", "blended_images", "rectified", "Rectified")


def read_mvsnet_scene(root: Path, cam_format: str = "auto") -> SceneData:
    """An MVSNet-format scene: ``cams/<id:08d>_cam.txt``, ``pair.txt`` (or ``cams/pair.txt``), images
    named by id in ``images/`` or ``blended_images/`` (BlendedMVS ``*_masked`` files are skipped)."""
    root = Path(root)
    image_dir = next((root / d for d in MVSNET_IMAGE_DIRS if (root / d).is_dir()), None)
    if image_dir is None:
        raise PatchreconError(f"{root}: no images/ or blended_images/ folder next to cams/")
    cam_files = {vid: f[0] for vid, f in _ids(sorted((root / "cams").glob("*_cam.txt"))).items()}
    files = [p for p in list_images(image_dir) if "masked" not in p.stem]
    pair = next((p for p in (root / "pair.txt", root / "cams" / "pair.txt") if p.exists()), None)
    pairs = _read_pair(pair) if pair else {}
    views, images = _views_from_cams(cam_files, _ids(files), pairs, root, cam_format)
    return SceneData(name=root.name, views=views, images=images, meta={"format": "mvsnet"})


def read_dtu_training(root: Path, cam_format: str = "auto") -> list[SceneData]:
    """MVSNet's DTU training layout: ``Cameras/[train/]<id:08d>_cam.txt``, ``Cameras/pair.txt``,
    ``Rectified/<scan>_train/rect_<id+1:03d>_<light>_r5000.png``; one scene per scan, the 7 lightings
    as alternative images of each view. (``Depths/`` is never read.)"""
    root = Path(root)
    cam_dir = root / "Cameras" / "train" if (root / "Cameras" / "train").is_dir() else root / "Cameras"
    cam_files = {vid: f[0] for vid, f in _ids(sorted(cam_dir.glob("*_cam.txt"))).items()}
    pair = next((p for p in (root / "Cameras" / "pair.txt", cam_dir / "pair.txt") if p.exists()), None)
    pairs = _read_pair(pair) if pair else {}
    scenes = []
    for scan in sorted(p for p in (root / "Rectified").iterdir() if p.is_dir()):
        by_id: dict[int, list[Path]] = {}
        for f in list_images(scan):
            vid = _numeric_id(f)
            if vid is not None:
                by_id.setdefault(vid - 1, []).append(f)  # DTU image numbers start at 1
        if by_id:
            views, images = _views_from_cams(cam_files, by_id, pairs, scan, cam_format)
            scenes.append(SceneData(name=scan.name, views=views, images=images, meta={"format": "dtu"}))
    return scenes


def _kind(path: Path) -> str | None:
    if (path / "scene.json").exists() and (path / "images").is_dir():
        return "workspace"
    if (path / "Cameras").is_dir() and (path / "Rectified").is_dir():
        return "dtu"
    if (path / "cams").is_dir():
        return "mvsnet"
    return None


def find_scenes(paths: list[Path], cam_format: str = "auto") -> list[SceneData]:
    """Every scene under the given paths (each a scene, a DTU root, or a folder of scenes).

    ``cam_format``: how MVSNet cam.txt depth lines read ('auto', 'mvsnet', 'patchmatchnet').
    """
    scenes: list[SceneData] = []
    for path in map(Path, paths):
        if not path.is_dir():
            raise PatchreconError(f"training data {path} is not a folder")
        found = _scenes_at(path, cam_format)
        if not found:
            subs = sorted(p for p in path.iterdir() if p.is_dir())
            found = [s for sub in subs for s in _scenes_at(sub, cam_format)]
        if not found:
            raise PatchreconError(f"{path}: no scene found (expected scene.json + images/, cams/ + "
                                  "pair.txt, or Cameras/ + Rectified/)")
        scenes += found
    return scenes


def _scenes_at(path: Path, cam_format: str) -> list[SceneData]:
    kind = _kind(path)
    if kind == "workspace":
        return [read_workspace(path)]
    if kind == "dtu":
        return read_dtu_training(path, cam_format)
    if kind == "mvsnet":
        return [read_mvsnet_scene(path, cam_format)]
    return []


# ---------------------------------------------------------------------------------------------
# Sources and depth ranges


def _G(theta: np.ndarray, theta0: float = 5.0, s1: float = 1.0, s2: float = 10.0) -> np.ndarray:
    """Co-visibility angle weight of METHOD.md (degrees)."""
    s = np.where(theta <= theta0, s1, s2)
    return np.exp(-((theta - theta0) ** 2) / (2 * s * s))


def geometric_sources(views: list[View], num: int) -> list[list[int]]:
    """Sources for cameras without co-visibility info: ranked by the triangulation-angle weight at the
    point each reference looks at (mid-range depth), kept only if in front and inside the source image.

    Example:
        >>> K = np.array([[100., 0, 50], [0, 100, 50], [0, 0, 1]])
        >>> E = lambda x: np.hstack([np.eye(3), [[-x], [0], [0]]])
        >>> vs = [View("a", 100, 100, K, E(x), 9.0, 11.0) for x in (0.0, 0.9, 5.0)]
        >>> geometric_sources(vs, 2)[0]
        [1, 2]
    """
    C = np.stack([v.center for v in views])  # (V, 3)
    Z = np.stack([v.R[2] for v in views])  # optical axes in world
    dist = np.linalg.norm(C[:, None] - C[None], axis=-1)
    spread = float(np.median(dist[dist > 0])) if (dist > 0).any() else 1.0
    mid = np.array([0.5 * (v.depth_min + v.depth_max) if v.depth_min and v.depth_max else 2 * spread
                    for v in views])
    P = C + Z * mid[:, None]  # (V, 3) point each view looks at
    a, b = C[:, None] - P[:, None, :], C[None] - P[:, None, :]  # rays from P_i to C_i and C_j
    cos = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    score = _G(np.degrees(np.arccos(np.clip(cos, -1, 1)))) + 1e-6
    score *= np.array([[_sees(views[j], P[i]) for j in range(len(views))] for i in range(len(views))])
    np.fill_diagonal(score, 0)
    order = np.argsort(-score, axis=1, kind="stable")
    return [[int(j) for j in order[i] if score[i, j] > 0][:num] for i in range(len(views))]


def _sees(view: View, X: np.ndarray) -> float:
    x = view.K @ (view.R @ X + view.t)
    if x[2] <= 0:
        return 0.0
    u, v = x[:2] / x[2]
    return float(-0.1 * view.width <= u <= 1.1 * view.width and -0.1 * view.height <= v <= 1.1 * view.height)


def prepare_scene(scene: SceneData, num_sources: int) -> None:
    """Fill what training needs and the scene lacks: sources (geometric) and depth ranges (scene-wide)."""
    if any(not v.sources for v in scene.views):
        geo = geometric_sources(scene.views, max(num_sources, 1))
        for v, g in zip(scene.views, geo, strict=True):
            if not v.sources:
                v.sources, v.scores, v.source_kind = g, [0.0] * len(g), "geometric"
    known = [(v.depth_min, v.depth_max) for v in scene.views if _valid_range(v.depth_min, v.depth_max)]
    if not known:
        raise PatchreconError(f"scene {scene.name}: no view has a depth range")
    lo, hi = min(k[0] for k in known), max(k[1] for k in known)
    for v in scene.views:
        if not _valid_range(v.depth_min, v.depth_max):
            v.depth_min, v.depth_max, v.range_kind = lo, hi, "scene"


def _valid_range(lo: float | None, hi: float | None) -> bool:
    return lo is not None and hi is not None and np.isfinite([lo, hi]).all() and 0 < lo < hi


def pick_sources(view: View, num: int) -> list[int]:
    """``num`` source indices, best first; fewer available → repeated cyclically.

    Example:
        >>> pick_sources(View("a", 1, 1, np.eye(3), np.zeros((3, 4)), sources=[4, 7]), 4)
        [4, 7, 4, 7]
    """
    if not view.sources:
        raise PatchreconError(f"view {view.name} has no source views")
    return [view.sources[i % len(view.sources)] for i in range(num)]
