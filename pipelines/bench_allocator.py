"""The allocator of ``patchrecon.launch`` against the system's, on one command (default: the depth
stage of a workspace, ``patchrecon depth WS --overwrite``).

Runs the command ``--runs`` times with each allocator, alternating the two (so a shared machine's load
hits both alike), each in a fresh process: ``PATCHRECON_MALLOC=system`` (glibc as the environment has
it) and the default (transparent huge pages asked for). Prints per run and as medians: wall seconds,
user and system CPU seconds, minor page faults and peak RSS of the process (``os.wait4``), and the
ratios tuned / system. Not a test: the figures depend on the machine and its load.

    .venv/bin/python pipelines/bench_allocator.py /tmp/temple --runs 3
    .venv/bin/python pipelines/bench_allocator.py /tmp/temple --runs 3 -- fuse /tmp/temple --overwrite
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from patchrecon import launch  # noqa: E402

FIELDS = ("wall_s", "user_s", "sys_s", "minor_faults", "peak_rss_mb")


def one_run(args: list[str], allocator: str) -> dict:
    """``python -m patchrecon ARGS`` in a fresh process → its wall time and resource usage."""
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", launch.OFF)}
    if allocator == "system":
        env[launch.OFF] = "system"
    with tempfile.TemporaryFile() as log:  # (a pipe could fill up before the process ends)
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "patchrecon", *args], cwd=ROOT, env=env,
                                stdout=log, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        if os.waitstatus_to_exitcode(status) != 0:
            log.seek(0)
            raise SystemExit(f"{' '.join(args)} failed ({allocator}):\n"
                             f"{log.read().decode(errors='replace')[-2000:]}")
    return {"wall_s": wall, "user_s": usage.ru_utime, "sys_s": usage.ru_stime,
            "minor_faults": usage.ru_minflt, "peak_rss_mb": usage.ru_maxrss / 1024}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("command", nargs="*", help="after --: the patchrecon arguments (default: depth WS "
                    "--overwrite)")
    a = ap.parse_args(argv)
    args = a.command or ["depth", str(a.workspace), "--overwrite"]
    if not launch.applies():
        print("# the tuned allocator changes nothing on this machine (not glibc, or THP not 'madvise')")
    print(f"# patchrecon {' '.join(args)}; load average {os.getloadavg()[0]:.1f}")
    runs: dict[str, list[dict]] = {"system": [], "tuned": []}
    for i in range(a.runs):
        for name in runs:
            r = one_run(args, name)
            runs[name].append(r)
            print(f"# run {i} {name}: " + ", ".join(f"{k} {r[k]:.1f}" for k in FIELDS), flush=True)
    med = {name: {k: statistics.median(r[k] for r in rs) for k in FIELDS} for name, rs in runs.items()}
    for name, m in med.items():
        print(json.dumps({"allocator": name, "runs": a.runs, **{k: round(v, 2) for k, v in m.items()}}))
    print(json.dumps({"ratio_tuned_to_system": {k: round(med["tuned"][k] / med["system"][k], 3)
                                                for k in FIELDS if med["system"][k]}}))
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
