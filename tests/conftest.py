"""Shared fixtures. Real photos live in ../shared/data (never in the repository)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("PATCHRECON_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_scene(name: str) -> Path:
    """Path of a ../shared/data scene, or skip the test when it is absent."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"{path} not available")
    return path


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"{SHARED_DATA} not available")
    return SHARED_DATA


def pytest_terminal_summary(terminalreporter) -> None:
    """How many examples the fuzzer ran (tests/test_fuzz.py), when it ran."""
    fuzz = sys.modules.get("tests.test_fuzz")
    if fuzz is not None and fuzz.RUN:
        terminalreporter.write_line(fuzz.summary())


_EXIT = {"status": None}


def pytest_sessionfinish(session, exitstatus) -> None:
    _EXIT["status"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config) -> None:
    """End the process with pytest's own exit status, skipping the interpreter's teardown: one full
    run of 5 on this machine (stop 20) crashed there (SIGSEGV after "468 passed", outside any test,
    not reproduced on subsets), in the native libraries' (torch, oneDNN, Ray) exit paths. The results
    are all reported by now; a failing test still fails the run."""
    if _EXIT["status"] is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_EXIT["status"])
