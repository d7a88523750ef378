"""Photometric refinement (patchrecon.refine): depths 1.5 % off on a textured plane come back to it;
flat and fixed pixels keep theirs."""

import numpy as np

from patchrecon.config import RefineConfig
from patchrecon.refine import refine_view

from .test_planes import _pair


def test_refinement_finds_the_textured_plane_and_leaves_the_rest():
    store, truth = _pair(at_infinity=False, baseline=1.5, period=2.5)  # 1 % of the depth: 0.24 px
    h, w = truth.shape
    start = np.full((h, w), 5.0 * 1.015, np.float32)
    fixed = np.zeros((h, w), bool)
    fixed[:, :10] = True
    # min_gain 0: 1.5 % is a 0.36 px shift here, the NCC gains less than the default 0.05
    out, n = refine_view(store, 0, [1], start, fixed, RefineConfig(min_gain=0.0))
    inner = np.zeros((h, w), bool)
    inner[8:-8, 20:-20] = True  # seen by the source, away from the patch borders
    err = np.abs(out / 5.0 - 1)
    assert n > 0.5 * inner.sum()
    # all started 1.5 % off; measured: median 0.03 %, 92 % within 0.5 % (the rest unseen by the source)
    assert np.median(err[inner]) < 0.001 and (err[inner] < 0.005).mean() > 0.9
    assert np.array_equal(out[fixed], start[fixed])


def test_flat_photo_keeps_its_depth():
    store, truth = _pair(at_infinity=False)
    store._imgs = [np.full_like(store._imgs[0], 128), np.full_like(store._imgs[1], 128)]
    start = np.full(truth.shape, 5.1, np.float32)
    out, n = refine_view(store, 0, [1], start, np.zeros(truth.shape, bool), RefineConfig())
    assert n == 0 and np.array_equal(out, start)
