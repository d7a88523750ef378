"""Scene / View: what the views stage writes to ``scene.json`` and every later stage reads.

Conventions (COLMAP): ``cam_from_world`` is the 3x4 world→camera matrix [R|t], x_cam = R·X + t;
``K`` is the 3x3 PINHOLE intrinsic matrix of the *undistorted* image of size (width, height).
Pixel convention inside patchrecon (scene.json, cams/, the network, fusion): OpenCV's — the centre
of the pixel in column u, row v is at (u, v), so the top-left pixel centre is (0, 0). COLMAP puts it
at (0.5, 0.5): convert with ``colmap_to_opencv_K`` / ``opencv_to_colmap_K`` at that boundary only.
Depth is the camera-z of a point.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import PatchreconError
from .workspace import write_json_atomic

SCENE_VERSION = 1


def colmap_to_opencv_K(K: np.ndarray) -> np.ndarray:
    """COLMAP intrinsics (top-left pixel centre at 0.5) → patchrecon/OpenCV (at 0).

    Example:
        >>> colmap_to_opencv_K(np.array([[500., 0, 320], [0, 500, 240], [0, 0, 1]]))[0, 2].item()
        319.5
    """
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def opencv_to_colmap_K(K: np.ndarray) -> np.ndarray:
    """Inverse of ``colmap_to_opencv_K``."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def scale_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing an image by (sx, sy), with OpenCV pixel centres.

    Example:
        >>> scale_K(np.array([[100., 0, 49.5], [0, 100, 49.5], [0, 0, 1]]), 0.5, 0.5)[0, 2].item()
        24.5
    """
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


@dataclass
class View:
    """One undistorted image with its camera, depth range and ranked source views."""

    name: str
    """Image file name relative to the workspace ``images/`` folder."""
    width: int
    height: int
    K: np.ndarray
    """(3, 3) float64 intrinsics."""
    cam_from_world: np.ndarray
    """(3, 4) float64 world→camera [R|t]."""
    depth_min: float | None = None
    depth_max: float | None = None
    sources: list[int] = field(default_factory=list)
    """Indices (into Scene.views) of the source views, best first."""
    scores: list[float] = field(default_factory=list)
    """Score of each source (co-visibility, or the geometric fallback score)."""
    source_kind: str = "covisibility"
    """How the sources were chosen: 'covisibility' or 'geometric' (fallback for weak texture)."""
    range_kind: str = "sparse"
    """How the depth range was found: 'sparse' (own points) or 'scene' (fallback bounds)."""

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.cam_from_world = np.asarray(self.cam_from_world, dtype=np.float64).reshape(3, 4)

    @property
    def stem(self) -> str:
        """File-system safe id of the view (image name without extension, '/' → '__')."""
        return Path(self.name).with_suffix("").as_posix().replace("/", "__")

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world[:, :3]

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world[:, 3]

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def extrinsic(self) -> np.ndarray:
        """(4, 4) world→camera matrix."""
        E = np.eye(4)
        E[:3] = self.cam_from_world
        return E

    @property
    def best_source(self) -> int | None:
        return self.sources[0] if self.sources else None

    def scaled_K(self, width: int, height: int) -> np.ndarray:
        """Intrinsics for the image resized to (width, height) (pixel-centre aware)."""
        return scale_K(self.K, width / self.width, height / self.height)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["K"] = self.K.tolist()
        d["cam_from_world"] = self.cam_from_world.tolist()
        return d


@dataclass
class Scene:
    """All views of a workspace plus free-form metadata (bounds, how it was built)."""

    views: list[View]
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.views)

    def index(self, name: str) -> int:
        for i, v in enumerate(self.views):
            if v.name == name:
                return i
        raise KeyError(name)

    def to_json(self, path: Path) -> None:
        write_json_atomic(path, {"version": SCENE_VERSION, "meta": self.meta,
                                 "views": [v.to_dict() for v in self.views]})

    @classmethod
    def from_json(cls, path: Path) -> Scene:
        path = Path(path)
        if not path.exists():
            raise PatchreconError(f"{path} not found: run `patchrecon views` on this workspace first")
        try:
            d = json.loads(path.read_text())
            views = [View(**v) for v in d["views"]]
        except (ValueError, KeyError, TypeError) as e:
            raise PatchreconError(f"{path} is not a valid scene file ({e})") from e
        return cls(views=views, meta=d.get("meta", {}))
