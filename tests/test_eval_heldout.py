"""pipelines/eval_heldout.py: a scene without one view, and the rendering of a cloud into a photo
it never saw (visible splats only)."""

import importlib.util
from pathlib import Path

import numpy as np

from patchrecon.scene import Scene, View
from patchrecon.synthetic.cameras import intrinsics, look_at

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("eval_heldout", REPO / "pipelines" / "eval_heldout.py")
heldout = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(heldout)


def _view(name, sources):
    E = look_at(np.array([0.0, 0.0, -5.0]), np.zeros(3), up=np.array([0.0, -1.0, 0.0]))
    return View(name, 64, 48, intrinsics(64, 48), E, 1.0, 10.0, sources, [1.0] * len(sources))


def test_scene_without_a_view_renumbers_the_sources():
    scene = Scene([_view("a", [1, 2, 3]), _view("b", [0, 2]), _view("c", [1, 3, 0]), _view("d", [2, 1])])
    sub = heldout.scene_without(scene, 1)
    assert [v.name for v in sub.views] == ["a", "c", "d"] and sub.meta["held_out"] == "b"
    assert [v.sources for v in sub.views] == [[1, 2], [2, 0], [1]]
    assert all(len(v.scores) == len(v.sources) for v in sub.views)


def test_render_hides_the_points_behind_a_nearer_surface():
    view = _view("a", [])
    # a front square (z = 0, red) with a hole-free grid, and a larger back plane (z = 2, blue) behind it
    g = np.linspace(-1, 1, 161)
    front = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    back = np.stack(np.meshgrid(np.linspace(-4, 4, 321), np.linspace(-3, 3, 241)), -1).reshape(-1, 2)
    pts = np.concatenate([np.c_[front, np.zeros(len(front))], np.c_[back, np.full(len(back), 2.0)]])
    cols = np.concatenate([np.tile([255.0, 0, 0], (len(front), 1)), np.tile([0, 0, 255.0], (len(back), 1))])
    img, covered = heldout.render(pts, cols, view, 48, 64, occlusion=2)
    assert covered.mean() > 0.9  # all but a band of `occlusion` px around the front square (observed 0.93)
    centre = img[20:28, 28:36].reshape(-1, 3)  # inside the front square's image (±1 at depth 5)
    assert (centre[:, 0] == 255).all() and (centre[:, 2] == 0).all()  # no blue shows through
    assert (img[2, 2] == [0, 0, 255]).all()  # the back plane where nothing is in front
