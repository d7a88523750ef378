"""The allocators of ``patchrecon.launch`` against the system's, on one command (default: the depth
stage of a workspace, ``patchrecon depth WS --overwrite``).

Runs the command ``--runs`` times with each allocator of ``--allocators``, alternating them (so a shared
machine's load hits all alike), each in a fresh process: ``system`` (``PATCHRECON_MALLOC=system``:
glibc as the environment has it), ``glibc`` (``PATCHRECON_MALLOC=glibc``: glibc with transparent huge
pages asked for) and ``tcmalloc`` (the default where it is installed: preloaded). Prints per run and
as medians: wall seconds, user and system CPU seconds, minor page faults and peak RSS of the process
(``os.wait4``), and the ratios to the first allocator. Not a test: the figures depend on the machine
and its load.

    .venv/bin/python pipelines/bench_allocator.py /tmp/temple --runs 3 --allocators glibc,tcmalloc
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
MODES = {"system": "system", "glibc": "glibc", "tcmalloc": ""}
"""Allocator → the value of ``PATCHRECON_MALLOC`` (tcmalloc: unset, the launcher's default)."""


def one_run(args: list[str], allocator: str) -> dict:
    """``python -m patchrecon ARGS`` in a fresh process → its wall time and resource usage."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("GLIBC_TUNABLES", "LD_PRELOAD", launch.OFF)}
    if MODES[allocator]:
        env[launch.OFF] = MODES[allocator]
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
    ap.add_argument("--allocators", default="system,glibc,tcmalloc",
                    help="comma-separated, of: " + ", ".join(MODES))
    ap.add_argument("command", nargs="*", help="after --: the patchrecon arguments (default: depth WS "
                    "--overwrite)")
    a = ap.parse_args(argv)
    args = a.command or ["depth", str(a.workspace), "--overwrite"]
    names = a.allocators.split(",")
    if unknown := [n for n in names if n not in MODES]:
        raise SystemExit(f"unknown allocator(s) {', '.join(unknown)}: choose among {', '.join(MODES)}")
    if "tcmalloc" in names and not launch.uses_tcmalloc():
        raise SystemExit("tcmalloc is not installed (libtcmalloc-minimal4): leave it out of --allocators")
    print(f"# patchrecon {' '.join(args)}; load average {os.getloadavg()[0]:.1f}")
    runs: dict[str, list[dict]] = {n: [] for n in names}
    for i in range(a.runs):
        for name in runs:
            r = one_run(args, name)
            runs[name].append(r)
            print(f"# run {i} {name}: " + ", ".join(f"{k} {r[k]:.1f}" for k in FIELDS), flush=True)
    med = {name: {k: statistics.median(r[k] for r in rs) for k in FIELDS} for name, rs in runs.items()}
    for name, m in med.items():
        print(json.dumps({"allocator": name, "runs": a.runs, **{k: round(v, 2) for k, v in m.items()}}))
    base = names[0]
    for name in names[1:]:
        print(json.dumps({f"ratio_{name}_to_{base}": {k: round(med[name][k] / med[base][k], 3)
                                                     for k in FIELDS if med[base][k]}}))
    print(f"# load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
