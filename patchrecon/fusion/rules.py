"""How many agreeing sources a reference pixel needs (registry ``RULES``, ``FusionConfig.rule``).

A rule gets the round trips of every source for N reference pixels and returns which pixels are
kept and which sources agree with each (their depths, colours and normals are averaged in).

- ``fixed``: the paper's N2 — at least ``min_consistent_views`` sources agree, everywhere.
- ``visibility`` (default): N2 follows how many sources *see* the point (in front, inside the image
  and the depth range, not hidden behind the source's own depth, at a triangulation angle of at most
  ``adaptive_seen_angle``): need = clip(ceil(adaptive_share · seen), adaptive_min, adaptive_max).
  With the defaults (0.3, 2, 4; 40°): six or fewer sources that see it → 2 (a sparse ring), 7–10 → 3,
  11+ → 4 (the paper's N2). Sources at wider angles see the point but rarely confirm it
  (foreshortening): counting them raised N2 on orbits for nothing. Optionally (``adaptive_angle``)
  each agreeing source counts min(1, angle / adaptive_angle) of a view; at least ``adaptive_min``
  sources agree, and no pixel needs more support than its seen sources can give.
  Measured held out (seed 951, 9 synthetic presets): F@2 at the best fixed N2 on the orbit presets,
  0.013–0.014 below N2 = 4 on the facades (the rule without the seen angle at 0.25: 0.016–0.018);
  real scenes, default run's depth maps: templeSR 115k → 120k points (inside the silhouettes 0.795 →
  0.801), dinoSR 22k → 43k (0.708 → 0.794), Sceaux 1.39M → 1.50M (ground coverage 0.414 → 0.409).
- ``dynamic`` (D2HC-RMVSNet / Vis-MVSNet style): n agreeing sources suffice when they agree within
  n / adaptive_max of both thresholds, for some n in [adaptive_min, adaptive_max] — two views must
  agree tightly, four may agree loosely.

``--min-consistent-views N`` (``min_consistent_views > 0``) selects ``fixed`` with that N2.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..config import FusionConfig
from ..errors import PatchreconError
from .geometry import RoundTrip

Rule = Callable[[list[RoundTrip], FusionConfig], tuple[np.ndarray, np.ndarray]]
"""(round trips of S sources over N pixels, config) → (keep (N,) bool, agree (S, N) bool)."""


def _good(trips: list[RoundTrip]) -> np.ndarray:
    return np.stack([t.good for t in trips])


def fixed(trips: list[RoundTrip], conf: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    agree = _good(trips)
    return agree.sum(0) >= max(conf.min_consistent_views, 1), agree


def needed_views(seen: np.ndarray, conf: FusionConfig) -> np.ndarray:
    """(N,) int: agreeing sources needed by pixels seen by ``seen`` (N,) sources (visibility rule).

    Example:
        >>> needed_views(np.array([1, 3, 5, 6, 7, 9, 10, 20]), FusionConfig(adaptive_share=0.4)).tolist()
        [2, 2, 2, 3, 3, 4, 4, 4]
        >>> needed_views(np.array([2, 8, 9, 12, 13]), FusionConfig(adaptive_share=0.25)).tolist()
        [2, 2, 3, 3, 4]
    """
    need = np.ceil(conf.adaptive_share * seen - 1e-6).astype(np.int64)
    return np.clip(need, conf.adaptive_min, conf.adaptive_max)


def visibility(trips: list[RoundTrip], conf: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    agree = _good(trips)
    seen = seen_by(trips, agree, conf)
    w = weights(trips, conf)
    # a capture that offers only short baselines is not held to more evidence than it can give
    need = np.minimum(needed_views(seen.sum(0), conf), (w * seen).sum(0))
    keep = (agree.sum(0) >= conf.adaptive_min) & ((w * agree).sum(0) >= need - 1e-6)
    return keep, agree


def seen_by(trips: list[RoundTrip], agree: np.ndarray, conf: FusionConfig) -> np.ndarray:
    """(S, N) bool: the sources that see each point (or agree), those beyond ``adaptive_seen_angle``
    not counted (a source at a wide angle sees the point but is rarely able to confirm it)."""
    sees = np.stack([t.sees for t in trips]) | agree
    if conf.adaptive_seen_angle > 0 and trips[0].angle is not None:
        sees &= np.stack([t.angle for t in trips]) <= conf.adaptive_seen_angle
    return sees


def weights(trips: list[RoundTrip], conf: FusionConfig) -> np.ndarray:
    """(S, N) float: what each source's agreement counts, min(1, angle / adaptive_angle) (1 when 0)."""
    if conf.adaptive_angle <= 0 or trips[0].angle is None:
        return np.ones((len(trips), len(trips[0].good)))
    return np.minimum(np.stack([t.angle for t in trips]) / conf.adaptive_angle, 1.0)


def dynamic(trips: list[RoundTrip], conf: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    reproj = np.stack([t.reproj for t in trips])
    rel = np.stack([t.rel_depth for t in trips])
    n_max = conf.adaptive_max
    keep = np.zeros(reproj.shape[1], bool)
    agree = np.zeros(reproj.shape, bool)
    for n in range(conf.adaptive_min, n_max + 1):  # looser thresholds need more views
        level = (reproj < conf.max_reproj_error * n / n_max) & (rel < conf.max_depth_error * n / n_max)
        ok = level.sum(0) >= n
        agree[:, ok] = level[:, ok]  # the loosest level a pixel passes decides who is averaged in
        keep |= ok
    return keep, agree


RULES: dict[str, Rule] = {"fixed": fixed, "visibility": visibility, "dynamic": dynamic}


def get_rule(conf: FusionConfig) -> Rule:
    """The rule the config asks for: ``fixed`` whenever an explicit N2 is set."""
    if conf.min_consistent_views > 0:
        return fixed
    if conf.rule not in RULES:
        raise PatchreconError(f"unknown fusion rule '{conf.rule}' (choose from {', '.join(RULES)})")
    return RULES[conf.rule]


def min_views(conf: FusionConfig) -> int:
    """The fewest agreeing sources any pixel can be kept with under this config."""
    return conf.min_consistent_views if conf.min_consistent_views > 0 else conf.adaptive_min
