"""`run` killed (SIGKILL, SIGINT) inside its stages, then rerun: nothing lost, the same cloud.

A tiny synthetic scene (5 views of 128x96, known cameras) and a tiny network from a fixed seed,
so a whole `run` takes seconds. The uninterrupted run is the reference; a second one must give
bit-identical depth maps and cloud (determinism); one workspace is killed in every stage in turn
(each time by a fresh `run` resuming the last) and its final fused.ply must equal the reference's.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from patchrecon.cli import main
from patchrecon.io.pfm import read_pfm
from patchrecon.io.ply import read_ply

TINY = ["--weights", "none", "--mesh", "--min-consistent-views", "2", "--conf-threshold", "0"] + [
    a for s in ("model.feature_channels=[8,4,4]", "model.num_depths=[8,8,4]", "model.reg_channels=4",
                "selfsup.steps=4", "selfsup.checkpoint_every=1", "selfsup.height=64", "selfsup.width=96",
                "selfsup.max_image_size=128", "selfsup.eval_views=1", "train.num_sources=2",
                "loss.w_feature=0.0", "sfm.num_threads=1", "mesh.depth=5", "mesh.min_points=10",
                "depth.num_views=3")
    for a in ("--set", s)]
"""A run of seconds: a tiny cascade from random init (seeded), 4 adaptation steps, no VGG term."""

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
TIMEOUT = 180


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from patchrecon.synthetic import generate

    return generate("rich", tmp_path_factory.mktemp("kill") / "syn", seed=5, num_views=5, width=128,
                    height=96)


def _cmd(scene: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "patchrecon", "run", str(scene / "images"), str(out),
            "--cameras", str(scene / "gt_colmap"), *TINY]


def _run(scene: Path, *outs: Path) -> None:
    """Uninterrupted runs into each of ``outs``, at the same time (one thread each)."""
    procs = [subprocess.Popen(_cmd(scene, out), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True) for out in outs]
    for p in procs:
        _, err = p.communicate(timeout=TIMEOUT)
        assert p.returncode == 0, err[-3000:]


@pytest.fixture(scope="module")
def runs(scene, tmp_path_factory) -> tuple[Path, Path]:
    """Two uninterrupted runs of the same inputs and seed: the reference and its repetition."""
    root = tmp_path_factory.mktemp("kill")
    _run(scene, root / "reference", root / "again")
    return root / "reference", root / "again"


def _interrupt(scene: Path, out: Path, trigger, sig: int, during=None,
               delay: float = 0.0) -> tuple[int, str, str]:
    """Start `run`, send ``sig`` ``delay`` s after ``trigger()`` holds (``during(pid)`` first) →
    (exit code, the stage it was in, stderr)."""
    p = subprocess.Popen(_cmd(scene, out), env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True, preexec_fn=_default_sigint)
    try:
        while p.poll() is None and not trigger():
            time.sleep(0.002)
        time.sleep(delay)
        if p.poll() is None:
            if during is not None:
                during(p.pid)
            p.send_signal(sig)
        _, err = p.communicate(timeout=TIMEOUT)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    stages = re.findall(r"── (\w+)", err)
    return p.returncode, stages[-1] if stages else "start", err


def _default_sigint() -> None:
    """In the child: Ctrl-C's default action. A suite started as a background job of a shell
    (`make test &`, a CI runner) has SIGINT ignored, the child would inherit that and Python would
    then never raise KeyboardInterrupt (seen: `run` ran to the end and exited 0)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _exists(path: Path):
    return lambda: path.exists()


def _count(folder: Path, pattern: str, n: int):
    """Holds once ``n`` files match and this run wrote one of them: more than at the first call (the
    run's start). A resumed stage may find ``n`` already there, left by the point before it (a kill
    up to ``jitter`` s late on small maps); signalled at once, the run would die inside Python's
    start-up instead of in the stage."""
    start: list[int] = []

    def trigger() -> bool:
        k = len(list(folder.glob(pattern)))
        if not start:
            start.append(k)
        return k >= n and k > start[0]
    return trigger


def _sorted_points(ply: Path) -> np.ndarray:
    c = read_ply(ply)
    rows = np.concatenate([c["xyz"], c["normals"], c["colors"], c["views"][:, None]], 1)
    return rows[np.lexsort(rows[:, ::-1].T)]


def _all_complete(out: Path) -> None:
    """Every depth-stage and fusion output under its final name reads back whole."""
    from patchrecon.io.colmap_dense import read_colmap_array

    for f in (out / "depth").glob("[!.]*.pfm"):
        assert read_pfm(f).shape == (96, 128), f
    for f in (out / "stereo").rglob("[!.]*.bin"):
        assert read_colmap_array(f).shape[:2] == (96, 128), f
    if (out / "fused.ply").exists():
        assert len(read_ply(out / "fused.ply")["xyz"]) > 0


