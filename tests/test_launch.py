"""The allocator set before Python starts (patchrecon.launch): when it re-executes, that it does so
once, with tcmalloc preloaded where it is installed (else glibc's huge-page tunable), and that the
tuned process maps its large tensors with far fewer page faults."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from patchrecon import launch

MADVISE = "always [madvise] never"
TC = "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4"
CLEAN = ("GLIBC_TUNABLES", "LD_PRELOAD", launch.OFF)
"""Variables a test's child starts without (pytest itself may run tuned: ``make test``)."""


def test_the_tunable_is_added_once_and_only_where_it_can_help():
    env = {"PATH": "/bin"}
    out = launch.tuned_environment(env, MADVISE, "glibc 2.36")
    assert out == {"PATH": "/bin", "GLIBC_TUNABLES": launch.TUNABLE}
    assert launch.tuned_environment(out, MADVISE, "glibc 2.36") is None  # no second exec
    kept = launch.tuned_environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, MADVISE, "glibc 2.36")
    assert kept["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:" + launch.TUNABLE
    user_set = {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}
    assert launch.tuned_environment(user_set, MADVISE, "glibc 2.36") is None
    assert launch.tuned_environment({launch.OFF: "system"}, MADVISE, "glibc 2.36") is None
    assert launch.tuned_environment(env, "[always] madvise never", "glibc 2.36") is None
    assert launch.tuned_environment(env, "always madvise [never]", "glibc 2.36") is None
    assert launch.tuned_environment(env, None, "glibc 2.36") is None
    assert launch.tuned_environment(env, MADVISE, "") is None  # musl, macOS


def test_tcmalloc_is_preloaded_first_once_and_not_over_another_allocator():
    env = {"PATH": "/bin"}
    out = launch.tuned_environment(env, MADVISE, "glibc 2.36", TC)
    assert out == {"PATH": "/bin", "LD_PRELOAD": TC}  # no glibc tunable beside it
    assert launch.tuned_environment(out, MADVISE, "glibc 2.36", TC) is None  # no second exec
    other = launch.tuned_environment({"LD_PRELOAD": "/opt/libfoo.so"}, None, "", TC)
    assert other["LD_PRELOAD"] == f"{TC}:/opt/libfoo.so"  # also without glibc / huge pages
    assert launch.tuned_environment({"LD_PRELOAD": "/x/libjemalloc.so.2"}, MADVISE, "glibc 2.36", TC) is None
    assert launch.tuned_environment({launch.OFF: "system"}, MADVISE, "glibc 2.36", TC) is None
    glibc = launch.tuned_environment({launch.OFF: "glibc"}, MADVISE, "glibc 2.36", TC)
    assert glibc["GLIBC_TUNABLES"] == launch.TUNABLE and "LD_PRELOAD" not in glibc


def test_find_tcmalloc_takes_the_first_directory_holding_it(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    assert launch.find_tcmalloc((str(a), str(b))) is None
    (b / launch.TCMALLOC).write_bytes(b"")
    assert launch.find_tcmalloc((str(a), str(b))) == str(b / launch.TCMALLOC)


CHILD = """
import os, resource, sys
from patchrecon import launch
launch.ensure_allocator()
print("TUNABLES", os.environ.get("GLIBC_TUNABLES"), os.environ.get("LD_PRELOAD"), flush=True)
import torch
x = torch.ones(8)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(int(sys.argv[1])):
    x = torch.ones(48 << 20, dtype=torch.uint8)  # 48 MiB: above glibc's mmap threshold
    del x
print("FAULTS", resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _child(extra_env: dict[str, str], blocks: int = 20) -> tuple[list[str], int]:
    env = {k: v for k, v in os.environ.items() if k not in CLEAN}
    out = subprocess.run([sys.executable, "-c", CHILD, str(blocks)], env={**env, **extra_env},
                         capture_output=True, text=True, timeout=120, check=True).stdout.splitlines()
    tunables = [line for line in out if line.startswith("TUNABLES")]
    return tunables, int(next(line for line in out if line.startswith("FAULTS")).split()[1])


@pytest.mark.skipif(not launch.applies(), reason="needs glibc and transparent huge pages in 'madvise' mode")
def test_the_process_reexecutes_once_and_its_large_blocks_fault_far_less():
    tunables, tuned = _child({})
    tc = launch.find_tcmalloc()
    expected = f"TUNABLES None {tc}" if launch.uses_tcmalloc() else f"TUNABLES {launch.TUNABLE} None"
    assert tunables == [expected]  # printed once: one exec, then no loop
    plain_tunables, plain = _child({launch.OFF: "system"})
    assert plain_tunables == ["TUNABLES None None"]
    # 20 blocks of 48 MiB: 4 KiB pages fault ~12k times a block, 2 MiB pages ~24 times, and tcmalloc
    # maps the first block's pages once and reuses them
    assert plain > 20 * 10_000, plain
    assert tuned < plain / 5, (tuned, plain)


@pytest.mark.skipif(not launch.uses_tcmalloc(), reason="needs tcmalloc (libtcmalloc-minimal4)")
def test_glibc_mode_takes_the_tunable_instead_of_tcmalloc():
    if "[madvise]" not in (launch._thp_mode() or ""):
        pytest.skip("needs transparent huge pages in 'madvise' mode")
    tunables, tuned = _child({launch.OFF: "glibc"})
    assert tunables == [f"TUNABLES {launch.TUNABLE} None"]
    assert tuned < 20 * 10_000, tuned


@pytest.mark.skipif(not launch.applies(), reason="needs glibc and transparent huge pages in 'madvise' mode")
def test_a_script_read_from_stdin_is_not_reexecuted():
    # a re-exec would find stdin already read (and print nothing): the process goes on untuned instead
    env = {k: v for k, v in os.environ.items() if k not in CLEAN}
    code = ("from patchrecon import launch; import os; launch.ensure_allocator(); "
            "print(os.environ.get('GLIBC_TUNABLES'), os.environ.get('LD_PRELOAD'))")
    out = subprocess.run([sys.executable, "-"], input=code, env=env, capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert out == ["None", "None"]


def test_the_line_for_make_test_follows_the_same_rule(monkeypatch):
    """``make test`` sets pytest's environment from ``python -m patchrecon.launch``: tcmalloc's
    variables where it is installed, else the tunable where ``ensure_allocator`` would add it,
    nothing over a user's own setting or the opt-out."""
    for name in CLEAN:
        monkeypatch.delenv(name, raising=False)
    line = launch.environment_line()
    done = subprocess.run([sys.executable, "-m", "patchrecon.launch"], capture_output=True, text=True,
                          env=dict(os.environ), check=True)
    assert done.stdout.strip() == line  # what the Makefile reads
    glibc_applies = launch.tuned_environment({}, launch._thp_mode(), launch._libc()) is not None
    monkeypatch.setattr(launch, "find_tcmalloc", lambda: None)  # a machine without tcmalloc
    assert launch.environment_line() == (f"GLIBC_TUNABLES={launch.TUNABLE}" if glibc_applies else "")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=0")
    assert launch.environment_line() == ""
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2")
    assert launch.environment_line() == (f"GLIBC_TUNABLES=glibc.malloc.arena_max=2:{launch.TUNABLE}"
                                         if glibc_applies else "")
    monkeypatch.setattr(launch, "find_tcmalloc", lambda: TC)  # and one with it
    assert launch.environment_line() == f"LD_PRELOAD={TC}"
    monkeypatch.setenv(launch.OFF, "system")
    assert launch.environment_line() == ""


RELEASE_CHILD = """
import numpy as np
from patchrecon.utils import release_free_memory
def rss_mb():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
x = np.ones(512 << 20, dtype=np.uint8)  # 512 MiB, touched
del x
kept = rss_mb()
released = release_free_memory()
print(released, kept, rss_mb())
"""


@pytest.mark.skipif(not launch.uses_tcmalloc(), reason="needs tcmalloc (libtcmalloc-minimal4)")
def test_free_memory_goes_back_to_the_system_between_passes_under_tcmalloc():
    env = {k: v for k, v in os.environ.items() if k not in CLEAN}
    runs = {}
    for name, extra in (("tcmalloc", {"LD_PRELOAD": launch.find_tcmalloc()}), ("glibc", {})):
        out = subprocess.run([sys.executable, "-c", RELEASE_CHILD], env={**env, **extra}, capture_output=True,
                             text=True, timeout=60, check=True).stdout.split()
        runs[name] = (out[0] == "True", float(out[1]), float(out[2]))
    released, kept, after = runs["tcmalloc"]
    assert released and kept - after > 400, runs  # tcmalloc kept the freed 512 MiB until asked
    released, kept, after = runs["glibc"]
    assert not released and kept < 300, runs  # glibc unmapped the block on free: nothing to ask
