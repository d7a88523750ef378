"""Per-pixel depth ranges from the ground plane (``DepthConfig.ground_prior``): the rays that meet the
ground get a range around the ground's depth, the rest keep the view's; the network sweeps each
pixel's own range (constant maps = the scalar range, bit for bit) and the depth stage keeps what
lies in it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from patchrecon import depth as dp
from patchrecon.config import DepthConfig, ModelConfig, RefineConfig, ViewsConfig
from patchrecon.io.pfm import read_pfm
from patchrecon.models import build_model
from patchrecon.scene import Scene
from patchrecon.synthetic.cameras import look_at as synthetic_look_at
from patchrecon.views.geometry import ground_depths, ground_plane
from patchrecon.views.selection import select_views
from patchrecon.views.sparse_model import SparseModel
from patchrecon.workspace import Workspace
from tests.test_data import make_plane_scene
from tests.test_models import TINY, _inputs, _spy_stages

torch.set_num_threads(1)

K = np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])


def _facade():
    """Three cameras 1.5 above a ground z = 0 looking at a wall 10 ahead (sparse points on the wall
    only, the lowest at z ≈ 0)."""
    E = np.stack([synthetic_look_at(np.array([x, 0, 1.5]), np.array([x, 10, 1.5])) for x in (-1, 0, 1)])
    rng = np.random.default_rng(0)
    wall = np.c_[rng.uniform(-5, 5, 300), np.full(300, 10.0), rng.uniform(0, 5, 300)]
    return E, wall


def test_views_store_the_ground_plane_and_rays_meet_it_at_the_right_depth():
    E, wall = _facade()
    plane = ground_plane(E, wall)
    h0 = np.percentile(wall[:, 2], 1)
    assert np.allclose(plane, [0, 0, 1, h0])
    model = SparseModel(names=["a.png", "b.png", "c.png"], K=np.stack([K] * 3), cam_from_world=E,
                        sizes=np.array([[640, 480]] * 3), points=wall,
                        obs_point=np.tile(np.arange(300), 3), obs_image=np.repeat(np.arange(3), 300))
    scene = select_views(model, ViewsConfig())
    assert np.allclose(scene.meta["ground"], plane)
    # the bottom row descends 239.5 / 500 per unit of depth, the centre row not at all
    u = np.array([0.0, 319.5, 639.0, 319.5, 319.5])
    v = np.array([479.0, 479.0, 479.0, 239.5, 100.0])
    g = ground_depths(K, E[1], plane, u, v)
    assert np.allclose(g[:3], (1.5 - h0) * 500 / 239.5, rtol=1e-9)
    assert np.isinf(g[3:]).all()


def test_ground_pixels_get_a_range_around_the_ground_and_the_rest_keep_the_views():
    E, wall = _facade()
    scene = select_views(SparseModel(names=["a.png", "b.png", "c.png"], K=np.stack([K] * 3),
                                     cam_from_world=E, sizes=np.array([[640, 480]] * 3), points=wall,
                                     obs_point=np.tile(np.arange(300), 3),
                                     obs_image=np.repeat(np.arange(3), 300)), ViewsConfig())
    view = scene.views[1]
    rng = (view.depth_min, view.depth_max)
    assert rng[0] > 7  # from the wall's points only
    lo, hi = dp.ground_range(view, (480, 640), K, scene.meta["ground"], rng, 0.25)
    assert lo.shape == hi.shape == (480, 640) and lo.dtype == np.float32
    g = float(ground_depths(K, view.cam_from_world, np.asarray(scene.meta["ground"]), np.array([319.5]),
                            np.array([479.0]))[0])
    assert lo[479, 320] == pytest.approx(0.75 * g, rel=1e-4)
    assert hi[479, 320] == pytest.approx(1.25 * g, rel=1e-4)
    above = slice(0, 240)  # rows at or above the horizon
    assert (lo[above] == np.float32(rng[0])).all() and (hi[above] == np.float32(rng[1])).all()
    assert (lo <= hi).all() and (lo <= np.float32(rng[0])).all() and (hi <= np.float32(rng[1])).all()
    # rows between: the far end follows the ground, the near end stays the view's until 0.75 g < lo
    row = 300
    g_row = (1.5 - scene.meta["ground"][3]) * 500 / (row - 239.5)
    assert hi[row, 320] == pytest.approx(min(rng[1], 1.25 * g_row), rel=1e-4)
    assert lo[row, 320] == pytest.approx(min(rng[0], 0.75 * g_row), rel=1e-4)


def test_the_network_sweeps_each_pixels_own_range():
    model = build_model(ModelConfig(**TINY)).eval()
    images, Kt, E, lo, hi = _inputs(V=3, H=64, W=64)
    with torch.inference_mode():
        scalar = model(images, Kt, E, lo, hi)["depth"]
        maps = model(images, Kt, E, lo.view(1, 1, 1).expand(1, 64, 64), hi.view(1, 1, 1).expand(1, 64, 64))
    assert torch.equal(scalar, maps["depth"])  # constant maps = the scalar range
    near, far = torch.full((1, 64, 64), 2.0), torch.full((1, 64, 64), 6.0)
    near[:, 32:], far[:, 32:] = 0.5, 1.0  # the lower half: a range far nearer than the upper half's
    seen = _spy_stages(model)
    with torch.inference_mode():
        out = model(images, Kt, E, near, far)
    h1 = seen[0][0]  # stage 1 at 1/4: rows 0–7 see [2, 6], rows 8–15 [0.5, 1]
    assert torch.allclose(h1[0, :, 2, 3], torch.linspace(2.0, 6.0, 8))
    assert torch.allclose(h1[0, :, 12, 3], torch.linspace(0.5, 1.0, 8))
    d = out["depth"][0]
    assert (d[40:] < 1.5).all() and (d[:24] > 1.5).all()  # each half inside (about) its own range
    with pytest.raises(Exception, match="depth_min/max"):
        model(images, Kt, E, near[:, :10], far[:, :10])


def test_the_depth_stage_keeps_ground_depths_below_the_views_near_end(tmp_path: Path):
    from tests.test_train import tiny_conf

    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    scene = Scene.from_json(ws / "scene.json")
    view = scene.views[0]
    up = -view.R[1]  # the camera's up: its lower rows look down onto a ground 0.5 below it
    scene.meta["ground"] = [*up.tolist(), float(view.center @ up) - 0.5]
    scene.to_json(ws / "scene.json")
    inp = dp.view_inputs(Workspace(ws), scene, 0, DepthConfig(num_views=3, ground_prior=True), None)
    lo, hi = inp.pixel_range
    assert hi[-1].max() < view.depth_min and lo[0].min() == pytest.approx(view.depth_min)
    conf = DepthConfig(weights="none", bf16=False, num_views=3, ground_prior=True,
                       refine=RefineConfig(enabled=False))  # the network's own maps
    dp.main(conf, tiny_conf().model, ws)
    d = read_pfm(ws / "depth" / f"{view.stem}.depth.pfm")
    bottom = d[-4:]
    assert (bottom > 0).mean() > 0.9 and (bottom[bottom > 0] < view.depth_min).all()
    assert (d[d > 0] >= lo[d > 0] * (1 - 1e-5)).all() and (d[d > 0] <= hi[d > 0] * (1 + 1e-5)).all()
