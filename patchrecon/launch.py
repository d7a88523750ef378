"""The process's memory allocator, set before Python starts: the ``patchrecon`` command's entry point.

A depth pass or a training step allocates and frees tensors of tens to hundreds of MB, layer after
layer (cost volumes, 3D activations, oneDNN's scratch buffers). glibc serves every block above
32 MiB with a fresh ``mmap`` and returns it on ``free``, so each new block costs one page fault per
4 KiB page that the kernel zeroes. With transparent huge pages asked for (glibc's tunable
``glibc.malloc.hugetlb=1``: ``madvise(MADV_HUGEPAGE)`` on what malloc maps, honoured in THP mode
'madvise', this machine's) a fault maps 2 MiB. ``pipelines/bench_allocator.py`` on templeSR's depth
stage (13 views, network + planes pass; 2-core AMD EPYC, fp32; medians of 3 alternated runs):
14.0M → 0.53M minor faults, 39.3 → 15.3 s of system time, wall 72.6 → 55.2 s, peak RSS 2135 →
2112 MB; the same maps. Turning ``mmap`` off instead (``M_MMAP_MAX`` 0, one run) was as fast but
doubled Sceaux's peak (6.2 → 11.3 GB): freed blocks fragment the heap.

glibc reads its tunables when a process starts, so ``ensure_allocator`` re-executes the process
once (same PID, same arguments) with the tunable added to ``GLIBC_TUNABLES``; the processes it
starts (Ray workers, subprocesses) inherit it. Nothing changes where it cannot help: not glibc,
transparent huge pages not in 'madvise' mode ('always' maps them without being asked, 'never'
refuses them), the tunable already set, or ``PATCHRECON_MALLOC=system`` (the environment as it is).
This module imports only the standard library: it runs before torch is loaded.
"""

from __future__ import annotations

import os
import sys

TUNABLE = "glibc.malloc.hugetlb=1"
"""The glibc tunable (2.35+; older glibc ignores it): transparent huge pages for malloc's memory."""
THP_MODE = "/sys/kernel/mm/transparent_hugepage/enabled"
OFF = "PATCHRECON_MALLOC"
"""Environment variable: ``system`` leaves the allocator as the environment sets it."""


def tuned_environment(env: dict[str, str], thp_mode: str | None, libc: str) -> dict[str, str] | None:
    """``env`` with ``TUNABLE`` added to ``GLIBC_TUNABLES``, or None when nothing is to change.

    ``thp_mode``: the text of ``THP_MODE`` (None when absent); ``libc``: ``os.confstr`` of
    ``CS_GNU_LIBC_VERSION`` ('' when not glibc).

    Example:
        >>> tuned_environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, "always [madvise] never",
        ...                   "glibc 2.36")["GLIBC_TUNABLES"]
        'glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1'
        >>> tuned_environment({}, "always madvise [never]", "glibc 2.36") is None
        True
    """
    if env.get(OFF) == "system" or not libc.startswith("glibc"):
        return None
    if thp_mode is None or "[madvise]" not in thp_mode:  # 'always': huge pages already; 'never': none
        return None
    current = env.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in current:
        return None
    return {**env, "GLIBC_TUNABLES": f"{current}:{TUNABLE}" if current else TUNABLE}


def _thp_mode() -> str | None:
    try:
        with open(THP_MODE) as f:
            return f.read()
    except OSError:
        return None


def _libc() -> str:
    try:
        return os.confstr("CS_GNU_LIBC_VERSION") or ""
    except (AttributeError, ValueError, OSError):
        return ""


def applies() -> bool:
    """Whether the tuned allocator would change this machine's processes (glibc, THP 'madvise'),
    whatever this process's environment already holds."""
    return tuned_environment({}, _thp_mode(), _libc()) is not None


def environment_line() -> str:
    """``GLIBC_TUNABLES=…`` as ``ensure_allocator`` would set it for this process's environment, or ''
    when it would change nothing: for a command that starts another process as its own (``make
    test`` runs ``env $(python -m patchrecon.launch) pytest``, whose stages run in pytest's process)."""
    env = tuned_environment(dict(os.environ), _thp_mode(), _libc())
    return f"GLIBC_TUNABLES={env['GLIBC_TUNABLES']}" if env is not None else ""


def ensure_allocator() -> None:
    """Re-execute this process with the tuned allocator when it would change something (see the
    module docstring); returns only when the process goes on as it is (also if exec fails)."""
    env = tuned_environment(dict(os.environ), _thp_mode(), _libc())
    argv = getattr(sys, "orig_argv", None)
    if env is None or not argv or sys.argv[:1] in ([""], ["-"]):  # interactive, or a script on stdin
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *argv[1:]], env)
    except OSError:
        return


def main() -> int:
    """The ``patchrecon`` command: the allocator, then ``patchrecon.cli.main``."""
    ensure_allocator()
    from .cli import main as cli_main

    return cli_main()


if __name__ == "__main__":
    print(environment_line())
