"""A tiny end-to-end run: a synthetic scene with exact GT → sfm (known cameras) → views →
selfsupervise (2 steps) → depth → fuse → mesh, checking that every output exists and is sane."""

import json

import numpy as np
import torch

from patchrecon.cli.app import build_config
from patchrecon.io.pfm import read_pfm
from patchrecon.io.ply import read_ply
from patchrecon.pipeline import RunOptions, run
from patchrecon.scene import Scene

SETS = ["selfsup.steps=2", "selfsup.height=64", "selfsup.width=96", "selfsup.max_image_size=160",
        "selfsup.eval_views=1", "loss.w_feature=0.0", "fusion.min_consistent_views=2",
        "fusion.conf_threshold=0.0", "mesh.depth=6", "mesh.min_points=10"]


def test_run_end_to_end_on_a_tiny_synthetic_scene(tmp_path):
    from scipy.spatial import cKDTree

    from patchrecon.synthetic import generate

    torch.set_num_threads(1)
    src = generate("rich", tmp_path / "syn", seed=5, num_views=6, width=160, height=128)
    conf = build_config("default", None, SETS)
    ws = run(src / "images", tmp_path / "out", conf, RunOptions(cameras=src / "gt_colmap", mesh=True))
    scene = Scene.from_json(ws.scene_json)
    for v in scene.views:
        d = read_pfm(ws.depth_path(v.stem))
        valid = d > 0
        assert np.isfinite(d).all() and valid.mean() > 0.5
        assert d[valid].min() >= v.depth_min - 1e-3 and d[valid].max() <= v.depth_max + 1e-3
        assert ws.preview_path(v.stem).exists()
    assert (ws.checkpoints / "adapted.pt").exists() and ws.mesh_ply.exists() and ws.config_yaml.exists()
    pts = read_ply(ws.fused_ply)["xyz"]
    assert len(pts) > 100
    gt = read_ply(src / "gt_points.ply")["xyz"]
    dist, _ = cKDTree(gt).query(pts)
    depth_scale = float(np.median([v.depth_max for v in scene.views]))
    # points near the GT surface: median within 10 % of the scene depth (measured: 5.8 % with the
    # shipped checkpoint after 2 steps, 5.8 % from random init too; points of a wrong depth map
    # that is merely inside the depth range would lie ~25 % away)
    assert np.median(dist) < 0.10 * depth_scale
    summary = json.loads(ws.summary_json.read_text())
    assert {"sfm", "views", "selfsupervise", "depth", "fuse", "mesh", "run"} <= set(summary)
