"""`patchrecon depth`: outputs per view, ranges, resume, sizes, bad views, bad checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from patchrecon import depth as dp
from patchrecon.config import DepthConfig
from patchrecon.io.colmap_dense import read_colmap_array
from patchrecon.io.pfm import read_pfm
from patchrecon.scene import Scene
from patchrecon.workspace import Workspace
from tests.test_data import make_plane_scene
from tests.test_train import tiny_conf

torch.set_num_threads(1)  # (2 threads on a shared 2-core machine: tiny ops wait on each other)


def _conf(**kw) -> DepthConfig:
    conf = DepthConfig(weights="none", bf16=False, num_views=3)
    for k, v in kw.items():
        setattr(conf, k, v)
    return conf


@pytest.fixture
def ws(tmp_path: Path) -> Path:
    return make_plane_scene(tmp_path / "ws", n_views=4, sources=True)


def test_depth_outputs_for_every_view(ws: Path) -> None:
    model_conf = tiny_conf().model
    out = dp.main(_conf(), model_conf, ws)
    assert out == ws / "depth"
    scene = Scene.from_json(ws / "scene.json")
    for v in scene.views:
        d = read_pfm(out / f"{v.stem}.depth.pfm")
        c = read_pfm(out / f"{v.stem}.conf.pfm")
        assert d.shape == c.shape == (64, 80)
        assert np.isfinite(d).all() and (d > 0).mean() > 0.5
        valid = d[d > 0]
        assert valid.min() >= v.depth_min * (1 - 1e-5) and valid.max() <= v.depth_max * (1 + 1e-5)
        assert c.min() >= 0 and c.max() <= 1
        colmap_depth = read_colmap_array(ws / "stereo/depth_maps" / f"{v.name}.geometric.bin")
        np.testing.assert_array_equal(colmap_depth, d)
        n = read_colmap_array(ws / "stereo/normal_maps" / f"{v.name}.geometric.bin")
        assert n.shape == (64, 80, 3)
        norms = np.linalg.norm(n, axis=-1)
        assert np.allclose(norms[norms > 0], 1, atol=1e-4)
        png = cv2.imread(str(out / f"{v.stem}.depth.png"))
        assert png.shape == (64, 80, 3) and (png[d == 0] == 0).all()
    summary = json.loads((ws / "summary.json").read_text())["depth"]
    assert summary["computed"] == 4 and summary["skipped"] == [] and summary["weights"] == "random init"


def test_resume_skips_finished_views_and_redoes_missing(ws: Path) -> None:
    model_conf = tiny_conf().model
    dp.main(_conf(), model_conf, ws)
    scene = Scene.from_json(ws / "scene.json")
    # the network's maps (the planes pass then rewrites every final map from them)
    net = ws / "depth" / "network"
    mtimes = {v.stem: (net / f"{v.stem}.depth.pfm").stat().st_mtime_ns for v in scene.views}
    (ws / "stereo/normal_maps" / f"{scene.views[2].name}.geometric.bin").unlink()
    dp.main(_conf(), model_conf, ws)
    now = {v.stem: (net / f"{v.stem}.depth.pfm").stat().st_mtime_ns for v in scene.views}
    changed = [s for s in now if now[s] != mtimes[s]]
    assert changed == [scene.views[2].stem]
    assert json.loads((ws / "summary.json").read_text())["depth"]["computed"] == 1


def test_max_image_size_and_adapted_weights(ws: Path) -> None:
    from patchrecon.models.registry import build_model, save_checkpoint

    model_conf = tiny_conf().model
    save_checkpoint(ws / "checkpoints" / "adapted.pt", build_model(model_conf), model_conf, 3)
    dp.main(_conf(max_image_size=40, weights="adapted"), model_conf, ws)
    d = read_pfm(ws / "depth" / "000.depth.pfm")
    assert d.shape == (32, 40)
    assert json.loads((ws / "summary.json").read_text())["depth"]["weights"].endswith("adapted.pt")


def test_view_without_range_or_sources(ws: Path) -> None:
    scene = Scene.from_json(ws / "scene.json")
    scene.views[1].depth_min = scene.views[1].depth_max = None
    scene.views[3].sources = [17, 3]  # out of range, itself: unusable
    scene.to_json(ws / "scene.json")
    dp.main(_conf(), tiny_conf().model, ws)
    summary = json.loads((ws / "summary.json").read_text())["depth"]
    assert summary["skipped"] == ["003.png"] and summary["computed"] == 3
    d = read_pfm(ws / "depth" / "001.depth.pfm")
    lo, hi = dp.scene_range(scene)
    assert d[d > 0].min() >= lo * (1 - 1e-5) and d.max() <= hi * (1 + 1e-5)
    assert not (ws / "depth" / "003.depth.pfm").exists()


def test_colorize_clips_and_blacks_out_invalid() -> None:
    d = np.linspace(1, 2, 100, dtype=np.float32).reshape(10, 10)
    d[0, 0] = 0
    img = dp.colorize(d)
    assert (img[0, 0] == 0).all() and (img[1:] > 0).any(axis=-1).all()


def test_corrupt_or_foreign_checkpoint_is_one_line(ws: Path, tmp_path: Path, capsys) -> None:
    from patchrecon.cli import main

    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"PK\x03\x04 truncated")
    assert main(["depth", str(ws), "--weights", str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "broken.pt" in err[0]
    from patchrecon.models.registry import build_model, save_checkpoint

    other = tiny_conf().model
    other.backbone, other.feature_channels, other.num_depths = "mvsnet", (8,), (8,)
    save_checkpoint(tmp_path / "mvsnet.pt", build_model(other), other, 0)
    assert main(["depth", str(ws), "--weights", str(tmp_path / "mvsnet.pt")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mvsnet.pt" in err[0] and "casmvsnet" in err[0]


def test_scene_without_sources_gets_geometric_ones(tmp_path: Path) -> None:
    ws = make_plane_scene(tmp_path / "nosrc", n_views=3, sources=False)
    dp.main(_conf(), tiny_conf().model, ws)
    assert json.loads((ws / "summary.json").read_text())["depth"]["computed"] == 3


def test_the_compiled_kernels_are_used_on_large_runs_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """Compiling costs a process 6–17 s and saves under a tenth of a view's time: the demo's 12 views of
    480×360 (2.1 Mpx) stay eager, 100 views of 1600×1200 (192 Mpx) are compiled, never with
    ``model.compile_taps`` off; the choice is applied in the process."""
    from patchrecon.config import ModelConfig
    from patchrecon.models import fasttaps

    monkeypatch.setitem(fasttaps._STATE, "enabled", True)
    assert not dp.use_compiled_kernels(ModelConfig(), DepthConfig(), [(360, 480)] * 12)
    assert not fasttaps._STATE["enabled"]
    assert dp.use_compiled_kernels(ModelConfig(), DepthConfig(), [(1200, 1600)] * 100)
    assert fasttaps._STATE["enabled"]
    assert not dp.use_compiled_kernels(ModelConfig(compile_taps=False), DepthConfig(), [(1200, 1600)] * 100)
    small = DepthConfig(compile_min_pixels=2_000_000)
    assert dp.use_compiled_kernels(ModelConfig(), small, [(360, 480)] * 12)


def test_building_a_model_leaves_the_stage_s_choice_of_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled sweeps are a stage's choice: a model built after it (the adaptation's, the
    pseudo-label pass's) does not switch them back on. Before, ``MVSBase.__init__`` did, and any pass
    that did not choose again compiled what the depth stage swept eagerly (the adaptation's loss before
    its first step: 17.3 s instead of 2.1 s)."""
    from patchrecon.config import ModelConfig
    from patchrecon.models import build_model, fasttaps

    monkeypatch.setitem(fasttaps._STATE, "enabled", False)
    build_model(ModelConfig(compile_taps=True))
    assert not fasttaps._STATE["enabled"]
    assert dp.use_compiled_kernels(ModelConfig(), DepthConfig(), [(1200, 1600)] * 100)
    build_model(ModelConfig(compile_taps=False))
    assert fasttaps._STATE["enabled"]


