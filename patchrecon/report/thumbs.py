"""Per-view thumbnails: photo | depth | confidence | the fused cloud on this view, as data URIs.

Depth is coloured like the depth stage's previews (TURBO over the 2–98th percentile of the valid
depths, invalid pixels black), confidence as grey levels over [0, 1]. The fourth image is read back
from fused.ply, not from fusion's internals: a pixel is green when a fused point (from any
reference view) projects onto it within ``kept_depth_error`` of the view's depth. It shows where
the view's depth made it into the cloud; fusion's own per-view share (pixels kept as reference or
merged into another view's point, summary.json) is smaller, since a surface can be fused from
other references without this view's pixel passing the test.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..evaluation.masks import project_pixels
from ..io.pfm import read_pfm
from ..log import logger
from .collect import ViewEntry
from .config import ReportConfig


@dataclass
class Thumbs:
    """Data URIs of one view's thumbnails (None where the input is missing)."""

    photo: str | None = None
    depth: str | None = None
    conf: str | None = None
    kept: str | None = None
    kept_share: float | None = None
    """Share of the view's valid depth pixels that a fused point lands on."""


def data_uri(bgr: np.ndarray, fmt: str = ".png", quality: int = 85) -> str:
    """An image as a ``data:`` URI (PNG, or JPEG at ``quality``)."""
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == ".jpg" else []
    ok, buf = cv2.imencode(fmt, bgr, params)
    if not ok:
        raise ValueError(f"cannot encode a {bgr.shape} image as {fmt}")
    mime = "jpeg" if fmt == ".jpg" else "png"
    return f"data:image/{mime};base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def resize_to(img: np.ndarray, width: int) -> np.ndarray:
    """Resize to ``width`` keeping the aspect ratio (area averaging)."""
    h, w = img.shape[:2]
    height = max(1, round(h * width / w))
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """(h, w) depth → BGR uint8: TURBO over the 2–98th percentile of the valid depths, 0 black."""
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros((*depth.shape, 3), np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(depth[valid], [2, 98])
    t = np.clip((np.where(valid, depth, lo) - lo) / max(hi - lo, 1e-12), 0, 1)
    colour = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = colour[valid]
    return out


def grey_conf(conf: np.ndarray) -> np.ndarray:
    """(h, w) confidence in [0, 1] → BGR grey levels (NaN black)."""
    g = (np.clip(np.nan_to_num(conf), 0, 1) * 255).astype(np.uint8)
    return cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)


def kept_mask(view: ViewEntry, depth: np.ndarray, xyz: np.ndarray, rel_error: float) -> np.ndarray:
    """(h, w) bool: pixels of ``depth`` (the view's map, any resolution) on which a point of ``xyz``
    (N, 3, world) projects within ``rel_error`` of the map's depth."""
    inside, row, col, z = project_pixels(xyz, view, *depth.shape)
    v, u, zf = row[inside].astype(np.int64), col[inside].astype(np.int64), z[inside]
    d = depth[v, u]
    hit = (d > 0) & (np.abs(zf - d) <= rel_error * d)
    mask = np.zeros(depth.shape, bool)
    mask[v[hit], u[hit]] = True
    return mask


def kept_overlay(photo: np.ndarray, share: np.ndarray) -> np.ndarray:
    """The photo (resized to ``share``) dimmed and tinted green by ``share`` (h, w) in [0, 1]: the
    share of the kept pixels under each thumbnail pixel, so a sparse mask stays sparse."""
    img = cv2.resize(photo, share.shape[::-1], interpolation=cv2.INTER_AREA).astype(np.float32) * 0.35
    green = np.array([40, 230, 40], np.float32)
    a = np.clip(share, 0, 1)[..., None]
    return np.clip(img * (1 - a) + green * a, 0, 255).astype(np.uint8)


def view_thumbs(view: ViewEntry, cloud_xyz: np.ndarray | None, conf: ReportConfig) -> Thumbs:
    """All thumbnails of one view; unreadable files are skipped with a warning."""
    t, w = Thumbs(), conf.thumb_width
    photo = _read_image(view.image)
    if photo is not None:
        t.photo = data_uri(resize_to(photo, w), ".jpg", conf.jpeg_quality)
    depth = _read_map(view.depth)
    if depth is not None:
        t.depth = data_uri(resize_to(colorize_depth(depth), w))
    cmap = _read_map(view.conf)
    if cmap is not None:
        t.conf = data_uri(resize_to(grey_conf(cmap), w))
    if depth is not None and cloud_xyz is not None:
        mask = kept_mask(view, depth, cloud_xyz, conf.kept_depth_error)
        base = photo if photo is not None else colorize_depth(depth)
        t.kept = data_uri(kept_overlay(base, resize_to(mask.astype(np.float32), w)))
        t.kept_share = float(mask.sum() / max(1, int((depth > 0).sum())))
    return t


def _read_image(path: Path | None) -> np.ndarray | None:
    if path is None:
        return None
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        logger.warning("report: cannot read %s", path)
    return img


def _read_map(path: Path | None) -> np.ndarray | None:
    if path is None:
        return None
    try:
        return np.asarray(read_pfm(path), np.float32)
    except Exception as e:  # a corrupt map must not stop the report
        logger.warning("report: cannot read %s: %s", path, e)
        return None
