"""Real faults, nothing lost: a full disk (a small tmpfs), one run per folder (the lock), Ctrl-C.

The kill -9 / rerun tests on whole `run`s are in tests/test_kill.py.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from patchrecon.cli import main
from patchrecon.errors import Interrupted, PatchreconError
from patchrecon.io.colmap_dense import read_colmap_array
from patchrecon.io.pfm import read_pfm
from patchrecon.scene import Scene
from patchrecon.workspace import Workspace, atomic_path, free_bytes, write_text_atomic
from tests.test_data import make_plane_scene
from tests.test_train import tiny_conf

torch.set_num_threads(1)


def _checkpoint(ws: Path) -> Path:
    """A fixed tiny network saved as the workspace's adapted weights (the same depth maps every run)."""
    from patchrecon.models.registry import build_model, save_checkpoint

    torch.manual_seed(3)
    conf = tiny_conf().model
    return save_checkpoint(ws / "checkpoints" / "adapted.pt", build_model(conf), conf, 0)


def _depth_args(ws: Path) -> list[str]:
    return ["depth", str(ws), "--weights", "adapted", "--no-bf16", "--num-views", "3"]


def _error_lines(stderr: str) -> list[str]:
    """The lines of the error itself (progress and INFO lines before it set aside); no traceback."""
    assert "Traceback" not in stderr
    lines = stderr.strip().splitlines()
    first = next((i for i, ln in enumerate(lines) if ln.startswith("error:")), len(lines))
    return lines[first:]


