"""Ground-truth metrics for the report: the evaluation results (``demo``'s metrics.json or
``eval --json``) and precision / recall curves over the tolerance.

With the GT points the curve is recomputed by ``evaluate_cloud`` on a grid of tolerances (same
thinning, cap and box as the metrics); with only the results it joins their own tolerances.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..log import logger


@dataclass
class GroundTruth:
    """What the report knows from ground truth."""

    results: dict
    """Evaluation results: cloud metrics at the top level (eval --json) or under 'cloud' (demo)."""
    curve: dict | None = None
    """{tolerance, precision, recall, fscore} lists, tolerance increasing."""
    units: str = ""


def cloud_section(results: dict) -> dict | None:
    """The cloud metrics of an evaluation result (top level or under 'cloud')."""
    return results if "accuracy" in results else results.get("cloud")


def curve_from_results(cloud: dict) -> dict:
    """The curve through the tolerances the metrics were computed at."""
    keys = sorted(cloud["precision"], key=float)
    return {"tolerance": [float(k) for k in keys],
            **{m: [cloud[m][k] for k in keys] for m in ("precision", "recall", "fscore")}}


def tolerance_grid(tolerances: list[float], n: int) -> list[float]:
    """``n`` tolerances from a tenth of the smallest to twice the largest, the given ones included.

    Example:
        >>> g = tolerance_grid([1.0, 5.0], 5)
        >>> (min(g), max(g), 1.0 in g, 5.0 in g)
        (0.1, 10.0, True, True)
    """
    lo, hi = 0.1 * min(tolerances), 2.0 * max(tolerances)
    grid = np.linspace(lo, hi, max(2, n)).tolist() + list(tolerances)
    return sorted({round(t, 6) for t in grid})


def dense_curve(cloud_ply: Path, gt_ply: Path, params: dict, n: int) -> dict:
    """P / R / F of ``cloud_ply`` against ``gt_ply`` on a tolerance grid (evaluate_cloud)."""
    from ..evaluation.pointcloud import evaluate_cloud, read_points

    tols = [float(t) for t in params.get("tolerances", [1, 2, 5])]
    grid = tolerance_grid(tols, n)
    res = evaluate_cloud(read_points(cloud_ply), read_points(gt_ply), tolerances=grid,
                         max_dist=params.get("max_dist", 20.0), density=params.get("density", 0.2),
                         bbox=params.get("bbox"), seed=params.get("seed", 0))
    return curve_from_results(res)


def load_ground_truth(metrics: Path | dict | None, gt_points: Path | None, cloud_ply: Path,
                      n: int, units: str = "") -> GroundTruth | None:
    """Results from ``metrics`` (file or dict) and, with ``gt_points``, a dense curve; None if neither."""
    results = _load_results(metrics)
    if results is None and gt_points is None:
        return None
    cloud = cloud_section(results or {})
    curve = curve_from_results(cloud) if cloud else None
    if gt_points is not None and cloud_ply.is_file():
        params = (cloud or {}).get("params", {})
        try:
            curve = dense_curve(cloud_ply, Path(gt_points), params, n)
        except PatchreconError as e:
            logger.warning("report: no precision / recall curve: %s", e)
    return GroundTruth(results or {}, curve, units)


def _load_results(metrics: Path | dict | None) -> dict | None:
    if metrics is None or isinstance(metrics, dict):
        return metrics
    path = Path(metrics)
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise PatchreconError(f"cannot read metrics {path}: {e}") from e


def demo_ground_truth(ws_root: Path) -> tuple[Path | None, Path | None, str]:
    """(metrics.json, gt_points.ply, units) of a `demo` folder when ``ws_root`` is its recon/
    (None, None, '' otherwise)."""
    root = Path(ws_root).resolve()
    if root.name != "recon":
        return None, None, ""
    metrics, scene = root.parent / "metrics.json", root.parent / "scene"
    gt = scene / "gt_points.ply"
    return (metrics if metrics.is_file() else None), (gt if gt.is_file() else None), scene_units(scene)


def scene_units(folder: Path) -> str:
    """The 'units' of a synthetic scene's scene.json meta ('' when unknown)."""
    try:
        return str(json.loads((Path(folder) / "scene.json").read_text())["meta"].get("units", ""))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return ""
