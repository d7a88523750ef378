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
