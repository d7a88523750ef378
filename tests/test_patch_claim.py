"""The paper's claim before training: on a plane sweep around the true depth, the 3×3 patch cost
picks a hypothesis within 2 % of the truth at least as often as the pixel cost where the texture
amplitude is comparable to the noise; on a uniform surface neither beats chance.
(The whole table, m = 1/3/5 and more amplitudes and noise levels: ``pipelines/patch_claim.py``.)"""

from __future__ import annotations

import pytest
import torch

from patchrecon.losses.sweep import plane_views, sweep_accuracy

torch.set_num_threads(2)
CHANCE = 4 / 32  # 32 planes over ±15 %: 4 of them lie within ±2 %


@pytest.fixture(scope="module")
def table():
    """(surface, A, σ) → (pixel share, 3×3 patch share) on 80×60 views (4 sources)."""
    out = {}
    keys = [("fronto", 0.01, 0.02), ("slanted", 0.02, 0.02), ("fronto", 0.0, 0.02), ("fronto", 0.1, 0.005)]
    for key in keys:
        v = plane_views(*key, width=80, height=60, focal=100.0, seed=1).torch()
        out[key] = tuple(sweep_accuracy(v, m) for m in (1, 3))
        print(key, f"pixel {out[key][0]:.3f}  patch3 {out[key][1]:.3f}")
    return out


@pytest.mark.parametrize("key", [("fronto", 0.01, 0.02), ("slanted", 0.02, 0.02)])
def test_patch_cost_at_least_as_good_where_amplitude_is_comparable_to_noise(table, key):
    pixel, patch = table[key]  # A/σ = 0.5 and 1
    assert patch >= pixel
    assert patch > CHANCE + 0.15  # and clearly above chance


def test_neither_cost_works_on_a_uniform_surface(table):
    pixel, patch = table[("fronto", 0.0, 0.02)]
    assert pixel < CHANCE + 0.05 and patch < CHANCE + 0.05  # (subpixel interpolation bias can push it below)


def test_both_costs_work_on_strong_texture(table):
    pixel, patch = table[("fronto", 0.1, 0.005)]
    assert pixel > 0.85 and patch > 0.95
