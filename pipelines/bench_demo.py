"""The demo's wall time, stage by stage, against another revision on the same machine.

`make demo` runs ``patchrecon demo`` on its built-in scene. This script runs that command ``--runs``
times in this checkout and (``--against REV``) in a git worktree of REV, alternating the two so a
noisy shared machine slows both alike, and prints per run and as medians: the wall time of the
whole command, the seconds of each stage (from the run's summary.json), the peak RSS and the
demo's metrics (depth within 1 %, weakly textured within 1 %, F@2 mm). Both use this checkout's
virtual environment. Not a test: the figures depend on the machine and its load.

    .venv/bin/python pipelines/bench_demo.py --runs 3 --against 5302737 --out /tmp/bench_demo
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("sfm", "selfsupervise", "depth", "planes", "fuse")


def worktree(rev: str, out: Path) -> Path:
    """A detached git worktree of ``rev`` under ``out`` (made once, reused)."""
    path = out / f"tree-{rev}"
    if not path.exists():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev], check=True,
                       capture_output=True)
    return path


def one_run(tree: Path, out: Path) -> dict:
    """``patchrecon demo`` from ``tree`` into ``out`` (removed first) → wall seconds, stages, metrics."""
    subprocess.run(["rm", "-rf", str(out)], check=True)
    code = ("import resource, sys, runpy; sys.argv = ['patchrecon', 'demo', sys.argv[1]]\n"
            "import patchrecon; print('PATCHRECON', patchrecon.__file__)\n"
            "try:\n    runpy.run_module('patchrecon', run_name='__main__')\n"
            "finally:\n    print('PEAK_RSS_MB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")
    t0 = time.perf_counter()
    env = {**os.environ, "PYTHONPATH": str(tree)}  # this tree's patchrecon before the installed one
    done = subprocess.run([sys.executable, "-c", code, str(out)], cwd=tree, capture_output=True, text=True,
                          env=env)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"demo failed in {tree}:\n{done.stderr[-2000:]}")
    rss = [float(x.split()[1]) for x in done.stdout.splitlines() if x.startswith("PEAK_RSS_MB")]
    ran = [x.split()[1] for x in done.stdout.splitlines() if x.startswith("PATCHRECON")]
    if not ran or not ran[0].startswith(str(tree)):
        raise SystemExit(f"the demo in {tree} ran another patchrecon: {ran}")
    summary = json.loads((out / "recon" / "summary.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    return {"wall_s": wall, "peak_rss_mb": rss[0] if rss else None,
            **{f"{s}_s": summary.get(s, {}).get("seconds") for s in STAGES},
            "within1": metrics["depth"]["within"]["1"], "weak_within1": metrics["depth_weak"]["within"]["1"],
            "f2": metrics["cloud"]["fscore"]["2"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--against", default="", help="a git revision to compare with (alternated)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_demo"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    trees = {"this": ROOT}
    if args.against:
        trees[args.against] = worktree(args.against, args.out)
    rows: dict[str, list[dict]] = {k: [] for k in trees}
    for r in range(args.runs):
        for name, tree in trees.items():
            row = one_run(tree, args.out / f"demo-{name}")
            rows[name].append(row)
            print(f"run {r + 1} {name}: " + ", ".join(f"{k} {_fmt(v)}" for k, v in row.items()), flush=True)
    for name, got in rows.items():
        med = {k: statistics.median(x[k] for x in got) for k in got[0] if all(x[k] is not None for x in got)}
        print(f"median of {len(got)} {name}: " + ", ".join(f"{k} {_fmt(v)}" for k, v in med.items()))
    (args.out / "bench_demo.json").write_text(json.dumps(rows, indent=1))


def _fmt(v) -> str:
    return "–" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)


if __name__ == "__main__":
    main()
