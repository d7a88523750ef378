"""The executor seam: local and Ray give the same depth maps and the same fused cloud; a Ray worker
killed during `depth` loses only its view and a rerun finishes the scene; the local Ray cluster the
tests start on 127.0.0.1 is stopped with no process left behind.

Tolerance (local vs Ray depth): both run the shipped network with one torch thread (this module,
like test_depth, sets it; Ray's workers get OMP_NUM_THREADS=1), so the maps are expected bit-equal;
the test allows bf16 rounding: |Δd| ≤ 2⁻⁸·d on every pixel valid in both, validity equal on 99.9 %.
Fusion of the same depth maps: the same points (count and coordinates), clusters or not.
"""

from __future__ import annotations

import importlib.util
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch

from patchrecon import depth as dp
from patchrecon import fusion
from patchrecon.cli import main as cli_main
from patchrecon.config import (
    DepthConfig,
    ExecutorConfig,
    FusionConfig,
    ModelConfig,
    PlanesConfig,
    RefineConfig,
)
from patchrecon.errors import PatchreconError
from patchrecon.executor import LocalExecutor, make_executor
from patchrecon.io.pfm import read_pfm
from patchrecon.io.ply import read_ply
from patchrecon.scene import Scene

torch.set_num_threads(1)

HAVE_RAY = importlib.util.find_spec("ray") is not None
NO_RAY = "Ray is not installed: pip install 'patchrecon[distributed]'"
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason=NO_RAY)


def _square(shared, item):
    return shared * item * item


# -- the seam, without Ray -------------------------------------------------------------------------


def test_local_executor_runs_in_order_with_the_shared_object():
    out = list(LocalExecutor().map(_square, [3, 1, 2], shared=10))
    assert [o.item for o in out] == [3, 1, 2] and [o.result for o in out] == [90, 10, 40]
    assert not any(o.lost for o in out)
    with pytest.raises(PatchreconError, match="unknown executor 'spark'"):
        make_executor(ExecutorConfig(name="spark"))