def _second_run_refused(scene: Path, out: Path):
    """While ``pid`` runs in ``out``, a second `run` there stops at once with one line."""
    def check(pid: int) -> None:
        assert (out / ".lock").read_text().strip() == str(pid)
        assert main(_cmd(scene, out)[3:]) == 1

    return check


def test_two_seeded_runs_give_identical_depth_maps_and_clouds(runs) -> None:
    """Determinism on the CPU: same seed, same inputs → bit-identical depth maps, confidences and
    cloud (the Poisson mesh is not compared: Open3D's octree is built by several threads)."""
    reference, out = runs
    stems = sorted(p.name for p in (reference / "depth").glob("*.pfm"))
    assert len(stems) == 10
    for name in stems:
        np.testing.assert_array_equal(read_pfm(out / "depth" / name), read_pfm(reference / "depth" / name))
    assert (out / "fused.ply").read_bytes() == (reference / "fused.ply").read_bytes()
    assert len(read_ply(reference / "fused.ply")["xyz"]) > 200


def _points(out: Path) -> dict[str, tuple]:
    """Where a run is interrupted: (trigger, signal), by name."""
    return {
        "sfm": (_exists(out / ".sfm"), signal.SIGKILL),
        "selfsupervise": (_exists(out / "checkpoints" / "adapting.pt"), signal.SIGKILL),
        "depth": (_count(out / "depth", "*.depth.pfm", 1), signal.SIGKILL),
        "depth-ctrl-c": (_count(out / "depth", "*.depth.pfm", 3), signal.SIGINT),
        "fuse": (_count(out / "stereo" / "normal_maps", "*.bin", 5), signal.SIGKILL),
        "mesh": (_exists(out / "fused.ply"), signal.SIGKILL),
    }


@pytest.mark.parametrize("plan, jitter", [
    (("selfsupervise", "depth-ctrl-c", "fuse"), 0.0),
    pytest.param(("sfm", "selfsupervise", "depth", "depth-ctrl-c", "fuse", "mesh"), 0.15,
                 marks=pytest.mark.slow),
], ids=["three-stages", "every-stage-jittered"])
def test_kill_9_then_rerun_gives_the_uninterrupted_cloud(scene, runs, tmp_path, capsys, plan, jitter) -> None:
    """One fresh `run` per point of ``plan``, each resuming the last (the signal up to ``jitter`` s
    after its trigger, seeded); then one run to the end."""
    import random

    delays = random.Random(13).uniform
    reference = runs[0]
    out = tmp_path / "killed"
    points = [_points(out)[name] for name in plan]
    killed = []
    for i, (trigger, sig) in enumerate(points):
        during = _second_run_refused(scene, out) if plan[i] == "selfsupervise" else None
        code, stage, err = _interrupt(scene, out, trigger, sig, during, delays(0, jitter))
        killed.append(stage)
        finished = code == 0 and jitter > 0  # the jittered signal came after the run had ended
        if finished:
            assert (out / "mesh.ply").exists() and not (out / ".lock").exists(), (stage, err[-2000:])
        elif sig == signal.SIGINT:
            assert code == 130, err[-2000:]
            last = err.strip().splitlines()[-1]
            # (a jittered signal may land after the last view, in the planes pass, or in the next stage)
            where = r"stage depth \(\d of 5 views done(, stopped at view \d+\.png)?\)" if stage == "depth" \
                else f"stage {stage}( \\(.+\\))?"
            rest = "rerun the same command to continue where it stopped"
            assert re.fullmatch(f"interrupted in {where}: {rest}", last), last
        else:
            assert code == -signal.SIGKILL, (stage, err[-2000:])
        if stage != "start" and not finished:  # (killed while importing: no lock taken yet)
            assert (out / ".lock").exists() == (sig == signal.SIGKILL)  # SIGINT releases it
        _all_complete(out)  # (a killed writer's temporary file may stay: hidden, named .tmp)
    print(f"interrupted in {killed}")
    assert len(set(killed)) >= min(len(plan) - 1, 4) and {"selfsupervise", "depth"} <= set(killed), killed
    _run(scene, out)
    np.testing.assert_allclose(_sorted_points(out / "fused.ply"), _sorted_points(reference / "fused.ply"),
                               rtol=0, atol=1e-5)
    assert (out / "mesh.ply").exists() and not (out / ".lock").exists()
    assert [p.name for p in out.rglob("*") if ".tmp" in p.name] == []  # the rerun swept them
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.fullmatch(r"error: \S+ is in use by another patchrecon run \(pid \d+, lock "
                                          r"file \S+\.lock\): wait for it to finish or stop it", err[0]), err
