"""Training samples from scenes: image reading, consistent resize and crops, the Dataset.

Pseudo-labels (self-training, ``patchrecon.pseudo``): an ``.npz`` per view with ``depth`` (h, w)
float32 (0 = no label) and ``weight`` (h, w) float32 in [0, 1] over the whole view at any size of
the view's aspect. A dataset given them adds to each sample the reference's labels resized to the
reference image's size (nearest pixel centre: labels are never blended) and cropped with it::

    pseudo_depth (H, W), pseudo_weight (H, W)    float32, zeros where (or when) there is no label
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ..errors import PatchreconError
from ..log import logger
from ..scene import scale_K
from .scenes import SceneData, find_scenes, pick_sources, prepare_scene

# ---------------------------------------------------------------------------------------------
# Images, resizing, crops


def read_image(path: Path) -> np.ndarray:
    """Image file → (H, W, 3) float32 RGB in [0, 1] (8- or 16-bit, grey or colour)."""
    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    except cv2.error as e:  # e.g. more pixels than OpenCV's limit (CV_IO_MAX_IMAGE_PIXELS)
        raise PatchreconError(f"cannot read image {path}: {str(e).strip().splitlines()[-1]}") from e
    if img is None or img.size == 0:
        raise PatchreconError(f"cannot read image {path}")
    if img.ndim == 3 and img.shape[2] not in (1, 3, 4):
        img = img[..., 0]  # grey + alpha (2 channels) and the like: the first channel
    scale = _SCALES.get(img.dtype.kind + str(img.dtype.itemsize))
    if scale is None:
        raise PatchreconError(f"cannot read image {path}: unsupported pixel type {img.dtype}")
    img = img.astype(np.float32)
    if img.ndim == 2 or img.shape[2] == 1:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return np.clip(cv2.cvtColor(img, cv2.COLOR_BGR2RGB) / scale, 0, 1)


_SCALES = {"u1": 255.0, "u2": 65535.0, "f4": 1.0, "f8": 1.0}
"""Pixel type (numpy kind + bytes) → the value of white."""


def resize_scale(width: int, height: int, max_size: int, min_hw: tuple[int, int] = (0, 0)) -> float:
    """Scale making the longest side ≤ ``max_size`` (0: keep), but at least covering ``min_hw``.

    Example:
        >>> resize_scale(1280, 960, 640), resize_scale(100, 80, 640, (128, 160))
        (0.5, 1.6)
    """
    s = min(1.0, max_size / max(width, height)) if max_size > 0 else 1.0
    return max(s, min_hw[0] / height, min_hw[1] / width)


def resize_view(image: np.ndarray, K: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Resize an (H, W, 3) image by ``scale`` and its intrinsics consistently (pixel-centre aware)."""
    h, w = image.shape[:2]
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    if (nw, nh) == (w, h):
        return image, np.array(K, np.float64)
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    return cv2.resize(image, (nw, nh), interpolation=interp), scale_K(K, nw / w, nh / h)


