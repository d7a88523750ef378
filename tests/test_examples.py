"""The quick examples run as a user runs them (a subprocess, their own command line) and do what
their README says; the end-to-end ones are `slow`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from patchrecon.config import load_yaml
from patchrecon.scene import Scene

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args: str, timeout: float = 300) -> str:
    proc = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc.stdout


def test_every_example_is_in_the_readme():
    readme = (EXAMPLES / "README.md").read_text()
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert len(scripts) == 5 and all(s in readme for s in scripts)


def test_custom_config_example(tmp_path):
    out = run_example("03_custom_config.py", "--out", str(tmp_path))
    assert "fusion.conf_threshold: 0.5 → 0.6" in out and "selfsup.steps: 150 → 60" in out
    conf = load_yaml(tmp_path / "resolved_config.yaml")
    assert conf.fusion.conf_threshold == 0.6 and conf.views.num_sources == 8


def test_evaluate_cloud_example(tmp_path):
    out = run_example("05_evaluate_cloud.py", "--out", str(tmp_path))
    res = json.loads((tmp_path / "metrics.json").read_text())
    # 60 % of the GT points with σ = 1.5 noise (3-D distance ~2.4): recall and F grow with the tolerance
    assert res["fscore"]["1"] < res["fscore"]["2"] < res["fscore"]["5"]  # measured 0.10 / 0.51 / 0.98
    assert res["precision"]["5"] > 0.9 and "F-score @1: " in out


def test_known_cameras_example_keeps_the_given_poses(tmp_path):
    run_example("02_known_cameras.py", "--quick", "--out", str(tmp_path))
    got = Scene.from_json(tmp_path / "recon" / "scene.json")
    gt = {v.name: v for v in Scene.from_json(tmp_path / "scene" / "scene.json").views}
    assert len(got.views) == len(gt) == 6
    for v in got.views:
        assert abs(v.center - gt[v.name].center).max() < 1e-3 * abs(gt[v.name].center).max()


@pytest.mark.slow  # 13.7 s: two training steps in a subprocess
def test_mvsnet_dataset_example_imports_and_trains(tmp_path):
    run_example("04_mvsnet_dataset_training.py", "--out", str(tmp_path), "--steps", "2")
    assert len(Scene.from_json(tmp_path / "workspace" / "scene.json").views) == 5
    rows = (tmp_path / "training" / "train_log.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 and (tmp_path / "training" / "checkpoints" / "last.pt").is_file()


@pytest.mark.slow
def test_python_api_example_end_to_end(tmp_path):
    out = run_example("01_python_api.py", "--quick", "--out", str(tmp_path), timeout=900)
    assert (tmp_path / "recon" / "report.html").is_file() and "points in" in out
