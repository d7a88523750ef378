"""Photo textures: surfaces textured with crops of real photos from any folder of images.

Each mesh whose material has pattern 'photo' gets its own square crop of one photo (file, position,
size, the surface area it covers, its rotation and offset all drawn from the seed). The crop is mapped
in world space, so every view sees the same texture: flat-shaded meshes by a planar projection along
each triangle's own normal (undistorted on planes at any orientation), smooth ones by triplanar
blending. Outside the crop the texture repeats mirrored (no seams). The crop is resampled (area
averaging) to about one texel per image pixel at the scene's typical viewing distance, so it does
not alias. Photos are read, never written: the scene folder records only their relative paths.

Weak texture is decided per texel: where the local standard deviation (``WEAK_WINDOW`` texels) of the
crop's grey level, times the material's amplitude, is below ``WEAK_STD``, the surface counts as weakly
textured (weak_masks), like a procedural material with amplitude < ``materials.WEAK_AMPLITUDE``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..errors import PatchreconError
from .world import World

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
EXTENT_SHARE = (0.35, 1.0)
"""Range of the side of the surface square one crop covers, as a share of the mesh's largest extent
(clipped to ``EXTENT_MM``): a crop spans an object, the ground repeats it only a few times."""
EXTENT_MM = (60.0, 1500.0)
CROP_SHARE = (0.15, 0.5)
"""Range of the crop side as a share of the photo's shorter side."""
MAX_TEXELS = 1024
ALBEDO_SCALE = 0.9
"""Linear albedo of a white photo pixel."""
WEAK_STD = 0.01
"""Local grey-level standard deviation (0–1 scale, ≈ 2.5 of 255) under which a texel is weak."""
WEAK_WINDOW = 7
TRIES = 6
MIN_TEXTURED = 0.5
"""A drawn crop with fewer than this share of textured (not weak) texels is drawn again (up to
``TRIES`` draws; the most textured is kept), so nearly blank crops (black backgrounds, sky) stay rare."""