def test_the_feature_cache_gives_the_same_maps_and_computes_each_view_once(ws: Path) -> None:
    """Each view's 2D features are computed once for all the references that take it as a source,
    and the maps are those of a recomputation for every reference, bit for bit; the cache keeps to
    its budget (least recently used dropped)."""
    from patchrecon.models.mvsnet import FeatureCache
    from patchrecon.runtime import load_weights

    conf = _conf()
    scene = Scene.from_json(ws / "scene.json")
    dp.fill_sources(scene, conf.num_views - 1)
    model = load_weights("none", tiny_conf().model).model.eval()
    inputs = [dp.view_inputs(Workspace(ws), scene, i, conf, dp.scene_range(scene)) for i in range(len(scene))]
    plain = [dp.predict(model, inp, torch.device("cpu"), False) for inp in inputs]
    model.feature_cache = cache = FeatureCache(512)
    cached = [dp.predict(model, inp, torch.device("cpu"), False) for inp in inputs]
    for (d0, c0), (d1, c1) in zip(plain, cached, strict=True):
        np.testing.assert_array_equal(d0, d1)
        np.testing.assert_array_equal(c0, c1)
    used = sum(len(inp.views) for inp in inputs)
    assert cache.misses == len(scene.views) and cache.hits == used - len(scene.views) > 0
    one_view = cache.nbytes() / len(scene.views)
    small = FeatureCache(1.5 * one_view / 2**20)
    for k in range(3):
        small.put(k, next(iter(cache._held.values())))
    assert small.nbytes() <= small.budget and list(small._held) == [2]
    # the views at another size that pads to the same shape (62×78 and 64×80 → 64×96): not the same
    # features (SfM's undistorted views differ by a few pixels; each is loaded at its reference's size)
    other = dp.view_inputs(Workspace(ws), scene, 0, _conf(max_image_size=78), dp.scene_range(scene))
    assert other.size != inputs[0].size and other.images.shape == inputs[0].images.shape
    again = dp.predict(model, other, torch.device("cpu"), False)
    model.feature_cache = None
    np.testing.assert_array_equal(again[0], dp.predict(model, other, torch.device("cpu"), False)[0])
