"""Executor benchmark: 2 Ray workers vs the local executor on the same cores; depth + fusion of 100 /
200 / 400 synthetic views, wall time and peak memory.

    .venv/bin/python pipelines/bench_executor.py                              # both parts
    .venv/bin/python pipelines/bench_executor.py --part overhead --views 24
    .venv/bin/python pipelines/bench_executor.py --part scale --sizes 100 200 400 --width 128 --height 96

*overhead*: the same workspace (synthetic 'rich', shipped network, bf16 where supported), `depth`
then `fuse`, with the local executor (one process; torch's threads on every core, and one thread)
and on a private Ray instance with ``--workers`` workers (one CPU and one torch thread each),
alternated ``--repeats`` times. The Ray instance's start is timed apart; the ratio is the median
(depth + fuse) on Ray over the local one's.

*scale*: for each size a fresh scene and a fresh child process (so ru_maxrss is that run's own peak):
`depth` and `fuse` with the local executor and the default co-visibility clusters
(``fusion.cluster_views``); then `fuse` alone in two more children (no torch in memory), with the
default clusters and as one cluster, to show what the clusters bound. Scenes are rendered in a
separate child first (their memory is not counted). Figures are printed as a table and JSON lines.
On a machine shared with other work, times are upper bounds.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.config import FusionConfig  # noqa: E402
from patchrecon.utils import peak_rss_mb  # noqa: E402


def make_scene(root: Path, views: int, width: int, height: int, seed: int = 1) -> Path:
    """Render a 'rich' synthetic scene into ``root`` as a workspace (scene.json with sources)."""
    from patchrecon.depth import fill_sources
    from patchrecon.scene import Scene
    from patchrecon.synthetic import generate

    generate("rich", root, seed=seed, num_views=views, width=width, height=height, sparse_points=500)
    scene = Scene.from_json(root / "scene.json")
    fill_sources(scene, 10)
    scene.to_json(root / "scene.json")
    return root


def run_stages(ws: Path, executor=None) -> dict:
    """`depth` then `fuse` on ``ws`` (executor: config or open executor) → seconds and counts."""
    from patchrecon import depth, fusion
    from patchrecon.config import PipelineConfig
    from patchrecon.workspace import Workspace

    conf = PipelineConfig()
    t0 = time.perf_counter()
    depth.main(conf.depth, conf.model, ws, executor=executor)
    t1 = time.perf_counter()
    fusion.main(conf.fusion, ws, executor=executor)
    t2 = time.perf_counter()
    fuse = Workspace(ws).read_summary()["fuse"]
    return {"depth_s": round(t1 - t0, 2), "fuse_s": round(t2 - t1, 2), "points": fuse["points"],
            "clusters": fuse["clusters"], "views": fuse["views_fused"]}


def fuse_only(ws: Path, cluster_views: int) -> dict:
    """`fuse` alone (no torch loaded) with ``cluster_views`` (0: the whole scene at once)."""
    from patchrecon import fusion
    from patchrecon.config import FusionConfig
    from patchrecon.workspace import Workspace

    t0 = time.perf_counter()
    fusion.main(FusionConfig(cluster_views=cluster_views), ws, overwrite=True)
    fuse = Workspace(ws).read_summary()["fuse"]
    return {"fuse_s": round(time.perf_counter() - t0, 2), "points": fuse["points"],
            "clusters": fuse["clusters"], "peak_rss_mb": round(peak_rss_mb(), 1)}


def child(args: argparse.Namespace) -> dict:
    """One measurement in this (child) process."""
    ws = Path(args.ws)
    if args.child == "generate":
        make_scene(ws, args.views, args.width, args.height)
        return {}
    if args.child == "fuse":
        return fuse_only(ws, args.cluster_views)
    if args.child == "local":
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        return {**run_stages(ws), "peak_rss_mb": round(peak_rss_mb(), 1)}
    from patchrecon.config import ExecutorConfig
    from patchrecon.executor import open_executor

    with open_executor(ExecutorConfig(name="ray", num_workers=args.workers)) as ex:
        t0 = time.perf_counter()
        ex.workers()  # starts the private instance
        start = time.perf_counter() - t0
        res = run_stages(ws, ex)
    return {**res, "ray_start_s": round(start, 2), "driver_peak_rss_mb": round(peak_rss_mb(), 1)}


def spawn(mode: str, ws: Path, args: argparse.Namespace, views: int = 0, threads: int = 0,
          cluster_views: int = 0) -> dict:
    cmd = [sys.executable, __file__, "--child", mode, "--ws", str(ws), "--views", str(views or args.views),
           "--width", str(args.width), "--height", str(args.height), "--workers", str(args.workers),
           "--threads", str(threads), "--cluster-views", str(cluster_views)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def overhead(args: argparse.Namespace, tmp: Path) -> dict:
    """Local (torch's threads; and one thread) and Ray, alternated ``--repeats`` times on copies of
    one scene; the ratio of the medians of depth + fuse."""
    scene = tmp / "overhead"
    spawn("generate", scene, args)
    runs: dict[str, list[dict]] = {"local": [], "local_1thread": [], "ray": []}
    for r in range(args.repeats):
        for name in runs:
            ws = tmp / f"{name}{r}"
            shutil.copytree(scene, ws)
            mode, threads = ("local", 1 if name == "local_1thread" else 0) if name != "ray" else ("ray", 0)
            runs[name].append(spawn(mode, ws, args, threads=threads))
            print(json.dumps({"part": "overhead", "run": name, **runs[name][-1]}), flush=True)
            shutil.rmtree(ws, ignore_errors=True)
    med = {k: float(np.median([x["depth_s"] + x["fuse_s"] for x in v])) for k, v in runs.items()}
    res = {"part": "overhead", "views": args.views, "size": f"{args.width}x{args.height}",
           "median_s": med, "ratio": round(med["ray"] / med["local"], 3),
           "ratio_vs_1thread": round(med["ray"] / med["local_1thread"], 3),
           "ray_start_s": [x["ray_start_s"] for x in runs["ray"]],
           "points": {k: v[0]["points"] for k, v in runs.items()}}
    print(json.dumps(res), flush=True)
    print(f"{args.views} views {args.width}x{args.height}, median of {args.repeats}: depth + fuse local "
          f"{med['local']:.1f} s (torch threads: all cores), local 1 thread {med['local_1thread']:.1f} s, "
          f"Ray {args.workers} workers {med['ray']:.1f} s (+ {res['ray_start_s']} s to start Ray) → "
          f"ratio Ray / local {res['ratio']}, Ray / local-1-thread {res['ratio_vs_1thread']}", flush=True)
    return res


def scale(args: argparse.Namespace, tmp: Path) -> list[dict]:
    rows = []
    for n in args.sizes:
        ws = tmp / f"scale{n}"
        spawn("generate", ws, args, views=n)
        row = {"part": "scale", "views": n, **spawn("local", ws, args, views=n)}
        default = FusionConfig().cluster_views
        row["fuse_only"] = {f"cluster_views={k}": spawn("fuse", ws, args, views=n, cluster_views=k)
                            for k in (default, 0)}
        print(json.dumps(row), flush=True)
        rows.append(row)
        shutil.rmtree(ws, ignore_errors=True)
    default = f"cluster_views={FusionConfig().cluster_views}"
    print(f"\n{'views':>6} {'depth s':>8} {'fuse s':>7} {'s/view':>7} {'peak MiB':>9} {'points':>8} clusters"
          f"  | fuse alone: peak MiB {default} / one cluster")
    for r in rows:
        per = (r["depth_s"] + r["fuse_s"]) / r["views"]
        alone = r["fuse_only"]
        print(f"{r['views']:>6} {r['depth_s']:>8} {r['fuse_s']:>7} {per:>7.3f} {r['peak_rss_mb']:>9} "
              f"{r['points']:>8} {r['clusters']:>8}  | {alone[default]['peak_rss_mb']:>8} / "
              f"{alone['cluster_views=0']['peak_rss_mb']}")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("overhead", "scale", "both"), default="both")
    ap.add_argument("--views", type=int, default=24, help="views of the overhead scene")
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 200, 400], help="scaling scenes' views")
    ap.add_argument("--repeats", type=int, default=2, help="overhead: alternated runs of each executor")
    ap.add_argument("--threads", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--cluster-views", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--workers", type=int, default=2, help="Ray workers")
    ap.add_argument("--child", default="", help=argparse.SUPPRESS)
    ap.add_argument("--ws", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    with tempfile.TemporaryDirectory(prefix="bench_executor-") as tmp:
        if args.part in ("overhead", "both"):
            overhead(args, Path(tmp))
        if args.part in ("scale", "both"):
            scale(args, Path(tmp))


if __name__ == "__main__":
    main()
