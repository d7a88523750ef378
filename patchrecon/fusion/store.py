"""The maps fusion reads from a workspace: depth, confidence, colours and world normals per view,
read lazily and cached LRU (a reference and its sources stay in memory, not the whole scene)."""

from __future__ import annotations

import threading
from collections import OrderedDict

import cv2
import numpy as np

from ..io.pfm import read_pfm
from ..normals import normals_from_depth
from ..scene import Scene, View
from ..utils import brightest
from ..workspace import Workspace


def view_K(view: View, depth: np.ndarray) -> np.ndarray:
    """The view's intrinsics at its depth map's size."""
    h, w = depth.shape
    return view.scaled_K(w, h)


class MapStore:
    """Depth maps, confidences, images and normals of a workspace, cached LRU (``capacity`` views)."""

    def __init__(self, ws: Workspace, scene: Scene, capacity: int = 12, normal_radius: int = 3):
        self.ws, self.scene, self.capacity = ws, scene, max(capacity, 2)
        self.normal_radius = normal_radius
        self._cache: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._lock = threading.Lock()  # views may be worked on threads (``planes.per_view``)
        self.no_confidence: list[str] = []
        self.no_image: list[str] = []

    def has_depth(self, i: int) -> bool:
        return self.ws.depth_path(self.scene.views[i].stem).exists()

    def _cached(self, kind: str, i: int, make) -> np.ndarray:
        key = (kind, i)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
        value = make()  # outside the lock: two threads may both make it, the same value
        with self._lock:
            self._cache[key] = value
            while len(self._cache) > 3 * self.capacity:
                self._cache.popitem(last=False)
        return value

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32, non-finite and negative values set to 0 (invalid)."""
        def read():
            d = read_pfm(self.ws.depth_path(self.scene.views[i].stem))
            return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
        return self._cached("depth", i, read)

    def confidence(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) float32 at the depth map's size; all ones when the map is missing."""
        view = self.scene.views[i]
        path = self.ws.conf_path(view.stem)
        if not path.exists():
            self.no_confidence.append(view.stem)
            return np.ones(shape, np.float32)
        c = read_pfm(path)
        if c.shape != shape:
            c = cv2.resize(c, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
        return np.nan_to_num(c, nan=0.0)

    def colors(self, i: int) -> np.ndarray:
        """(H·W, 3) uint8 RGB of the view's image at its depth map's size; grey when unreadable."""
        return self._cached("colors", i, lambda: self._read_colors(i))

    def _read_colors(self, i: int) -> np.ndarray:
        view, shape = self.scene.views[i], self.depth(i).shape
        img = cv2.imread(str(self.ws.images / view.name), cv2.IMREAD_COLOR)
        if img is None:
            self.no_image.append(view.name)
            return np.full((shape[0] * shape[1], 3), 128, np.uint8)
        if img.shape[:2] != shape:
            img = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB).reshape(-1, 3)

    def grey(self, i: int) -> np.ndarray:
        """(H, W) float32 grey photo at the depth map's size, blurred by 1 px (the planes pass's and
        the refinement's photometric tests)."""
        def make():
            rgb = self.colors(i).reshape(*self.depth(i).shape, 3)
            return cv2.GaussianBlur(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 1.0)
        return self._cached("grey", i, make)

    def has_signal(self, i: int, level: float) -> np.ndarray:
        """(H·W,) bool: the pixel's brightest channel is above ``level`` grey levels (0: every pixel).
        Underexposed pixels carry no reliable photometric signal: their depth is the network's guess
        from context (the black cloth behind templeSR and dinoSR, and the object's edge against it)."""
        rgb = self.colors(i)
        if level <= 0:
            return np.ones(len(rgb), bool)
        return brightest(rgb) > level

    def normals(self, i: int) -> np.ndarray:
        """(H·W, 3) float32 world normals from the depth map, facing the camera; 0 where undefined."""
        def make():
            view, depth = self.scene.views[i], self.depth(i)
            r = self.normal_radius
            n = normals_from_depth(depth, view_K(view, depth), step=r, smooth=r).reshape(-1, 3)
            return n @ view.R.astype(np.float32)  # camera → world: R.T @ n, row-wise
        return self._cached("normals", i, make)
