"""report.html and the live viewer, on workspaces built in seconds from a synthetic scene's exact
ground truth (GT depth as the depth maps, GT points as the fused cloud): full and partial ones,
the CLI, the `run` hook, a real headless Chromium with the network off, and the viser server."""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import sys
import time

import numpy as np
import pytest

from patchrecon.cli import main as cli_main
from patchrecon.errors import PatchreconError
from patchrecon.io.pfm import read_pfm, write_pfm
from patchrecon.io.ply import read_ply, write_ply
from patchrecon.report import ReportConfig
from patchrecon.report import main as write_report
from patchrecon.report.collect import ViewEntry, collect
from patchrecon.report.metrics import load_ground_truth
from patchrecon.report.thumbs import kept_mask
from patchrecon.scene import Scene
from patchrecon.workspace import Workspace

from .chromium import CHROMIUM

NUM_VIEWS = 5


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from patchrecon.synthetic import generate

    return generate("rich", tmp_path_factory.mktemp("syn") / "scene", seed=5, num_views=NUM_VIEWS,
                    width=160, height=120)


def make_workspace(src, root, parts=("images", "scene", "depth", "fused", "loss", "summary")):
    """A workspace holding ``parts`` of: images, sparse (GT COLMAP model), scene (scene.json with
    every other view as a source), depth (GT depth + a confidence ramp), fused (GT points),
    mesh (a box), loss (a 6-step selfsup log), summary."""
    ws = Workspace(root)
    root.mkdir(parents=True, exist_ok=True)
    scene = Scene.from_json(src / "scene.json")
    if "images" in parts:
        shutil.copytree(src / "images", ws.images)
    if "sparse" in parts:
        shutil.copytree(src / "gt_colmap", ws.sparse)
    if "scene" in parts:
        for i, v in enumerate(scene.views):
            v.sources = [j for j in range(len(scene.views)) if j != i]
        scene.to_json(ws.scene_json)
    if "depth" in parts:
        for v in scene.views:
            d = read_pfm(src / "gt_depth" / f"{v.stem}.pfm")
            write_pfm(ws.depth_path(v.stem), d)
            ramp = np.linspace(0, 1, d.shape[1], dtype=np.float32)
            write_pfm(ws.conf_path(v.stem), np.tile(ramp, (d.shape[0], 1)))
    if "fused" in parts:
        gt = read_ply(src / "gt_points.ply")
        write_ply(ws.fused_ply, gt["xyz"], colors=gt["colors"])
    if "loss" in parts:
        ws.logs.mkdir(exist_ok=True)
        rows = ["step,epoch,lr,seconds,photo,smooth,stage0/photo,total"]
        rows += [f"{s},0,0.001,{s},{0.5 - 0.05 * s},0.1,0.4,{0.6 - 0.05 * s}" for s in range(6)]
        (ws.logs / "selfsup_log.csv").write_text("\n".join(rows) + "\n")
    if "mesh" in parts:
        import open3d as o3d

        box = o3d.geometry.TriangleMesh.create_box(50.0, 40.0, 30.0)  # 12 triangles
        assert o3d.io.write_triangle_mesh(str(ws.mesh_ply), box)
    if "summary" in parts:
        ws.update_summary("sfm", {"images": NUM_VIEWS, "registered": NUM_VIEWS - 1, "points": 321,
                                  "mean_reproj_error": 0.61, "seconds": 1.5, "peak_rss_mb": 400.0})
    return ws


@pytest.fixture(scope="module")
def full_report(synthetic, tmp_path_factory):
    ws = make_workspace(synthetic, tmp_path_factory.mktemp("ws") / "full")
    path = write_report(ws.root, gt_points=synthetic / "gt_points.ply", units="mm",
                        conf=ReportConfig(max_points=20_000, curve_points=8))
    return ws, path, path.read_text()


EXTERNAL = re.compile(r"""<(script|link|img|iframe)[^>]+(src|href)\s*=\s*["']?(https?:)?//""", re.I)


def test_full_report_is_one_offline_file_with_every_section(full_report):
    ws, path, text = full_report
    assert path == ws.root / "report.html"
    assert 4e6 < path.stat().st_size < 12e6  # plotly.js (~4.8 MB) + a 20 k point cloud + thumbnails
    assert not EXTERNAL.search(text)
    styles = "".join(re.findall(r"<style>(.*?)</style>", text, re.S))
    assert styles and "http" not in styles and "@import" not in styles
    assert text.count("<script") == 1 + 3  # plotly.js, the 3D view, the P/R curve, the loss curve
    assert text.count('<img src="data:image/') == 4 * NUM_VIEWS  # photo, depth, confidence, kept per view
    assert 'id="scene3d"' in text and 'id="prcurve"' in text and 'id="losscurve"' in text
    n_gt = read_ply(ws.fused_ply)["count"]
    assert f"fused cloud (20,000 of {n_gt:,} points)" in text
    assert f"cameras ({NUM_VIEWS})" in text
    assert "SfM registered 4 of 5 photos" in text  # a warning the summary implies
    assert "mesh (mesh.ply)" in text and "depth maps (depth/)" not in text  # missing: only the mesh


