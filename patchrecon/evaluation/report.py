"""Evaluation results → console tables (rich) and JSON (NaN written as null, atomically)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from rich.table import Table

from ..log import console
from ..workspace import write_json_atomic


def jsonable(obj: Any) -> Any:
    """Plain JSON types: NaN/inf → None, numpy scalars/arrays → Python, Paths → str."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return jsonable(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(results: dict, path: Path) -> None:
    write_json_atomic(Path(path), jsonable(results))


def fmt(x: Any, digits: int = 4) -> str:
    """A number for a table: None/NaN as '–', else %.{digits}g."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{digits}g}"


def cloud_table(res: dict, title: str = "point cloud vs GT") -> Table:
    table = Table(title=title)
    for col in ("metric", "value"):
        table.add_column(col, justify="right" if col == "value" else "left")
    for key in ("accuracy", "completeness", "overall", "accuracy_median", "completeness_median"):
        table.add_row(key, fmt(res[key]))
    for tol in res["precision"]:
        table.add_row(f"precision / recall / F @ {tol}",
                      " / ".join(fmt(res[k][tol], 3) for k in ("precision", "recall", "fscore")))
    c = res["counts"]
    table.add_row("points (cloud → thinned → evaluated)",
                  f"{c['cloud']} → {c['cloud_reduced']} → {c['cloud_evaluated']}")
    table.add_row("GT points (all → evaluated)", f"{c['gt']} → {c['gt_evaluated']}")
    return table


def depth_table(res: dict, title: str = "depth maps vs GT") -> Table:
    """``res``: an ``evaluate_depth_dirs`` result ({overall, views}) or one metrics dict."""
    overall, views = (res["overall"], res.get("views", {})) if "overall" in res else (res, {})
    table = Table(title=title)
    table.add_column("views")
    for col in ("abs-rel", "RMSE", "MAE", *(f"<{k}%" for k in overall["within"]), "valid", "pixels"):
        table.add_column(col, justify="right")
    rows = [("all", overall)] + (list(views.items()) if len(views) <= 12 else [])
    for name, m in rows:
        table.add_row(name, fmt(m["abs_rel"]), fmt(m["rmse"]), fmt(m["mae"]),
                      *(fmt(v, 3) for v in m["within"].values()), fmt(m["valid_share"], 3), str(m["pixels"]))
    return table


def flat_table(res: dict, title: str) -> Table:
    """Any section of scalar values (e.g. pose metrics) as metric / value rows."""
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k, v in res.items():
        if isinstance(v, (int, float, str)) or v is None:
            table.add_row(str(k), v if isinstance(v, str) else fmt(v))
    return table


def hull_table(res: dict, title: str = "visual hull") -> Table:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_row("inside hull", fmt(res["inside_share"]))
    table.add_row("seen by ≥ min_views", fmt(res["seen_share"]))
    table.add_row("points / views", f"{res['points']} / {res['views']}")
    return table


SECTIONS = {"depth": "depth maps vs GT", "depth_weak": "depth maps vs GT, weakly textured pixels"}


def print_report(results: dict) -> None:
    """A table per section present: cloud metrics (top level or 'cloud'), 'depth' and 'depth_weak'
    (evaluate_depth_dirs results or plain depth metrics), 'visual_hull', other dict sections as
    metric / value tables."""
    cloud = results if "accuracy" in results else results.get("cloud")
    if cloud:
        console.print(cloud_table(cloud))
    for key, value in results.items():
        if key in SECTIONS:
            console.print(depth_table(value, SECTIONS[key]))
        elif key == "visual_hull":
            console.print(hull_table(value))
        elif isinstance(value, dict) and key not in ("cloud", "precision", "recall", "fscore", "counts",
                                                     "params"):
            console.print(flat_table(value, key))