def _du(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


@pytest.fixture
def small_tmpfs(tmp_path: Path):
    """A mounted tmpfs (root only): yields (mount point, remount(size_bytes)); always unmounted."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root (the full-disk test runs as root)")
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")

    def remount(size: int) -> None:
        subprocess.run(["mount", "-o", f"remount,size={size}", str(mnt)], check=True)

    try:
        yield mnt, remount
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _complete(path: Path) -> bool:
    """A depth-stage output under its final name reads back whole."""
    try:
        if path.suffix == ".pfm":
            return read_pfm(path).shape == (64, 80)
        if path.suffix == ".bin":
            return read_colmap_array(path).shape[:2] == (64, 80)
        if path.suffix == ".png":
            img = cv2.imread(str(path))
            return img is not None and img.shape == (64, 80, 3)
    except PatchreconError:
        return False
    return True


def test_full_disk_is_one_line_leaves_nothing_that_looks_complete_and_a_rerun_continues(
        tmp_path: Path, small_tmpfs, capsys) -> None:
    mnt, remount = small_tmpfs
    ref = make_plane_scene(tmp_path / "ref", n_views=4, sources=True)
    _checkpoint(ref)
    assert main(_depth_args(ref)) == 0
    ws = mnt / "ws"
    shutil.copytree(ref, ws, ignore=shutil.ignore_patterns("depth", "stereo", "summary.json"))
    per_view = _du(ref / "depth") / 4 + _du(ref / "stereo") / 4
    used = 4096 * (len(list(ws.rglob("*"))) + 4) + _du(ws)
    remount(int(used + 1.5 * per_view))  # room for one view and a half
    capsys.readouterr()

    assert main(_depth_args(ws)) == 1
    err = _error_lines(capsys.readouterr().err)
    assert len(err) == 1, err
    assert "disk full writing " + str(ws) in err[0] and " free " in err[0]
    free = free_bytes(ws)
    assert free < per_view  # the message's space is the real one: too little for a view
    leftovers = [p for p in ws.rglob("*") if ".tmp" in p.name]
    assert leftovers == []
    outputs = [p for p in (ws / "depth").rglob("*") if p.is_file()] + \
              [p for p in (ws / "stereo").rglob("*") if p.is_file()]
    assert 1 <= len(outputs) < 20 and all(_complete(p) for p in outputs)

    remount(64 << 20)
    assert main(_depth_args(ws)) == 0
    for v in Scene.from_json(ref / "scene.json").views:
        np.testing.assert_array_equal(read_pfm(ws / "depth" / f"{v.stem}.depth.pfm"),
                                      read_pfm(ref / "depth" / f"{v.stem}.depth.pfm"))
        np.testing.assert_array_equal(read_pfm(ws / "depth" / f"{v.stem}.conf.pfm"),
                                      read_pfm(ref / "depth" / f"{v.stem}.conf.pfm"))


def test_atomic_writer_on_a_full_disk_names_the_file_and_keeps_the_old_one(tmp_path, small_tmpfs) -> None:
    mnt, remount = small_tmpfs
    target = mnt / "summary.json"
    write_text_atomic(target, "old\n")
    remount(256 << 10)
    with pytest.raises(PatchreconError, match=r"disk full writing .*summary.json: [\d.]+ (B|KiB) free"):
        write_text_atomic(target, "x" * (1 << 20))
    assert target.read_text() == "old\n" and sorted(p.name for p in mnt.iterdir()) == ["summary.json"]
    with pytest.raises(PatchreconError, match="disk full writing .*preview.png"):  # errno lost (cv2)
        with atomic_path(mnt / "preview.png") as tmp:
            tmp.write_bytes(b"\0" * (200 << 10))
            raise PatchreconError("cannot write preview.png")


def test_streamed_cloud_on_a_full_disk_names_the_ply_and_leaves_none(small_tmpfs) -> None:
    from patchrecon.io.ply import PlyWriter

    mnt, remount = small_tmpfs
    remount(512 << 10)
    pts = np.random.default_rng(0).random((20_000, 3))  # 20k points x 27 bytes: more than 512 KiB
    with pytest.raises(PatchreconError, match=r"disk full writing .*fused\.ply: [\d.]+ (B|KiB) free"):
        with PlyWriter(mnt / "fused.ply") as w:
            for chunk in np.array_split(pts, 10):
                w.append(chunk, normals=chunk, colors=chunk * 255)
    assert list(mnt.iterdir()) == []


# -- one run per folder -----------------------------------------------------------------------
def test_second_holder_of_a_folder_stops_with_the_owners_pid(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    images = make_plane_scene(tmp_path / "scene", n_views=3) / "images"
    holder = subprocess.Popen(
        [str(Path(os.sys.executable)), "-c",
         "import sys, time; from patchrecon.workspace import Workspace\n"
         f"with Workspace({str(out)!r}).lock():\n    print('locked', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert (out / ".lock").read_text().strip() == str(holder.pid)
        assert main(["run", str(images), str(out)]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"pid {holder.pid}" in err[0]
        assert "in use by another patchrecon run" in err[0]
    finally:
        holder.kill()
        holder.wait()
    # the holder died without releasing: its lock file stays, and the next holder takes it over
    assert (out / ".lock").read_text().strip() == str(holder.pid)
    with Workspace(out).lock():
        assert (out / ".lock").read_text().strip() == str(os.getpid())
    assert not (out / ".lock").exists()


def test_an_output_path_that_is_a_file_is_one_line_and_the_file_stays(tmp_path: Path, capsys) -> None:
    images = make_plane_scene(tmp_path / "scene", n_views=3) / "images"
    out = tmp_path / "notes.txt"
    out.write_text("the user's own file")
    for args in (["run", str(images), str(out)], ["sfm", str(images), str(out)], ["fuse", str(out)]):
        assert main(args) == 1, args
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"error: {out} is a file, not a workspace folder"], args
    assert out.read_text() == "the user's own file"


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path: Path, caplog) -> None:
    dead = subprocess.Popen(["true"])
    dead.wait()
    ws = Workspace(tmp_path / "out")
    ws.root.mkdir()
    ws.lock_file.write_text(f"{dead.pid}\n")
    with ws.lock():
        assert ws.lock_file.read_text() == f"{os.getpid()}\n"
        with pytest.raises(PatchreconError, match=f"pid {os.getpid()}"):
            with ws.lock():
                pass


# -- Ctrl-C -----------------------------------------------------------------------------------
def test_ctrl_c_in_depth_says_which_view_and_exits_130(tmp_path: Path, monkeypatch, capsys) -> None:
    from patchrecon import depth as dp
    from patchrecon.pipeline import RunOptions, run

    ws = make_plane_scene(tmp_path / "ws", n_views=4, sources=True)
    _checkpoint(ws)
    calls = []
    original = dp.write_view

    def interrupt_third(paths, *args):
        calls.append(paths)
        if len(calls) == 3:
            raise KeyboardInterrupt
        original(paths, *args)

    monkeypatch.setattr(dp, "write_view", interrupt_third)
    from patchrecon import pipeline

    for stage in ("sfm", "views"):  # the plane scene has its scene.json already
        monkeypatch.setitem(pipeline.STAGE_RUNNERS, stage, lambda *a: None)
    with pytest.raises(KeyboardInterrupt) as e:
        conf = tiny_conf()
        conf.depth.weights, conf.depth.bf16, conf.depth.num_views = "adapted", False, 3
        run(ws / "images", ws, conf, RunOptions(adapt=False))
    assert e.value.where == "stage depth (2 of 4 views done, stopped at view 002.png)"
    assert not Workspace(ws).lock_file.exists()  # released on the way out

    def raise_interrupted(*a, **k):
        raise Interrupted(e.value.where)

    monkeypatch.setattr(pipeline, "run", raise_interrupted)  # the CLI's side of it
    Interrupted.last = ""
    capsys.readouterr()
    assert main(["run", str(ws / "images"), str(ws)]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["interrupted in stage depth (2 of 4 views done, stopped at view 002.png): rerun the same "
                   "command to continue where it stopped"]