def crop_view(image: np.ndarray, K: np.ndarray, x0: int, y0: int, width: int, height: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """Crop (x0, y0, width, height) out of an (H, W, 3) image; the principal point moves by (−x0, −y0).

    Example:
        >>> crop_view(np.zeros((10, 10, 3)), np.eye(3), 2, 3, 4, 4)[1][:2, 2].tolist()
        [-2.0, -3.0]
    """
    K = np.array(K, np.float64)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return image[y0:y0 + height, x0:x0 + width], K


def project(K: np.ndarray, cam_from_world: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, float]:
    """World point X (3,) → pixel (u, v) and depth z in a camera."""
    x = K @ (cam_from_world[:3, :3] @ X + cam_from_world[:3, 3])
    return x[:2] / x[2] if x[2] > 0 else np.full(2, np.nan), float(x[2])


def backproject(K: np.ndarray, cam_from_world: np.ndarray, uv: np.ndarray, depth: float) -> np.ndarray:
    """Pixel (u, v) at camera depth → world point (3,)."""
    ray = np.linalg.solve(K, np.array([uv[0], uv[1], 1.0])) * depth
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return R.T @ (ray - t)


def _centred_offset(centre: float, size: int, full: int) -> int:
    """Top-left of a ``size`` window centred at ``centre`` and kept inside [0, full)."""
    if not np.isfinite(centre):
        centre = full / 2
    return int(np.clip(round(centre - size / 2), 0, full - size))


def resize_nearest(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` (h, w) sampled at the pixel centres of a ``size`` (H, W) grid over the same view.

    Example:
        >>> resize_nearest(np.arange(4.0).reshape(2, 2), (4, 4))[0].tolist()
        [0.0, 0.0, 1.0, 1.0]
    """
    h, w = image.shape[:2]
    H, W = size
    if (h, w) == (H, W):
        return image
    rows = np.clip(np.floor((np.arange(H) + 0.5) * h / H), 0, h - 1).astype(np.int64)
    cols = np.clip(np.floor((np.arange(W) + 0.5) * w / W), 0, w - 1).astype(np.int64)
    return image[rows[:, None], cols[None, :]]


def read_labels(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A pseudo-label file → (depth (h, w), weight (h, w)) float32 (format in the module docstring)."""
    try:
        with np.load(path) as f:
            depth, weight = f["depth"].astype(np.float32), f["weight"].astype(np.float32)
    except (OSError, KeyError, ValueError) as e:
        raise PatchreconError(f"cannot read pseudo-labels {path}: {e}") from e
    if depth.shape != weight.shape or depth.ndim != 2:
        raise PatchreconError(f"{path}: depth {depth.shape} and weight {weight.shape} must be one (h, w)")
    return depth, weight


def check_size(height: int, width: int) -> None:
    if height <= 0 or width <= 0 or height % 32 or width % 32:
        raise PatchreconError(f"training size {width}x{height} must be positive multiples of 32")


# ---------------------------------------------------------------------------------------------
# The dataset


class MVSDataset(torch.utils.data.Dataset):
    """Samples over every view with sources of every scene (see the module docstring for the dict).

    Randomness (crop position, DTU lighting) comes from ``numpy.random.default_rng([seed, epoch, i])``,
    so a sample depends only on (seed, epoch, index): resuming a run reproduces it exactly.
    ``random=False`` gives centred crops and a fixed lighting (evaluation). ``pseudo`` maps (scene
    index, view index) to a pseudo-label file (module docstring); with it every sample carries
    ``pseudo_depth`` / ``pseudo_weight`` (zeros for views without a file).
    """

    def __init__(self, scenes: list[SceneData], num_sources: int = 4, height: int = 256, width: int = 320,
                 max_image_size: int = 640, seed: int = 0, random: bool = True,
                 pseudo: dict[tuple[int, int], Path] | None = None) -> None:
        check_size(height, width)
        for s in scenes:
            prepare_scene(s, num_sources)
        self.scenes, self.num_sources, self.seed, self.random = scenes, num_sources, seed, random
        self.pseudo = pseudo
        self.height, self.width, self.max_image_size = height, width, max_image_size
        self.items = [(si, vi) for si, s in enumerate(scenes) for vi, v in enumerate(s.views) if v.sources]
        if not self.items:
            raise PatchreconError("no training sample: no view has a source view")
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __getitem__(self, i: int) -> dict:
        si, vi = self.items[i]
        return self.sample(si, vi, np.random.default_rng([self.seed, self.epoch, i]))

    def sample(self, si: int, ref: int, rng: np.random.Generator) -> dict:
        """The sample of reference ``ref`` of scene ``si`` (shapes in the module docstring)."""
        scene = self.scenes[si]
        n_alt = min(len(a) for a in scene.images)
        alt = int(rng.integers(n_alt)) if self.random else n_alt // 2
        cache: dict = {}
        ref_ids = [ref] + pick_sources(scene.views[ref], self.num_sources)
        img, _ = self._resized(scene, ref, alt, cache)
        anchor = self._anchor(img.shape[1], img.shape[0], rng)
        main, offsets = self._group(scene, ref_ids, alt, anchor, cache)
        best_ids = [ref_ids[1]] + pick_sources(scene.views[ref_ids[1]], self.num_sources)
        best, _ = self._group(scene, best_ids, alt, offsets[1], cache)
        out = dict(main)
        out.update({f"best_{k}": v for k, v in best.items()})
        out["scene_index"], out["ref_index"] = torch.tensor(si), torch.tensor(ref)
        if self.pseudo is not None:
            out["pseudo_depth"], out["pseudo_weight"] = self._labels(si, ref, img.shape[:2], anchor)
        return out

    def _labels(self, si: int, vi: int, size: tuple[int, int], anchor: tuple[int, int]
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """View ``vi``'s pseudo-labels at the resized image ``size`` (h, w), cropped at ``anchor``
        like the image: two (H, W) tensors, zeros when the view has none."""
        path = self.pseudo.get((si, vi))
        if path is None:
            return torch.zeros(self.height, self.width), torch.zeros(self.height, self.width)
        x, y = anchor
        maps = [resize_nearest(m, size)[y:y + self.height, x:x + self.width] for m in read_labels(path)]
        return tuple(torch.from_numpy(np.ascontiguousarray(m)) for m in maps)

    def _anchor(self, w: int, h: int, rng: np.random.Generator) -> tuple[int, int]:
        if self.random:
            return int(rng.integers(w - self.width + 1)), int(rng.integers(h - self.height + 1))
        return (w - self.width) // 2, (h - self.height) // 2

    def _resized(self, scene: SceneData, vi: int, alt: int, cache: dict) -> tuple[np.ndarray, np.ndarray]:
        """View ``vi``'s image (lighting ``alt``) resized for this dataset, with its intrinsics."""
        if vi not in cache:
            view = scene.views[vi]
            img = read_image(scene.images[vi][alt])
            K = view.scaled_K(img.shape[1], img.shape[0])
            s = resize_scale(img.shape[1], img.shape[0], self.max_image_size, (self.height, self.width))
            cache[vi] = resize_view(img, K, s)
        return cache[vi]

    def _group(self, scene: SceneData, ids: list[int], alt: int, anchor: tuple[int, int], cache: dict
               ) -> tuple[dict, list[tuple[int, int]]]:
        """Crops of views ``ids``: ids[0] at ``anchor``, the others centred on the projection of its
        crop centre at mid-range depth. Returns the tensors and every view's crop offset."""
        H, W = self.height, self.width
        v0 = scene.views[ids[0]]
        _, K0 = self._resized(scene, ids[0], alt, cache)
        centre = np.array([anchor[0] + (W - 1) / 2, anchor[1] + (H - 1) / 2])
        X = backproject(K0, v0.cam_from_world, centre, 0.5 * (v0.depth_min + v0.depth_max))
        imgs, Ks, Es, offsets = [], [], [], []
        for j, vi in enumerate(ids):
            img, K = self._resized(scene, vi, alt, cache)
            E = scene.views[vi].extrinsic
            if j == 0:
                x, y = anchor
            else:
                uv, _ = project(K, E, X)
                x, y = _centred_offset(uv[0], W, img.shape[1]), _centred_offset(uv[1], H, img.shape[0])
            crop, Kc = crop_view(img, K, x, y, W, H)
            imgs.append(crop)
            Ks.append(Kc)
            Es.append(E)
            offsets.append((x, y))
        return {
            "images": torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous(),
            "K": torch.from_numpy(np.stack(Ks)).float(),
            "cam_from_world": torch.from_numpy(np.stack(Es)).float(),
            "depth_min": torch.tensor(float(v0.depth_min)),
            "depth_max": torch.tensor(float(v0.depth_max)),
        }, offsets


def build_dataset(paths: list[Path], num_sources: int = 4, height: int = 256, width: int = 320,
                  max_image_size: int = 640, seed: int = 0, random: bool = True,
                  cam_format: str = "auto", pseudo_labels: bool = False) -> MVSDataset:
    """``MVSDataset`` over every scene found under ``paths`` (see ``find_scenes``); with
    ``pseudo_labels`` every sample carries the labels of its workspace (``workspace_labels``)."""
    scenes = find_scenes(paths, cam_format)
    logger.info(f"training data: {len(scenes)} scene(s), {sum(len(s) for s in scenes)} views")
    pseudo = workspace_labels(paths, scenes) if pseudo_labels else None
    return MVSDataset(scenes, num_sources, height, width, max_image_size, seed, random, pseudo=pseudo)


def workspace_labels(paths: list[Path], scenes: list[SceneData]) -> dict[tuple[int, int], Path]:
    """(scene index, view index) → ``WS/pseudo/<stem>.npz`` for every workspace among ``paths`` whose
    labelling pass finished (``pseudo/labels.json``); a scene without labels trains without the term."""
    roots = {Path(p).name: Path(p) for p in paths if (Path(p) / "pseudo" / "labels.json").exists()}
    out = {}
    for si, scene in enumerate(scenes):
        root = roots.get(scene.name)
        for vi, view in enumerate(scene.views if root is not None else []):
            f = root / "pseudo" / f"{view.stem}.npz"
            if f.exists():
                out[(si, vi)] = f
    n = len({si for si, _ in out})
    logger.info(f"pseudo-labels: {len(out)} views of {n} of {len(scenes)} scene(s)")
    if not out:
        raise PatchreconError("train.pseudo_labels is set but no training workspace has pseudo-labels "
                              "(WS/pseudo/labels.json): label them with a teacher first "
                              "(pipelines/pretrain.py --teacher)")
    return out
