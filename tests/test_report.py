"""report.html and the live viewer, on workspaces built in seconds from a synthetic scene's exact
ground truth (GT depth as the depth maps, GT points as the fused cloud): full and partial ones,
the CLI, the `run` hook, a real headless Chromium with the network off, and the viser server."""

from __future__ import annotations

import json
import re
import shutil
import sys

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
    loss (a 6-step selfsup log), summary."""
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
    assert text.count("no depth") == NUM_VIEWS and text.count("no fusion") == NUM_VIEWS


def test_workspace_without_cloud_gets_maps_but_no_kept_column(synthetic, tmp_path):
    ws = make_workspace(synthetic, tmp_path / "ws", parts=("images", "scene", "depth"))
    text = write_report(ws.root).read_text()
    assert "fused cloud (fused.ply): run `patchrecon fuse WS`" in text
    assert text.count('<img src="data:image/') == 3 * NUM_VIEWS and text.count("no fusion") == NUM_VIEWS
    assert 'id="scene3d"' in text  # the cameras alone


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
