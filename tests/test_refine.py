"""Photometric refinement (patchrecon.refine): depths 1.5 % off on a textured plane come back to it;
flat and fixed pixels keep theirs."""

import dataclasses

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
    conf = RefineConfig(steps=8, propagate=(), rounds=1)  # the search alone, ±2 %
    out, n, photometric = refine_view(store, 0, [1], start, fixed, conf)
    assert photometric is None  # not asked for: no extra evaluation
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
    conf = RefineConfig(confidence=True)
    out, n, photometric = refine_view(store, 0, [1], start, np.zeros(truth.shape, bool), conf)
    assert n == 0 and np.array_equal(out, start) and (photometric == 1).all()


def test_propagation_mends_a_block_beyond_the_search_range():
    store, truth = _pair(at_infinity=False, baseline=1.5, period=2.5)
    start = truth.copy()
    start[24:36, 34:46] *= 1.08  # 8 % off: the search (±0.5 % a round) cannot walk there in 2 rounds
    block = np.zeros(truth.shape, bool)
    block[24:36, 34:46] = True
    fixed = np.zeros(truth.shape, bool)
    conf = RefineConfig(steps=2, rounds=2, propagate=())
    without, _, _ = refine_view(store, 0, [1], start, fixed, conf)
    mended, n, _ = refine_view(store, 0, [1], start, fixed, dataclasses.replace(conf, propagate=(4, 12)))
    err = lambda d: np.abs(d[block] / 5.0 - 1)  # noqa: E731
    # measured: without propagation the block stays near 8 % (median ≥ 0.07), with it 0.0 %
    assert np.median(err(without)) > 0.06
    assert np.median(err(mended)) < 0.002 and (err(mended) < 0.005).mean() > 0.95 and n >= block.sum()



def test_photometric_confidence_falls_with_the_depth_error():
    store, truth = _pair(at_infinity=False, baseline=1.5, period=2.5)
    inner = np.zeros(truth.shape, bool)
    inner[8:-8, 20:-20] = True
    medians = []
    for factor in (1.0, 1.05, 1.2):  # rounds=0: the confidence of the given depth, unrefined
        _, n, photometric = refine_view(store, 0, [1], truth * factor, np.zeros(truth.shape, bool),
                                        RefineConfig(rounds=0, confidence=True))
        assert n == 0
        medians.append(np.median(photometric[inner]))
    # measured: 1.000, 0.974, 0.570
    assert medians[0] > 0.99 and medians[0] > medians[1] > medians[2] and medians[2] < 0.7