def test_report_lists_sources_best_first_and_depth_range(full_report, synthetic):
    _, _, text = full_report
    scene = Scene.from_json(synthetic / "scene.json")
    v = scene.views[2]
    assert f"sources (best first): {', '.join(scene.views[j].name for j in (0, 1, 3, 4))}" in text
    assert f"depth range {v.depth_min:.4g} – {v.depth_max:.4g}" in text
    covers = [float(x) for x in re.findall(r"the fused cloud covers ([0-9.]+) of its depth pixels", text)]
    assert len(covers) == NUM_VIEWS and min(covers) > 0.6  # the GT cloud on the GT depth maps


def test_kept_mask_marks_the_pixels_the_cloud_lands_on(synthetic):
    scene = Scene.from_json(synthetic / "scene.json")
    xyz = read_ply(synthetic / "gt_points.ply")["xyz"]
    view = ViewEntry(scene.views[0].name, "000", scene.views[0].width, scene.views[0].height,
                             scene.views[0].K, scene.views[0].cam_from_world)
    depth = read_pfm(synthetic / "gt_depth" / "000.pfm")
    share = kept_mask(view, depth, xyz, 0.01).sum() / (depth > 0).sum()
    assert share > 0.6  # the GT cloud covers its own depth maps (measured 0.93)
    far = kept_mask(view, depth * 1.05, xyz, 0.01).sum() / (depth > 0).sum()
    assert far < 0.02  # 5 % off in depth: not kept
    half = kept_mask(view, depth, xyz[xyz[:, 0] < np.median(xyz[:, 0])], 0.01).sum() / (depth > 0).sum()
    assert 0.2 * share < half < 0.8 * share


def test_precision_recall_curve_of_the_gt_against_itself(synthetic):
    gt = load_ground_truth(None, synthetic / "gt_points.ply", synthetic / "gt_points.ply", n=6)
    c = gt.curve
    assert c["tolerance"] == sorted(c["tolerance"]) and {1.0, 2.0, 5.0} <= set(c["tolerance"])
    assert min(c["precision"]) == 1.0 and min(c["recall"]) > 0.99


def test_sfm_only_workspace_shows_cameras_and_sparse_points_and_says_what_is_missing(synthetic, tmp_path):
    ws = make_workspace(synthetic, tmp_path / "ws", parts=("images", "sparse"))
    c = collect(ws.root)
    assert c.cameras_from == "sparse/" and len(c.views) == NUM_VIEWS
    assert c.cloud["label"] == "SfM points" and len(c.cloud["xyz"]) > 100
    text = write_report(ws.root).read_text()
    for what in ("sources and depth ranges (scene.json)", "depth maps (depth/)", "fused cloud (fused.ply)",
                 "self-supervision loss curve"):
        assert what in text
    assert "SfM points (" in text and text.count('<img src="data:image/') == NUM_VIEWS  # photos only
    assert text.count("no depth") == NUM_VIEWS and text.count("no fused") == NUM_VIEWS


def test_workspace_without_cloud_gets_maps_but_no_kept_column(synthetic, tmp_path):
    ws = make_workspace(synthetic, tmp_path / "ws", parts=("images", "scene", "depth"))
    text = write_report(ws.root).read_text()
    assert "fused cloud (fused.ply): run `patchrecon fuse WS`" in text
    assert text.count('<img src="data:image/') == 3 * NUM_VIEWS and text.count("no fused") == NUM_VIEWS
    assert 'id="scene3d"' in text  # the cameras alone


def test_mesh_is_drawn_and_decimated(synthetic, tmp_path):
    ws = make_workspace(synthetic, tmp_path / "ws", parts=("scene", "mesh"))
    c = collect(ws.root, ReportConfig(max_faces=6))
    assert c.mesh["faces_total"] == 12 and len(c.mesh["faces"]) <= 6
    text = write_report(ws.root).read_text()
    assert "mesh (12 of 12 triangles)" in text and '"type":"mesh3d"' in text
    assert "mesh (mesh.ply)" not in text  # not listed as missing


