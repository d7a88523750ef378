"""The process's memory allocator, set before Python starts: the ``patchrecon`` command's entry point.

A depth pass or a training step allocates and frees tensors of tens to hundreds of MB, layer after
layer (cost volumes, 3D activations, oneDNN's scratch buffers). glibc serves every block above
32 MiB with a fresh ``mmap`` and returns it on ``free``, so each new block costs one page fault per
4 KiB page that the kernel zeroes: system time, not work.

Two remedies, the first that applies:

1. **tcmalloc** (gperftools' ``libtcmalloc_minimal.so.4``, Debian's ``libtcmalloc-minimal4``, which
   ``make setup`` installs where it can), preloaded (``LD_PRELOAD``): it keeps freed pages for the
   next blocks instead of unmapping them and hands them back to the system gradually. On templeSR's
   depth stage (13 views, network + planes pass; 2-core AMD EPYC, fp32; ``pipelines/bench_allocator.py``,
   alternated runs): system time 22.5 → 3.1 s, wall 66.1 → 51.7 s (medians of 3), peak RSS
   2118 → 1874 MB; the same maps (the allocator does not change arithmetic). What it keeps it keeps
   for blocks of the same sizes: Sceaux's run (one each) 469 → 320 s but a peak of 6.0 → 7.6 GB, with
   the free pages handed back between passes (``utils.release_free_memory``; 8.6 GB without).
2. else glibc with transparent huge pages asked for (its tunable ``glibc.malloc.hugetlb=1``:
   ``madvise(MADV_HUGEPAGE)`` on what malloc maps, honoured in THP mode 'madvise', this machine's), so a
   fault maps 2 MiB: the same stage 72.6 → 55.2 s, 14.0M → 0.53M minor faults, system time 39.3 →
   15.3 s (an earlier, faster hour). Turning ``mmap`` off instead (``M_MMAP_MAX`` 0, one run) was as
   fast but doubled Sceaux's peak (6.2 → 11.3 GB): freed blocks fragment the heap.

The loader reads ``LD_PRELOAD`` and glibc its tunables when a process starts, so ``ensure_allocator``
re-executes the process once (same PID, same arguments) with the environment of ``tuned_environment``;
the processes it starts (Ray workers, subprocesses) inherit it. ``PATCHRECON_MALLOC``: ``glibc`` skips
tcmalloc (remedy 2 alone), ``system`` leaves the environment as it is. Nothing changes either where an
allocator is already preloaded, the glibc tunable is already set, or neither remedy applies (no
tcmalloc, and not glibc or THP not in 'madvise' mode: 'always' maps huge pages without being asked,
'never' refuses them). This module imports only the standard library: it runs before torch is loaded.
"""

from __future__ import annotations

import os
import sys

TUNABLE = "glibc.malloc.hugetlb=1"
"""The glibc tunable (2.35+; older glibc ignores it): transparent huge pages for malloc's memory."""
THP_MODE = "/sys/kernel/mm/transparent_hugepage/enabled"
OFF = "PATCHRECON_MALLOC"
"""Environment variable: ``system`` leaves the allocator as the environment sets it, ``glibc`` uses
glibc's with the tunable (no tcmalloc)."""
TCMALLOC = "libtcmalloc_minimal.so.4"
LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib",
            "/usr/local/lib")
"""Where ``find_tcmalloc`` looks for ``TCMALLOC`` (Debian/Ubuntu multiarch, Fedora, others)."""


def find_tcmalloc(dirs: tuple[str, ...] = LIB_DIRS) -> str | None:
    """The path of the first ``TCMALLOC`` in ``dirs``, or None."""
    for d in dirs:
        path = os.path.join(d, TCMALLOC)
        if os.path.isfile(path):
            return path
    return None


def _preloads_allocator(env: dict[str, str]) -> bool:
    """``LD_PRELOAD`` of ``env`` already names a malloc (tcmalloc, jemalloc, mimalloc…)."""
    return any("malloc" in os.path.basename(p) for p in env.get("LD_PRELOAD", "").replace(":", " ").split())


def tuned_environment(env: dict[str, str], thp_mode: str | None, libc: str,
                      tcmalloc: str | None = None) -> dict[str, str] | None:
    """``env`` with the first remedy that applies (module docstring), or None when nothing is to change.

    ``thp_mode``: the text of ``THP_MODE`` (None when absent); ``libc``: ``os.confstr`` of
    ``CS_GNU_LIBC_VERSION`` ('' when not glibc); ``tcmalloc``: its path (``find_tcmalloc``), None
    when absent.

    Example:
        >>> tc = "/lib/libtcmalloc_minimal.so.4"
        >>> tuned_environment({"LD_PRELOAD": "libfoo.so"}, None, "", tc)["LD_PRELOAD"]
        '/lib/libtcmalloc_minimal.so.4:libfoo.so'
        >>> tuned_environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, "always [madvise] never",
        ...                   "glibc 2.36")["GLIBC_TUNABLES"]
        'glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1'
        >>> tuned_environment({}, "always madvise [never]", "glibc 2.36") is None
        True
    """
    mode = env.get(OFF, "")
    if mode == "system" or _preloads_allocator(env):
        return None
    if tcmalloc and mode != "glibc":
        preload = ":".join(p for p in (tcmalloc, env.get("LD_PRELOAD", "")) if p)
        return {**env, "LD_PRELOAD": preload}
    if not libc.startswith("glibc"):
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


def _tuned(env: dict[str, str]) -> dict[str, str] | None:
    return tuned_environment(env, _thp_mode(), _libc(), find_tcmalloc())


def applies() -> bool:
    """Whether a remedy would change this machine's processes, whatever this process's environment
    already holds."""
    return _tuned({}) is not None


def uses_tcmalloc() -> bool:
    """Whether the remedy this machine gets is tcmalloc (else glibc's tunable, or none)."""
    env = _tuned({})
    return env is not None and "LD_PRELOAD" in env


def environment_line() -> str:
    """The variables ``ensure_allocator`` would set for this process's environment, as ``NAME=value``
    words, or '' when it would change nothing: for a command that starts another process as its own
    (``make test`` runs ``env $(python -m patchrecon.launch) pytest``, whose stages run in pytest's
    process)."""
    env = _tuned(dict(os.environ))
    if env is None:
        return ""
    return " ".join(f"{k}={v}" for k, v in env.items() if os.environ.get(k) != v)


def ensure_allocator() -> None:
    """Re-execute this process with the tuned allocator when it would change something (see the
    module docstring); returns only when the process goes on as it is (also if exec fails)."""
    env = _tuned(dict(os.environ))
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
