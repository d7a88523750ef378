"""Benchmark known-camera SfM matching: the old exhaustive pycolmap guided matching against frustum
pairs + epipolar matching (and the two mixes), on a scene with ``images/`` and ``gt_colmap/``.

Prints, per mode, the median (over ``--repeats``) wall seconds of the whole sfm stage and of its
matching step, the pairs matched, the triangulated points, the mean reprojection error and, where the
scene has ``gt_points.ply`` (synthetic scenes), the median / 90th-percentile distance of the points to
the ground truth::

    .venv/bin/python pipelines/bench_known_matching.py                       # fountain-P11, 800 px
    .venv/bin/python pipelines/bench_known_matching.py --scene /tmp/synth46 --modes frustum+epipolar

Not a test: the old mode takes minutes (fountain-P11 at 800 px: 4–9 min on two shared cores). Figures
also go to ``OUT/bench_known_matching.json``.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap

from patchrecon import sfm
from patchrecon.config import SfMConfig
from patchrecon.io.colmap import read_model
from patchrecon.io.ply import read_ply
from patchrecon.log import setup_logging
from patchrecon.workspace import Workspace, write_json_atomic

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MODES = {"exhaustive+pycolmap": ("matcher", "pycolmap"), "frustum+pycolmap": ("frustum", "pycolmap"),
         "exhaustive+epipolar": ("matcher", "epipolar"), "frustum+epipolar": ("frustum", "epipolar")}
"""Mode name → (known_pair_selection, known_matching); 'exhaustive' = the pycolmap matcher's pairs."""


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", type=Path, default=DATA / "strecha_fountain_p11",
                   help="folder with images/ and gt_colmap/ (and gt_points.ply for accuracy)")
    p.add_argument("--out", type=Path, default=None, help="scratch folder (default: a temporary one)")
    p.add_argument("--max-image-size", type=int, default=800)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--modes", default="exhaustive+pycolmap,frustum+epipolar",
                   help=f"comma-separated, from {', '.join(MODES)}")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an SfMConfig field in every mode, e.g. known_max_pairs_per_image=15")
    p.add_argument("--verbose", action="store_true")
    return p.parse_args()


def config(args: argparse.Namespace) -> SfMConfig:
    """SfMConfig at ``--max-image-size`` and ``--threads`` with the ``--set`` overrides (typed as fields)."""
    conf = SfMConfig(max_image_size=args.max_image_size, num_threads=args.threads)
    for item in args.set:
        key, _, value = item.partition("=")
        if not hasattr(conf, key):
            raise SystemExit(f"SfMConfig has no field '{key}'")
        kind = type(getattr(conf, key))
        setattr(conf, key, value.lower() in ("1", "true", "yes") if kind is bool else kind(value))
    return conf


def run_once(scene: Path, out: Path, conf: SfMConfig) -> dict:
    """Known-camera sfm from scratch into ``out``: seconds (stage, matching), pairs, points, accuracy."""
    cpu0 = cpu_seconds()
    sfm.main(conf, scene / "images", out, cameras=scene / "gt_colmap", overwrite=True)
    cpu = cpu_seconds() - cpu0
    s = Workspace(out).read_summary()["sfm"]
    matching = next(v for k, v in s["steps"].items() if k.startswith("matching"))
    with pycolmap.Database.open(out / ".sfm" / "database.db") as d:
        pairs = d.num_matched_image_pairs()
    r = {"seconds": s["seconds"], "cpu_seconds": round(cpu, 1), "matching_seconds": matching, "pairs": pairs,
         "points": s["points"], "mean_reproj_error": s["mean_reproj_error"], "matcher": s["matcher"]}
    if (scene / "gt_points.ply").exists():
        r.update(gt_distances(out / ".sfm" / "model", scene / "gt_points.ply"))
    return r


def cpu_seconds() -> float:
    """User + system CPU time of this process, all threads (steadier than wall time on a shared machine)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def gt_distances(model: Path, gt_ply: Path) -> dict:
    """Median and 90th percentile distance of the model's points to the nearest ground-truth point."""
    from scipy.spatial import cKDTree

    rec = read_model(model)
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    dist, _ = cKDTree(read_ply(gt_ply)["xyz"]).query(xyz)
    return {"gt_median_dist": round(float(np.median(dist)), 3),
            "gt_p90_dist": round(float(np.quantile(dist, 0.9)), 3)}


def bench(scene: Path, out: Path, base: SfMConfig, modes: list[str], repeats: int) -> dict:
    """Each mode ``repeats`` times (interleaved, so machine load hits all alike); medians per mode."""
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    for _ in range(repeats):
        for m in modes:
            selection, matching = MODES[m]
            conf = replace(base, known_pair_selection=selection, known_matching=matching)
            runs[m].append(run_once(scene, out / m.replace("+", "_"), conf))
            print(m, json.dumps(runs[m][-1]), flush=True)
    return {m: {**r[-1], "seconds": statistics.median(x["seconds"] for x in r),
                "cpu_seconds": statistics.median(x["cpu_seconds"] for x in r),
                "matching_seconds": statistics.median(x["matching_seconds"] for x in r),
                "all_seconds": [x["seconds"] for x in r],
                "all_matching_seconds": [x["matching_seconds"] for x in r]}
            for m, r in runs.items()}


def main() -> None:
    args = parse_args()
    setup_logging(args.verbose)
    modes = args.modes.split(",")
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        raise SystemExit(f"unknown mode(s) {', '.join(unknown)} (choose from {', '.join(MODES)})")
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_known_"))
    result = bench(args.scene, out, config(args), modes, args.repeats)
    write_json_atomic(out / "bench_known_matching.json",
                      {"scene": args.scene.name, "max_image_size": args.max_image_size,
                       "threads": args.threads, "repeats": args.repeats, "overrides": args.set,
                       "modes": result})
    print(f"{args.scene.name}, max_image_size {args.max_image_size}, {args.threads} threads, "
          f"median of {args.repeats}:")
    for m, r in result.items():
        acc = (f", GT distance median {r['gt_median_dist']} / p90 {r['gt_p90_dist']}"
               if "gt_median_dist" in r else "")
        print(f"  {m:20s} {r['seconds']:7.1f} s (matching {r['matching_seconds']:6.1f} s; "
              f"CPU {r['cpu_seconds']:.0f} s), {r['pairs']} pairs, "
              f"{r['points']} points, reprojection {r['mean_reproj_error']:.3f} px{acc}")


if __name__ == "__main__":
    main()