def test_the_3d_view_carries_every_point_colour_and_the_mesh_vertex_colours(synthetic, tmp_path):
    from patchrecon.report.figures import scene_figure

    ws = make_workspace(synthetic, tmp_path / "ws", parts=("scene", "fused", "mesh"))
    c = collect(ws.root, ReportConfig(max_points=500))
    c.mesh["colors"] = np.tile(np.array([[10, 200, 30]], np.uint8), (len(c.mesh["vertices"]), 1))
    fig = scene_figure(c, ReportConfig())
    cloud, mesh = fig["data"][0], fig["data"][1]
    expected = [f"rgb({r},{g},{b})" for r, g, b in c.cloud["colors"][:len(c.cloud["xyz"])].tolist()]
    assert len(cloud["marker"]["color"]) == len(c.cloud["xyz"]) > 400
    assert cloud["marker"]["color"] == expected
    assert mesh["vertexcolor"] == ["rgb(10,200,30)"] * len(c.mesh["vertices"]) and "color" not in mesh
    text = write_report(ws.root, conf=ReportConfig(max_points=500)).read_text()
    assert text.count('"rgb(') >= len(expected) and expected[0] in text


def test_unreadable_files_become_warnings_not_a_failure(synthetic, tmp_path):
    ws = make_workspace(synthetic, tmp_path / "ws", parts=("images", "sparse", "scene", "depth", "fused"))
    ws.scene_json.write_text("{not json")
    ws.fused_ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n")
    ws.summary_json.write_text("[1, 2")
    write_pfm(ws.depth_path("001"), np.zeros((2, 2), np.float32))
    ws.depth_path("002").write_bytes(b"Pf\ngarbage")
    text = write_report(ws.root).read_text()
    assert "is not a valid scene file" in text and "cannot read PLY" in text and "summary.json" in text
    assert "SfM points (" in text  # cameras and points from sparse/ instead
    assert "fused cloud (fused.ply): run `patchrecon fuse WS`" in text
    assert text.count('<img src="data:image/png') >= 2 * (NUM_VIEWS - 1)  # the other views' maps


def test_empty_workspace_still_gets_a_report(tmp_path):
    (tmp_path / "ws").mkdir()
    text = write_report(tmp_path / "ws").read_text()
    assert "nothing to show in 3D yet" in text and "photos (images/)" in text


