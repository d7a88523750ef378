"""The allocator set before Python starts (patchrecon.launch): when it re-executes, that it does so
once, and that the tuned process maps its large tensors with far fewer page faults."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from patchrecon import launch

MADVISE = "always [madvise] never"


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


CHILD = """
import os, resource, sys
from patchrecon import launch
launch.ensure_allocator()
print("TUNABLES", os.environ.get("GLIBC_TUNABLES"), flush=True)
import torch
x = torch.ones(8)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(int(sys.argv[1])):
    x = torch.ones(48 << 20, dtype=torch.uint8)  # 48 MiB: above glibc's mmap threshold
    del x
print("FAULTS", resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _child(extra_env: dict[str, str], blocks: int = 20) -> tuple[list[str], int]:
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", launch.OFF)}
    out = subprocess.run([sys.executable, "-c", CHILD, str(blocks)], env={**env, **extra_env},
                         capture_output=True, text=True, timeout=120, check=True).stdout.splitlines()
    tunables = [line for line in out if line.startswith("TUNABLES")]
    return tunables, int(next(line for line in out if line.startswith("FAULTS")).split()[1])


@pytest.mark.skipif(not launch.applies(), reason="needs glibc and transparent huge pages in 'madvise' mode")
def test_the_process_reexecutes_once_and_its_large_blocks_fault_far_less():
    tunables, tuned = _child({})
    assert tunables == [f"TUNABLES {launch.TUNABLE}"]  # printed once: one exec, then no loop
    plain_tunables, plain = _child({launch.OFF: "system"})
    assert plain_tunables == ["TUNABLES None"]
    # 20 blocks of 48 MiB: 4 KiB pages fault ~12k times a block, 2 MiB pages ~24 times
    assert plain > 20 * 10_000, plain
    assert tuned < plain / 5, (tuned, plain)


@pytest.mark.skipif(not launch.applies(), reason="needs glibc and transparent huge pages in 'madvise' mode")
def test_a_script_read_from_stdin_is_not_reexecuted():
    # a re-exec would find stdin already read (and print nothing): the process goes on untuned instead
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", launch.OFF)}
    code = ("from patchrecon import launch; import os; launch.ensure_allocator(); "
            "print(os.environ.get('GLIBC_TUNABLES'))")
    out = subprocess.run([sys.executable, "-"], input=code, env=env, capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert out == ["None"]


def test_the_line_for_make_test_follows_the_same_rule(monkeypatch):
    """``make test`` sets pytest's environment from ``python -m patchrecon.launch``: the tunable where
    ``ensure_allocator`` would add it, nothing over a user's own setting or the opt-out."""
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    monkeypatch.delenv(launch.OFF, raising=False)
    expected = f"GLIBC_TUNABLES={launch.TUNABLE}" if launch.applies() else ""
    assert launch.environment_line() == expected
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=0")
    assert launch.environment_line() == ""
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.arena_max=2")
    assert launch.environment_line() == (f"GLIBC_TUNABLES=glibc.malloc.arena_max=2:{launch.TUNABLE}"
                                         if launch.applies() else "")
    arena = launch.environment_line()
    done = subprocess.run([sys.executable, "-m", "patchrecon.launch"], capture_output=True, text=True,
                          env=dict(os.environ), check=True)
    assert done.stdout.strip() == arena  # what the Makefile reads
    monkeypatch.setenv(launch.OFF, "system")
    assert launch.environment_line() == ""
