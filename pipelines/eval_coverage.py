"""Image coverage of a cloud: the share of a region of each photo (default: its lower third, the
ground in front of a facade) onto which some point of the cloud projects, in cells of ``--cell`` px.
Visibility is not tested (a point behind a wall still covers), the same way for every cloud, so the
figure compares clouds of one scene, e.g. patchrecon's and the peer's (OpenMVS) in the same frame.

    .venv/bin/python pipelines/eval_coverage.py WORKSPACE [--cloud C.ply ...] [--region lower_third]

Prints one JSON line per cloud: points, coverage (mean over photos), per-photo coverage.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.io.ply import read_ply  # noqa: E402
from patchrecon.scene import Scene, View  # noqa: E402
from patchrecon.workspace import Workspace  # noqa: E402

REGIONS = {"lower_third": (2 / 3, 1.0), "upper_third": (0.0, 1 / 3), "all": (0.0, 1.0)}
"""Rows of the photo, as shares of its height (top, bottom)."""


def covered_cells(points: np.ndarray, view: View, cell: int) -> np.ndarray:
    """(rows, cols) bool grid of ``cell``-px cells of the photo that some point (N, 3) projects into."""
    X = points @ view.R.T + view.t
    front = X[:, 2] > 0
    u = (view.K[0, 0] * X[front, 0] + view.K[0, 1] * X[front, 1]) / X[front, 2] + view.K[0, 2]
    v = view.K[1, 1] * X[front, 1] / X[front, 2] + view.K[1, 2]
    rows, cols = -(-view.height // cell), -(-view.width // cell)
    ok = (u >= -0.5) & (u < view.width - 0.5) & (v >= -0.5) & (v < view.height - 0.5)
    grid = np.zeros((rows, cols), bool)
    grid[((v[ok] + 0.5) // cell).astype(int), ((u[ok] + 0.5) // cell).astype(int)] = True
    return grid


def coverage(points: np.ndarray, scene: Scene, region: str, cell: int) -> dict:
    top, bottom = REGIONS[region]
    per = {}
    for view in scene.views:
        g = covered_cells(points, view, cell)
        r0, r1 = int(round(top * g.shape[0])), int(round(bottom * g.shape[0]))
        per[view.stem] = round(float(g[r0:r1].mean()), 4)
    return {"coverage": round(float(np.mean(list(per.values()))), 4), "per_photo": per}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--cloud", type=Path, action="append", default=[])
    ap.add_argument("--region", choices=sorted(REGIONS), default="lower_third")
    ap.add_argument("--cell", type=int, default=8)
    args = ap.parse_args(argv)
    ws = Workspace(args.workspace)
    scene = Scene.from_json(ws.scene_json)
    for path in args.cloud or [ws.fused_ply]:
        pts = read_ply(path)["xyz"]
        print(json.dumps({"cloud": str(path), "points": len(pts), "region": args.region,
                          **coverage(pts, scene, args.region, args.cell)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
