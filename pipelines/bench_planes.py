"""The depth stage's last pass (planes, sky, refinement: ``patchrecon.planes.main``) against another
revision on the same workspace and machine.

Runs the pass ``--runs`` times in this checkout and (``--against REV``) in a git worktree of REV, each
in a fresh process on its own copy of the workspace (the pass starts again from the network's maps
kept in ``depth/network/``), alternating the two so a shared machine's load hits both alike. Prints
per run and as medians: wall seconds, CPU seconds, peak RSS; then how far this checkout's finished
depth maps are from REV's (share of pixels that differ, the largest relative difference, the share of
pixels within 1e-5). Both use this checkout's virtual environment and allocator. Not a test: the
figures depend on the machine and its load.

    .venv/bin/python pipelines/bench_planes.py /tmp/temple --runs 3 --against c28f28b --out /tmp/bench_planes
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "pipelines"))

from bench_demo import worktree  # noqa: E402

from patchrecon import launch  # noqa: E402
from patchrecon.io.pfm import read_pfm  # noqa: E402

PASS = ("import sys\nfrom patchrecon.config import PipelineConfig\nfrom patchrecon import planes\n"
        "import patchrecon; print('PATCHRECON', patchrecon.__file__)\n"
        "c = PipelineConfig()\n"
        "planes.main(c.depth.planes, sys.argv[1], c.fusion, overwrite=True, refine=c.depth.refine)\n")


def one_run(tree: Path, workspace: Path, copy: Path) -> dict:
    """The pass from ``tree``'s patchrecon on a fresh copy of ``workspace`` at ``copy`` → its figures."""
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(workspace, copy)
    env = {**os.environ, "PYTHONPATH": str(tree)}
    if launch.applies():
        env["GLIBC_TUNABLES"] = launch.TUNABLE  # as the `patchrecon` command runs it
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", PASS, str(copy)], cwd=tree, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"the pass failed in {tree}:\n{out[-2000:]}")
    ran = [x.split()[1] for x in out.splitlines() if x.startswith("PATCHRECON")]
    if not ran or not ran[0].startswith(str(tree)):
        raise SystemExit(f"the pass in {tree} ran another patchrecon: {ran}")
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_rss_mb": usage.ru_maxrss / 1024}


def compared(a: Path, b: Path) -> dict:
    """The finished depth maps of workspace copies ``a`` and ``b``: how far apart."""
    differ = total = close = 0
    worst = 0.0
    for path in sorted((a / "depth").glob("*.depth.pfm")):
        x, y = read_pfm(path), read_pfm(b / "depth" / path.name)
        rel = np.abs(x - y) / np.maximum(np.abs(y), 1e-12)
        differ, total = differ + int((x != y).sum()), total + x.size
        close += int((rel <= 1e-5).sum())
        worst = max(worst, float(rel.max()))
    total = max(total, 1)
    return {"pixels": total, "differ_share": differ / total, "within_1e-5_share": close / total,
            "max_relative": worst}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path, help="a workspace after `patchrecon depth` (with depth/network/)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--against", help="a git revision to compare with")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_planes"))
    args = ap.parse_args(argv)
    if not (args.workspace / "depth" / "network").is_dir():
        raise SystemExit(f"{args.workspace}: no depth/network/ (run `patchrecon depth` on it first)")
    args.out.mkdir(parents=True, exist_ok=True)
    trees = {"this": ROOT}
    if args.against:
        trees[args.against] = worktree(args.against, args.out)
    print(f"# load average {os.getloadavg()[0]:.1f}")
    figures = {name: [] for name in trees}
    for r in range(args.runs):
        for name, tree in trees.items():
            figures[name].append(one_run(tree, args.workspace, args.out / f"ws-{name}"))
            print(f"# run {r} {name}: " + ", ".join(f"{k} {v:.1f}" for k, v in figures[name][-1].items()),
                  flush=True)
    medians = {name: {k: round(statistics.median(f[k] for f in runs), 2) for k in runs[0]}
               for name, runs in figures.items()}
    for name, m in medians.items():
        print(json.dumps({"tree": name, "runs": args.runs, **m}))
    if args.against:
        base = medians[args.against]
        ratio = {k: round(medians["this"][k] / base[k], 3) for k in base}
        print(json.dumps({"ratio_this_to_" + args.against: ratio,
                          "maps": compared(args.out / "ws-this", args.out / f"ws-{args.against}")}))
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
