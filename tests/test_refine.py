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


def test_offsets_scaled_to_the_map_width_mend_a_wider_block_in_one_round():
    store, truth = _pair(at_infinity=False, baseline=1.5, period=2.5)  # an 80 px wide map
    start = truth.copy()
    start[22:38, 32:48] *= 1.08  # 16 × 16 px, 8 % off: a 4 px offset mends its rim alone in one round
    centre = np.zeros(truth.shape, bool)
    centre[26:34, 36:44] = True
    fixed = np.zeros(truth.shape, bool)
    conf = RefineConfig(steps=2, rounds=1, propagate=(4,))
    plain, _, _ = refine_view(store, 0, [1], start, fixed, conf)
    scaled, _, _ = refine_view(store, 0, [1], start, fixed, dataclasses.replace(conf, propagate_width=20))
    err = lambda d: np.abs(d[centre] / 5.0 - 1)  # noqa: E731
    # the offsets are for a 20 px map: 16 px on this one, which reach the block's centre from outside
    assert np.median(err(plain)) > 0.06
    assert np.median(err(scaled)) < 0.002 and (err(scaled) < 0.005).mean() > 0.9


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


def test_the_cost_on_the_refined_pixels_is_the_whole_maps_cost_there():
    """The Scorer samples the source only on the refined pixels' patches; at those pixels its cost
    is what the whole map gives (1 − NCC of the warped source, mean of the sources)."""
    import cv2

    from patchrecon.planes import warp_source
    from patchrecon.refine import Scorer, patch_stats

    store, truth = _pair(at_infinity=False, baseline=1.5, period=2.5)
    h, w = truth.shape
    todo = np.zeros((h, w), bool)
    todo[5:30, 3:25] = True  # a block at the border: the reflected patch pixels are in the support
    todo[40:, 50:] = True
    conf = RefineConfig(window=7)
    scorer = Scorer(store, 0, [1], todo, conf, patch_stats(store.grey(0), conf.window))
    assert todo.sum() == len(scorer.todo) < len(scorer.support) < h * w
    depth = truth * np.float32(1.004)

    def box(x):
        return cv2.boxFilter(x, -1, (7, 7), borderType=cv2.BORDER_REFLECT)

    ref = store.grey(0)
    src, inside = warp_source(store, 0, 1, depth)
    mean, ref_mean = box(src), box(ref)
    ncc = (box(ref * src) - ref_mean * mean) / np.sqrt(np.maximum(
        (box(ref * ref) - ref_mean ** 2) * (box(src * src) - mean ** 2), 1e-6))
    whole = np.where(inside, 1 - ncc, 2.0)[todo]
    part = scorer.cost(scorer.at_support(depth))
    assert part.shape == whole.shape and (whole < 2).mean() > 0.5
    assert np.abs(part - whole).max() < 1e-4