def test_cli_report_and_its_errors(synthetic, tmp_path, capsys):
    ws = make_workspace(synthetic, tmp_path / "ws", parts=("images", "scene"))
    out = tmp_path / "r.html"
    assert cli_main(["report", str(ws.root), "--out", str(out), "--max-points", "100"]) == 0
    assert out.is_file() and str(out) in capsys.readouterr().err.replace("\n", "")
    assert cli_main(["report", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err.strip()
    assert "does not exist" in err and len(err.splitlines()) == 1


def test_missing_plotly_is_one_line_with_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "plotly", None)
    with pytest.raises(PatchreconError, match=r"pip install 'patchrecon\[report\]'"):
        write_report(tmp_path)


def test_run_writes_the_report_last_and_prints_its_path(synthetic, tmp_path, monkeypatch, capsys):
    from patchrecon import pipeline

    ws = make_workspace(synthetic, tmp_path / "out", parts=("images", "scene"))
    calls = []
    runners = {s: lambda *a, s=s: calls.append(s) for s in pipeline.STAGES}
    monkeypatch.setattr(pipeline, "STAGE_RUNNERS", runners)
    pipeline.run(synthetic / "images", ws.root, opts=pipeline.RunOptions(adapt=False))
    assert calls == ["sfm", "views", "depth", "fuse"]
    assert (ws.root / "report.html").is_file()
    assert f"report → {ws.root / 'report.html'}" in capsys.readouterr().err.replace("\n", "")
    assert json.loads(ws.summary_json.read_text())["run"]["warnings"] == []


# -- a real browser -------------------------------------------------------------------------------

READY = ("document.readyState === 'complete' && [...document.querySelectorAll('.js-plotly-plot')]"
         ".every(d => d._fullLayout) && !!document.querySelector('#scene3d canvas')")
PROBE = ("(() => { const r = document.getElementById('scene3d').getBoundingClientRect();"
         " return {images: [...document.images].map(i => i.complete && i.naturalWidth > 0),"
         " plots: document.querySelectorAll('.js-plotly-plot').length,"
         " scene: [r.left + scrollX, r.top + scrollY, r.width, r.height]}; })()")


@pytest.mark.skipif(CHROMIUM is None,
                    reason="chromium not installed (the Makefile's setup installs it as root)")
def test_report_renders_in_headless_chromium_offline(full_report, tmp_path):
    import cv2

    pytest.importorskip("websockets", reason="the DevTools client needs websockets (installed with viser)")
    from .chromium import Chromium

    _, path, _ = full_report
    with Chromium() as browser:
        page = browser.load(path.as_uri(), READY, PROBE)
    (tmp_path / "report.png").write_bytes(page.screenshot)
    assert page.console_errors == [] and page.requests == []
    assert len(page.evaluated["images"]) == 4 * NUM_VIEWS and all(page.evaluated["images"])
    assert page.evaluated["plots"] == 3
    shot = cv2.imdecode(np.frombuffer(page.screenshot, np.uint8), cv2.IMREAD_COLOR)
    x, y, w, h = (round(v) for v in page.evaluated["scene"])
    scene = shot[y + 40:y + h - 10, x + 10:x + w - 10].astype(int)  # below the title bar
    background = np.array([0x27, 0x1F, 0x1B])  # BGR of the scene's #1b1f27
    drawn = np.abs(scene - background).sum(-1) > 30
    red = (scene[..., 2] > 200) & (scene[..., 1] < 140) & (scene[..., 0] < 140)  # the frusta
    assert drawn.mean() > 0.02 and red.sum() > 200  # measured: 0.12 drawn, 1761 frustum pixels


# -- the live viewer ------------------------------------------------------------------------------

def _viser_messages(port: int, seconds: float = 3.0) -> set[tuple[str, str]]:
    """(message type, scene node name) of what the viser server sends a new client (its wire
    format: 8-byte raw size, 8-byte compressed size, zstd msgpack {messages: [...]}, buffers)."""
    import msgspec
    import viser
    import zstandard
    from websockets.sync.client import connect

    seen, t0 = set(), time.monotonic()
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
        while time.monotonic() - t0 < seconds:
            try:
                raw = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            n, c = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
            inner = zstandard.ZstdDecompressor().decompress(raw[16:16 + c], max_output_size=n)
            seen |= {(m.get("type"), m.get("name")) for m in msgspec.msgpack.decode(inner)["messages"]}
    return seen


@pytest.mark.skipif(importlib.util.find_spec("viser") is None,
                    reason="viser not installed (pip install 'patchrecon[viewer]')")
def test_viewer_serves_the_page_and_registers_the_scene(full_report):
    import urllib.request

    from patchrecon.report.viewer import ViewerConfig, serve

    ws, _, _ = full_report
    viewer = serve(ws.root, ViewerConfig(port=0, max_points=5000))
    try:
        port = viewer.server.get_port()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=20) as r:
            page = r.read().decode()
        assert r.status == 200 and "<script" in page and "viser" in page.lower()
        seen = _viser_messages(port)
        stems = [f"{i:03d}" for i in range(NUM_VIEWS)]
        assert {("CameraFrustumMessage", f"/cameras/{s}") for s in stems} <= seen
        assert {("PointCloudMessage", "/cloud"), ("PointCloudMessage", "/depth/000")} <= seen
        viewer.slider.value = 3  # the slider builds view 003's depth cloud and hides view 000's
        assert viewer.handles["/depth/003"].visible and not viewer.handles["/depth/000"].visible
        assert ("PointCloudMessage", "/depth/003") in _viser_messages(port, 2.0)
    finally:
        viewer.stop()


@pytest.mark.skipif(importlib.util.find_spec("viser") is None,
                    reason="viser not installed (pip install 'patchrecon[viewer]')")
def test_view_prints_the_url_and_ctrl_c_stops_it(full_report, monkeypatch, capsys):
    from patchrecon.report import viewer

    ws, _, _ = full_report
    stopped = []
    real_serve = viewer.serve

    def serve(*a, **kw):
        v = real_serve(*a, **kw)
        monkeypatch.setattr(v, "stop", lambda f=v.stop: (stopped.append(True), f()))
        return v

    def ctrl_c():
        raise KeyboardInterrupt

    monkeypatch.setattr(viewer, "serve", serve)
    monkeypatch.setattr(viewer, "wait_forever", ctrl_c)
    assert cli_main(["view", str(ws.root), "--port", "0"]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert re.search(r"at http://127\.0\.0\.1:\d+ \(Ctrl-C stops it\)", err) and "viewer stopped" in err
    assert stopped == [True]


def test_viewer_without_viser_is_one_line_with_the_install_command(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "viser", None)
    assert cli_main(["view", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'patchrecon[viewer]'" in err


def test_depth_points_back_project_onto_the_gt_cloud(synthetic):
    from scipy.spatial import cKDTree

    from patchrecon.report.viewer import depth_points

    scene = Scene.from_json(synthetic / "scene.json")
    v = scene.views[1]
    view = ViewEntry(v.name, v.stem, v.width, v.height, v.K, v.cam_from_world)
    pts, rgb = depth_points(view, read_pfm(synthetic / "gt_depth" / f"{v.stem}.pfm"), None, 80)
    dist, _ = cKDTree(read_ply(synthetic / "gt_points.ply")["xyz"]).query(pts)
    assert len(pts) > 0.5 * 80 * 60 and rgb.shape == pts.shape
    assert np.median(dist) < 0.01 * v.depth_max  # on the surface (GT spacing 1 unit)