def list_images(folder: Path) -> list[Path]:
    """The image files under ``folder`` (recursive), sorted by relative path; raises if there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise PatchreconError(f"texture folder {folder} does not exist or is not a folder")
    try:
        files = [p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    except OSError as e:
        raise PatchreconError(f"cannot list texture folder {folder}: {e}") from None
    if not files:
        raise PatchreconError(f"texture folder {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    return sorted(files, key=lambda p: p.relative_to(folder).as_posix())


@lru_cache(maxsize=8)
def _decode(path: str, mtime_ns: int, size: int) -> np.ndarray | None:
    """Read-only BGR pixels, kept for the next scenes of the same process (keyed by file state)."""
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is not None:
        image.flags.writeable = False
    return image


class PhotoBank:
    """The photos of one folder, decoded on first use."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.files = list_images(self.folder)

    def photo(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 **BGR** (read-only) of file ``i``."""
        st = self.files[i].stat()
        image = _decode(str(self.files[i]), st.st_mtime_ns, st.st_size)
        if image is None or min(image.shape[:2]) < 8:
            raise PatchreconError(f"cannot read texture image {self.files[i]} (not an image, or smaller "
                                  f"than 8×8)")
        return image

    def name(self, i: int) -> str:
        return self.files[i].relative_to(self.folder).as_posix()


@dataclass
class PhotoTexture:
    texels: np.ndarray
    """(n, n, 4) float32: linear RGB albedo, then the local grey-level standard deviation."""
    texel_mm: float
    angle: float
    """Rotation (radians) of the texture in its projection plane."""
    origin: tuple[float, float]
    """Texel coordinates of the world origin's projection."""
    source: str
    """Photo path relative to the texture folder."""
    crop: tuple[int, int, int]
    """(x, y, side) of the crop in the photo, pixels."""


def texels_of(crop: np.ndarray, n: int) -> np.ndarray:
    """(n, n, 4) float32 texels (linear albedo, local grey std) of an 8-bit RGB crop (S, S, 3)."""
    small = cv2.resize(crop, (n, n), interpolation=cv2.INTER_AREA if n < crop.shape[0] else cv2.INTER_LINEAR)
    encoded = small.astype(np.float32) / np.float32(255.0)
    grey = cv2.cvtColor(encoded, cv2.COLOR_RGB2GRAY)
    k = (WEAK_WINDOW, WEAK_WINDOW)
    mean = cv2.blur(grey, k, borderType=cv2.BORDER_REFLECT)
    sq = cv2.blur(grey * grey, k, borderType=cv2.BORDER_REFLECT)
    std = np.sqrt(np.clip(sq - mean * mean, 0.0, None))
    return np.dstack([encoded**2.2 * np.float32(ALBEDO_SCALE), std]).astype(np.float32)


def cut_texture(bank: PhotoBank, rng: np.random.Generator, footprint_mm: float,
                size_mm: float) -> PhotoTexture:
    """One crop drawn with ``rng`` for a mesh ``size_mm`` large, resampled to ≈ ``footprint_mm`` per
    texel (see ``MIN_TEXTURED``)."""
    best, best_score = None, -1.0
    for _ in range(TRIES):
        i = int(rng.integers(len(bank.files)))
        photo = bank.photo(i)
        h, w = photo.shape[:2]
        side = max(8, int(round(rng.uniform(*CROP_SHARE) * min(h, w))))
        y, x = int(rng.integers(h - side + 1)), int(rng.integers(w - side + 1))
        extent = float(np.clip(rng.uniform(*EXTENT_SHARE) * size_mm, *EXTENT_MM))
        n = int(np.clip(round(extent / footprint_mm), 8, min(side, MAX_TEXELS)))
        texels = texels_of(np.ascontiguousarray(photo[y:y + side, x:x + side, ::-1]), n)
        score = float((texels[..., 3] >= WEAK_STD).mean())
        if score > best_score:
            best, best_score = (texels, extent / n, bank.name(i), (x, y, side)), score
        if score >= MIN_TEXTURED:
            break
    texels, texel_mm, name, crop = best
    n = len(texels)
    origin = (float(rng.uniform(0, 2 * n)), float(rng.uniform(0, 2 * n)))
    return PhotoTexture(texels, float(texel_mm), float(rng.uniform(0, 2 * np.pi)), origin, name, crop)


def attach_photo_textures(world: World, folder: Path, seed: int, footprint_mm: float) -> World:
    """Give every mesh with a 'photo' material its crop (in place; logged in ``world.texture_log``)."""
    bank = PhotoBank(folder)
    for g, mesh in enumerate(world.meshes):
        if mesh.material.pattern != "photo":
            continue
        size = float(np.ptp(mesh.vertices, axis=0).max())
        tex = cut_texture(bank, np.random.default_rng([seed, 400, g]), footprint_mm, size)
        mesh.texture = tex
        world.texture_log.append({"mesh": g, "role": mesh.role, "image": tex.source, "crop": list(tex.crop),
                                  "texel_mm": round(tex.texel_mm, 4)})
    return world


def lookup(tex: PhotoTexture, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 4) bilinear texels at plane coordinates (mm) ``s``, ``t`` (N,), mirrored repeat."""
    c, si = np.cos(tex.angle), np.sin(tex.angle)
    n = len(tex.texels)
    out = np.zeros((len(s), 4), dtype=np.float64)
    idx, frac = [], []
    for coord, o in ((c * s - si * t, tex.origin[0]), (si * s + c * t, tex.origin[1])):
        m = np.mod(coord / tex.texel_mm + o, 2 * n)
        q = np.where(m < n, m, 2 * n - m) - 0.5
        q0 = np.floor(q)
        frac.append(q - q0)
        idx.append((np.clip(q0, 0, n - 1).astype(np.int64), np.clip(q0 + 1, 0, n - 1).astype(np.int64)))
    (x0, x1), (y0, y1), fx, fy = *idx, frac[0][:, None], frac[1][:, None]
    img = tex.texels
    out += (1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x1]
    out += (1 - fx) * fy * img[y1, x0] + fx * fy * img[y1, x1]
    return out


def planar_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (N, 3) per plane normal (N, 3); the same for n and −n (view-independent).

    Example:
        >>> u, v = planar_basis(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
        >>> (u.round(6) + 0.0).tolist(), (v.round(6) + 0.0).tolist()
        ([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0]], [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    """
    rows = np.arange(len(normals))
    n = normals * np.sign(normals[rows, np.abs(normals).argmax(1)])[:, None]
    a = np.zeros_like(n)
    a[rows, np.abs(n).argmin(1)] = 1.0
    u = np.cross(a, n)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(n, u)


def sample_texture(tex: PhotoTexture, points: np.ndarray, face_normals: np.ndarray,
                   shading_normals: np.ndarray, triplanar: bool) -> np.ndarray:
    """(N, 4) texels at world points (N, 3): planar along ``face_normals``, or triplanar blending of
    the three axis projections weighted by ``shading_normals`` (smooth surfaces)."""
    if not triplanar:
        u, v = planar_basis(face_normals)
        return lookup(tex, np.einsum("ij,ij->i", points, u), np.einsum("ij,ij->i", points, v))
    w = np.abs(shading_normals) ** 4
    w /= w.sum(1, keepdims=True)
    return sum(w[:, k:k + 1] * lookup(tex, points[:, a], points[:, b])
               for k, (a, b) in enumerate(((1, 2), (0, 2), (0, 1))))