def test_without_ray_the_ray_executor_is_one_line_with_the_install_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    with pytest.raises(PatchreconError, match=r"pip install 'patchrecon\[distributed\]'"):
        make_executor(ExecutorConfig(name="ray"))
    ws = _scene(tmp_path / "ws", views=3)
    assert cli_main(["depth", str(ws), "--executor", "ray", "--weights", "none"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: --executor ray needs Ray") and "patchrecon[distributed]" in err[-1]


# -- a synthetic scene -----------------------------------------------------------------------------


def _scene(root: Path, views: int = 6) -> Path:
    """A rendered 'rich' scene (160×128) as a workspace: images/, scene.json with sources."""
    from patchrecon.synthetic import generate

    generate("rich", root, seed=5, num_views=views, width=160, height=128)
    scene = Scene.from_json(root / "scene.json")
    dp.fill_sources(scene, 4)
    scene.to_json(root / "scene.json")
    return root


@pytest.fixture(scope="module")
def scene_ws(tmp_path_factory) -> Path:
    return _scene(tmp_path_factory.mktemp("exec") / "scene")


def _depth_conf() -> DepthConfig:
    """The depth stage alone (the planes and refinement pass after it: test_planes, test_refine)."""
    return DepthConfig(weights="default", num_views=3, planes=PlanesConfig(enabled=False),
                       refine=RefineConfig(enabled=False))


def _maps(ws: Path) -> dict[str, np.ndarray]:
    return {p.name: read_pfm(p) for p in sorted((ws / "depth").glob("*.depth.pfm"))}


def _copy(src: Path, dst: Path, depth: bool = False) -> Path:
    ignore = None if depth else shutil.ignore_patterns("depth", "stereo", "summary.json", "fused.ply")
    shutil.copytree(src, dst, ignore=ignore)
    return dst


# -- a local Ray cluster, started and stopped here -------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cluster_processes(temp: str) -> list[psutil.Process]:
    """The cluster's daemons (their command lines name its session folder) and all their children
    (the workers, whose titles Ray rewrites to ray::...)."""
    roots = []
    for p in psutil.process_iter(["cmdline"]):
        try:
            if any(temp in c for c in p.info["cmdline"] or []):
                roots.append(p)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    procs = {p.pid: p for p in roots}
    for p in roots:
        try:
            procs.update({c.pid: c for c in p.children(recursive=True)})
        except psutil.NoSuchProcess:
            pass
    return list(procs.values())


@pytest.fixture(scope="module")
def ray_cluster():
    """`ray start --head` on 127.0.0.1 with 2 CPUs and a 200 MB object store; yields (address, its
    session folder); afterwards every process of it is stopped and none may remain. Recent Rays (2.61)
    start clusters with token authentication: the cluster and this process (its driver) share a token
    in the session folder through RAY_AUTH_TOKEN_PATH (older Rays ignore it)."""
    if not HAVE_RAY:
        pytest.skip("Ray is not installed: pip install 'patchrecon[distributed]'")
    temp = tempfile.mkdtemp(prefix="prt-", dir="/tmp")  # short: Ray's socket paths
    token = Path(temp) / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    saved = os.environ.get("RAY_AUTH_TOKEN_PATH")
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)
    port = _free_port()
    cmd = [str(Path(sys.executable).parent / "ray"), "start", "--head", "--node-ip-address", "127.0.0.1",
           "--port", str(port), "--num-cpus", "2", "--object-store-memory", str(200 << 20),
           "--include-dashboard", "false", "--temp-dir", temp, "--disable-usage-stats"]
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    try:
        subprocess.run(cmd, check=True, capture_output=True, env=env, timeout=180)
        yield f"127.0.0.1:{port}", temp
    finally:
        if saved is None:
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
        else:
            os.environ["RAY_AUTH_TOKEN_PATH"] = saved
        procs = _cluster_processes(temp)
        for p in procs:
            try:
                p.terminate()
            except psutil.NoSuchProcess:
                pass
        _, alive = psutil.wait_procs(procs, timeout=5)
        for p in alive:
            p.kill()
        psutil.wait_procs(alive, timeout=10)
        left = [p for p in procs if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
        shutil.rmtree(temp, ignore_errors=True)
        assert procs and not left and not _cluster_processes(temp), f"Ray processes left: {left}"


def _ray(address: str, **kw) -> ExecutorConfig:
    return ExecutorConfig(name="ray", address=address, **kw)


@needs_ray
def test_depth_and_fusion_on_ray_equal_local(scene_ws, ray_cluster, tmp_path, monkeypatch):
    address, _ = ray_cluster
    local, remote = _copy(scene_ws, tmp_path / "local"), _copy(scene_ws, tmp_path / "ray")
    dp.main(_depth_conf(), ModelConfig(), local)
    dp.main(_depth_conf(), ModelConfig(), remote, executor=_ray(address))
    a, b = _maps(local), _maps(remote)
    assert list(a) == list(b) and len(a) == 6
    for name in a:
        both = (a[name] > 0) & (b[name] > 0)
        assert ((a[name] > 0) == (b[name] > 0)).mean() >= 0.999, name
        assert both.mean() > 0.5 and (np.abs(a[name] - b[name]) <= a[name] * 2**-8)[both].all(), name
    assert read_summary(remote)["depth"]["executor"] == "ray"

    # fusion of the same depth maps: local, Ray via RAY_ADDRESS, Ray via the CLI; then in clusters
    fused = _copy(local, tmp_path / "fused", depth=True)
    ref = read_ply(fusion.main(FusionConfig(), local))
    monkeypatch.setenv("RAY_ADDRESS", address)
    on_ray = read_ply(fusion.main(FusionConfig(), fused, executor=_ray("")))
    monkeypatch.delenv("RAY_ADDRESS")
    assert len(ref["xyz"]) > 3000 and len(on_ray["xyz"]) == len(ref["xyz"])  # observed ~9k
    np.testing.assert_array_equal(on_ray["xyz"], ref["xyz"])
    assert cli_main(["fuse", str(fused), "--overwrite", "--executor", "ray", "--ray-address", address,
                     "--set", "fusion.cluster_views=2"]) == 0
    clustered = read_ply(fused / "fused.ply")
    info = read_summary(fused)["fuse"]
    assert info["clusters"] == 3 and info["executor"] == "ray"
    fusion.main(FusionConfig(cluster_views=2), local, overwrite=True)
    np.testing.assert_array_equal(read_ply(local / "fused.ply")["xyz"], clustered["xyz"])
    assert abs(len(clustered["xyz"]) / len(ref["xyz"]) - 1) < 0.05  # per-cluster outlier statistics


def read_summary(ws: Path) -> dict:
    import json

    return json.loads((ws / "summary.json").read_text())


def _kill_one_worker(temp: str, stop: threading.Event, killed: list[int]) -> None:
    """Kill (SIGKILL) the first Ray worker seen running a task (title ray::_run)."""
    while not stop.is_set() and not killed:
        for p in _cluster_processes(temp):
            try:
                if p.name().startswith("ray::_run"):
                    p.kill()
                    killed.append(p.pid)
                    return
            except psutil.NoSuchProcess:
                continue
        time.sleep(0.02)


@pytest.mark.slow  # 27 s with its teardown; Ray equal to local stays in the default suite
@needs_ray
def test_a_killed_worker_loses_only_its_view_and_a_rerun_finishes(scene_ws, ray_cluster, tmp_path):
    address, temp = ray_cluster
    ws = _copy(scene_ws, tmp_path / "ws")
    stop, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_one_worker, args=(temp, stop, killed), daemon=True)
    killer.start()
    try:
        with pytest.raises(PatchreconError, match=r"depth: 1 of 6 views lost .*rerun"):
            dp.main(_depth_conf(), ModelConfig(), ws, executor=_ray(address))
    finally:
        stop.set()
        killer.join()
    assert len(killed) == 1
    info = read_summary(ws)["depth"]
    assert info["computed"] == 5 and len(info["lost"]) == 1 and "Worker" in info["lost_reason"]
    lost = info["lost"][0]
    finished = {p.name.split(".")[0] for p in (ws / "stereo/normal_maps").glob("*.bin")}  # written last
    assert len(finished) == 5 and Path(lost).stem not in finished
    before = {n: (ws / "depth" / f"{n}.depth.pfm").stat().st_mtime_ns for n in finished}
    dp.main(_depth_conf(), ModelConfig(), ws, executor=_ray(address))
    after = {p.name.split(".")[0]: p.stat().st_mtime_ns for p in (ws / "depth").glob("*.depth.pfm")}
    assert len(after) == 6 and all(after[n] == t for n, t in before.items())
    assert read_summary(ws)["depth"]["computed"] == 1


def _totals(path: Path) -> list[float]:
    import csv

    with open(path, newline="") as f:
        return [float(r["total"]) for r in csv.DictReader(f)]


@needs_ray
@pytest.mark.slow
def test_selfsupervise_on_ray_train_is_data_parallel_with_the_same_curve(ray_cluster, tmp_path):
    """Two Ray Train workers (gloo, CPU) vs one process: the same start (step 0 equal), both curves
    fall (mean of the last 8 of 16 steps below the first 8; measured local 0.289 → 0.260, Ray rank 0
    0.271 → 0.242, rank 1 0.274 → 0.242), rank 0 writes the checkpoint."""
    from patchrecon import selfsup
    from tests.test_data import make_plane_scene
    from tests.test_selfsup import _adapt_conf, _start, _weights_changed

    address, _ = ray_cluster
    start = _start(tmp_path / "start.pt")
    local = make_plane_scene(tmp_path / "local", n_views=4, sources=True)
    remote = make_plane_scene(tmp_path / "ray", n_views=4, sources=True)
    selfsup.main(_adapt_conf(16, start), local)
    path = selfsup.main(_adapt_conf(16, start), remote, executor=_ray(address, num_workers=2))
    info = read_summary(remote)["selfsupervise"]
    assert info["steps"] == 16 and info["workers"] == 2 and info["executor"] == "ray"
    assert _weights_changed(path, start) > 1e-3
    one = _totals(local / "logs/selfsup_log.csv")
    ranks = [_totals(remote / "logs/selfsup_log.csv"), _totals(remote / "logs/selfsup_log.rank1.csv")]
    assert ranks[0][0] == pytest.approx(one[0], rel=1e-6)  # same weights, same first sample
    for curve in [one, *ranks]:
        assert len(curve) == 16 and np.mean(curve[8:]) < np.mean(curve[:8]), curve


@needs_ray
@pytest.mark.slow
def test_run_hands_selfsupervise_depth_and_fuse_to_one_ray_connection(ray_cluster, tmp_path):
    from patchrecon.pipeline import RunOptions, run
    from patchrecon.synthetic import generate
    from tests.test_train import tiny_conf

    address, _ = ray_cluster
    src = generate("rich", tmp_path / "syn", seed=5, num_views=5, width=160, height=128)
    conf = tiny_conf()
    sc = conf.selfsup
    sc.weights, sc.steps, sc.height, sc.width, sc.max_image_size = "none", 3, 64, 64, 0
    conf.depth.num_views, conf.executor = 3, _ray(address, num_workers=2)
    ws = run(src / "images", tmp_path / "out", conf, RunOptions(cameras=src / "gt_colmap", report=False))
    summary = ws.read_summary()
    assert [summary[s]["executor"] for s in ("selfsupervise", "depth", "fuse")] == ["ray"] * 3
    assert summary["selfsupervise"]["workers"] == 2 and summary["depth"]["computed"] == 5  # (a random net)
