"""Point-cloud evaluation benchmark: N vs N points (default 2 M vs 2 M) with the DTU defaults.

The GT is N points on a wavy 500 mm × 500 mm surface (≈ 0.35 mm spacing at 2 M); the reconstruction
is N other points on it with 0.3 mm Gaussian noise and 5 % outliers in the box. Prints the time of
each phase (thinning at --density, the two nearest-neighbour passes) and the metrics as JSON.

    .venv/bin/python pipelines/bench_eval.py                 # 2 M vs 2 M, target < 30 s on 2 cores
    .venv/bin/python pipelines/bench_eval.py --points 200000
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.evaluation import pointcloud  # noqa: E402
from patchrecon.evaluation.report import jsonable  # noqa: E402
from patchrecon.utils import peak_rss_mb  # noqa: E402


def surface(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points on z = 10·sin(x/30)·cos(y/40) over [0, 500]² mm."""
    xy = rng.uniform(0.0, 500.0, (n, 2))
    return np.c_[xy, 10.0 * np.sin(xy[:, 0] / 30.0) * np.cos(xy[:, 1] / 40.0)]


def clouds(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = surface(n, rng)
    rec = surface(n, rng) + rng.normal(0.0, 0.3, (n, 3))
    outliers = rng.random(n) < 0.05
    rec[outliers] = rng.uniform([0, 0, -30], [500, 500, 30], (int(outliers.sum()), 3))
    return rec, gt


def timed_phases(rec: np.ndarray, gt: np.ndarray, density: float, max_dist: float) -> dict:
    """Wall time of the phases evaluate_cloud runs, measured one by one, then of the whole call."""
    t = {}
    t0 = time.perf_counter()
    keep = pointcloud.reduce_points(rec, density)
    t["thinning"] = time.perf_counter() - t0
    data = rec[keep]
    t0 = time.perf_counter()
    pointcloud._distances(data, gt, max_dist)
    t["cloud_to_gt"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pointcloud._distances(gt, data, max_dist)
    t["gt_to_cloud"] = time.perf_counter() - t0
    return {k: round(v, 2) for k, v in t.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--points", type=int, default=2_000_000)
    p.add_argument("--density", type=float, default=0.2)
    p.add_argument("--max-dist", type=float, default=20.0)
    a = p.parse_args(argv)
    rec, gt = clouds(a.points)
    phases = timed_phases(rec, gt, a.density, a.max_dist)
    t0 = time.perf_counter()
    res = pointcloud.evaluate_cloud(rec, gt, (1, 2, 5), max_dist=a.max_dist, density=a.density)
    total = round(time.perf_counter() - t0, 2)
    keys = ("accuracy", "completeness", "overall", "fscore", "counts")
    report = {"points": a.points, "evaluate_cloud_seconds": total, "phases_seconds": phases,
              "peak_rss_mb": round(peak_rss_mb(), 1), **{k: res[k] for k in keys}}
    print(json.dumps(jsonable(report), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
