"""Benchmark the SfM front end on a scene with GT cameras (default: Strecha fountain-P11).

Prints wall time, peak RSS, registered images and the pose errors after a Sim(3) fit of the centres::

    .venv/bin/python pipelines/bench_sfm.py                      # fountain, default config, 2 threads
    .venv/bin/python pipelines/bench_sfm.py --max-image-size 2000 --out /tmp/bench_sfm

Not a test: it takes about a minute or two on two cores. The numbers also go to ``OUT/bench_sfm.json``.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

from patchrecon import sfm
from patchrecon.config import SfMConfig
from patchrecon.evaluation.poses import evaluate_poses
from patchrecon.io.colmap import poses_by_name, read_model
from patchrecon.log import setup_logging
from patchrecon.utils import peak_rss_mb
from patchrecon.workspace import Workspace, write_json_atomic

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", type=Path, default=DATA / "strecha_fountain_p11",
                   help="folder with images/ and gt_colmap/")
    p.add_argument("--out", type=Path, default=None, help="workspace (default: a temporary folder)")
    p.add_argument("--max-image-size", type=int, default=None)
    p.add_argument("--mapper", default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--verbose", action="store_true")
    return p.parse_args()


def bench(scene: Path, out: Path, conf: SfMConfig) -> dict:
    """Run SfM from scratch on ``scene/images`` into ``out``; timings, memory and pose errors."""
    t0, cpu0 = time.perf_counter(), cpu_seconds()
    sfm.main(conf, scene / "images", out, overwrite=True)
    seconds, cpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    ws = Workspace(out)
    gt = poses_by_name(read_model(scene / "gt_colmap"))
    poses = evaluate_poses(poses_by_name(read_model(ws.sparse)), gt)
    poses.pop("per_image")
    return {"scene": scene.name, "seconds": round(seconds, 1), "cpu_seconds": round(cpu, 1),
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "max_image_size": conf.max_image_size, "threads": conf.num_threads, "mapper": conf.mapper,
            "sfm": ws.read_summary()["sfm"], "poses": poses}


def cpu_seconds() -> float:
    """User + system CPU time of this process (all threads): on a shared machine, cpu / threads is
    the wall time the run would take on that many idle cores (a lower bound)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def main() -> None:
    args = parse_args()
    setup_logging(args.verbose)
    conf = SfMConfig(num_threads=args.threads)
    if args.max_image_size is not None:
        conf.max_image_size = args.max_image_size
    if args.mapper is not None:
        conf.mapper = args.mapper
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_sfm_"))
    r = bench(args.scene, out, conf)
    write_json_atomic(out / "bench_sfm.json", r)
    p = r["poses"]
    print(f"{r['scene']}: registered {p['registered']}/{p['num_gt']}, "
          f"median centre error {p['median_center_error_pct']:.4f} % of extent "
          f"({1000 * p['median_center_error']:.1f} mm of {p['extent']:.2f} m), "
          f"median rotation error {p['median_rotation_error_deg']:.3f} deg, "
          f"{r['sfm']['points']} points, {r['seconds']} s wall, {r['cpu_seconds']} s CPU, "
          f"peak RSS {r['peak_rss_mb']} MiB "
          f"(max_image_size {r['max_image_size']}, {r['threads']} threads)")
    print(json.dumps(r["sfm"]["steps"]))


if __name__ == "__main__":
    main()
