"""Depth maps vs GT depth: abs-rel, RMSE, MAE, share within 1 / 2 / 5 % relative error, valid share.

Pixels evaluated: GT depth > 0 (and inside the optional region mask). Of those, a prediction is
*valid* where it is finite and > 0 (0 = invalid, the workspace convention). abs-rel, RMSE, MAE and
``within`` are over the valid pixels; ``within_total`` counts missing predictions as failures
(share of all evaluated pixels); ``valid_share`` = valid / evaluated. Folders are aggregated over
all pixels of all views (pixel-weighted), with per-view numbers alongside.
A prediction smaller (or larger) than its GT is compared at the prediction's resolution: GT and
region masks are sampled at the nearest pixel centre.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..log import logger

THRESHOLDS = (0.01, 0.02, 0.05)


def _key(t: float) -> str:
    return f"{t * 100:g}"


def depth_sums(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
               thresholds: Sequence[float] = THRESHOLDS) -> dict:
    """Additive statistics of one depth map (H, W) against GT (H, W); see ``depth_metrics``."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise PatchreconError(f"depth map shape {pred.shape} differs from GT shape {gt.shape}")
    region = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        region &= np.asarray(mask, dtype=bool)
    valid = region & np.isfinite(pred) & (pred > 0)
    p, g = pred[valid], gt[valid]
    err = np.abs(p - g)
    rel = err / g
    return {"pixels": int(region.sum()), "valid": int(valid.sum()), "abs_rel": float(rel.sum()),
            "sq": float((err**2).sum()), "abs": float(err.sum()),
            "within": {_key(t): int((rel < t).sum()) for t in thresholds}}


def add_sums(a: dict, b: dict) -> dict:
    out = {k: a[k] + b[k] for k in ("pixels", "valid", "abs_rel", "sq", "abs")}
    out["within"] = {k: a["within"][k] + b["within"][k] for k in a["within"]}
    return out


def depth_metrics(s: dict) -> dict:
    """Metrics from (summed) statistics: NaN where there is nothing to average."""
    nan = float("nan")
    v, n = s["valid"], s["pixels"]
    return {"abs_rel": s["abs_rel"] / v if v else nan, "rmse": float(np.sqrt(s["sq"] / v)) if v else nan,
            "mae": s["abs"] / v if v else nan,
            "within": {k: c / v if v else nan for k, c in s["within"].items()},
            "within_total": {k: c / n if n else nan for k, c in s["within"].items()},
            "valid_share": v / n if n else nan, "pixels": n, "valid_pixels": v}


def evaluate_depth(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                   thresholds: Sequence[float] = THRESHOLDS) -> dict:
    """Metrics of one depth map (H, W) against GT (H, W), optionally inside ``mask`` (H, W) bool.

    Example:
        >>> gt = np.full((4, 4), 2.0)
        >>> m = evaluate_depth(gt * 1.015, gt)
        >>> round(m["abs_rel"], 3), m["within"]["1"], m["within"]["2"]
        (0.015, 0.0, 1.0)
    """
    return depth_metrics(depth_sums(pred, gt, mask, thresholds))


def resample_nearest(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """``image`` (H, W) sampled at the pixel centres of a (height, width) grid (nearest pixel)."""
    H, W = image.shape[:2]
    if (H, W) == (height, width):
        return image
    if abs(W / width - H / height) > 0.02 * W / width:
        raise PatchreconError(f"aspect ratios differ: {W}×{H} vs {width}×{height}")
    rows = np.clip(np.rint((np.arange(height) + 0.5) * H / height - 0.5), 0, H - 1).astype(np.int64)
    cols = np.clip(np.rint((np.arange(width) + 0.5) * W / width - 0.5), 0, W - 1).astype(np.int64)
    return image[rows[:, None], cols[None, :]]


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (".depth.pfm", ".pfm"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def _pfm_files(folder: Path, what: str) -> dict[str, Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise PatchreconError(f"{what} folder {folder} not found")
    files = sorted(p for p in folder.glob("*.pfm") if not p.name.endswith(".conf.pfm"))
    if not files:
        raise PatchreconError(f"no .pfm depth maps in {what} folder {folder}")
    return {_stem(p): p for p in files}


def match_views(pred_dir: Path, gt_dir: Path) -> list[tuple[str, Path, Path]]:
    """(stem, prediction, GT) for every stem present in both; an error if none is."""
    pred, gt = _pfm_files(pred_dir, "depth"), _pfm_files(gt_dir, "GT depth")
    common = sorted(set(pred) & set(gt))
    if not common:
        raise PatchreconError(f"no depth map in {pred_dir} matches a GT depth map in {gt_dir} "
                              f"(e.g. '{next(iter(pred))}' vs '{next(iter(gt))}')")
    if len(common) < len(gt):
        logger.warning(f"{len(gt) - len(common)} of {len(gt)} GT views have no depth map in {pred_dir}")
    if len(common) < len(pred):
        logger.warning(f"{len(pred) - len(common)} of {len(pred)} depth maps have no GT in {gt_dir}: ignored")
    return [(s, pred[s], gt[s]) for s in common]


def _region(region_dir: Path | None, stem: str) -> np.ndarray | None:
    if region_dir is None:
        return None
    import cv2

    path = Path(region_dir) / f"{stem}.png"
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise PatchreconError(f"region mask {path} not found or unreadable")
    return mask > 127


def evaluate_depth_dirs(pred_dir: Path, gt_dir: Path, region_dir: Path | None = None,
                        thresholds: Sequence[float] = THRESHOLDS) -> dict:
    """Every ``<stem>.depth.pfm`` (or ``<stem>.pfm``) of ``pred_dir`` against ``gt_dir/<stem>.pfm``,
    inside ``region_dir/<stem>.png`` (> 127) if given. Returns {overall{...}, views{stem: {...}}}."""
    from ..io.pfm import read_pfm

    total, views = None, {}
    for stem, p_path, g_path in match_views(pred_dir, gt_dir):
        pred = read_pfm(p_path)
        h, w = pred.shape[:2]
        gt = resample_nearest(read_pfm(g_path), h, w)
        region = _region(region_dir, stem)
        region = None if region is None else resample_nearest(region, h, w)
        s = depth_sums(pred, gt, region, thresholds)
        views[stem] = depth_metrics(s)
        total = s if total is None else add_sums(total, s)
    region = str(region_dir) if region_dir else None
    return {"overall": depth_metrics(total), "views": views, "region": region}
