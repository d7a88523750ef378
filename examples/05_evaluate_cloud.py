"""Evaluate your own point cloud (from patchrecon or any other tool) against a ground-truth cloud:
DTU accuracy / completeness and precision / recall / F-score at several tolerances.

    python examples/05_evaluate_cloud.py --cloud my_cloud.ply --gt gt.ply --tolerances 1 2 5
    python examples/05_evaluate_cloud.py        # a noisy copy of a synthetic scene's GT cloud

Distances are in the clouds' own units (both clouds must share one frame: align them first).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from patchrecon.evaluation.pointcloud import evaluate_cloud, read_points
from patchrecon.evaluation.report import print_report, write_json
from patchrecon.io.ply import write_ply


def noisy_copy(out: Path) -> tuple[Path, Path]:
    """A GT cloud and a 'reconstruction': 60 % of its points, 1.5 units of noise, some outliers."""
    from patchrecon.synthetic import generate

    gt = generate("rich", out / "scene", seed=1, num_views=4, width=160, height=120) / "gt_points.ply"
    rng = np.random.default_rng(0)
    pts = read_points(gt)
    pts = pts[rng.random(len(pts)) < 0.6]
    pts = pts + rng.normal(0, 1.5, pts.shape)
    outliers = pts[rng.choice(len(pts), len(pts) // 50)] + rng.normal(0, 40, (len(pts) // 50, 3))
    write_ply(out / "my_cloud.ply", np.vstack([pts, outliers]))
    return out / "my_cloud.ply", gt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cloud", type=Path)
    ap.add_argument("--gt", type=Path)
    ap.add_argument("--tolerances", type=float, nargs="+", default=[1.0, 2.0, 5.0])
    ap.add_argument("--out", type=Path, default=Path("example_out/05_evaluate"))
    args = ap.parse_args()

    cloud, gt = (args.cloud, args.gt) if args.cloud and args.gt else noisy_copy(args.out)
    results = evaluate_cloud(read_points(cloud), read_points(gt), tolerances=args.tolerances,
                             max_dist=20.0, density=0.2)
    print_report(results)
    write_json(results, args.out / "metrics.json")
    f = results["fscore"]
    print("F-score " + ", ".join(f"@{t}: {v:.3f}" for t, v in f.items()) + f" → {args.out / 'metrics.json'}")
    print(f"in a report: patchrecon report WS --metrics {args.out / 'metrics.json'} --gt-points {gt}")


if __name__ == "__main__":
    main()
