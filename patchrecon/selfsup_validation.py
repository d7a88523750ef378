"""The adaptation's own validation: how much of a few views fusion's consistency test confirms.

``Validation(conf, ws, scene)`` picks ``selfsup.val_views`` views (evenly spread), each with up to
``VAL_SOURCES`` of its sources, and prepares their inputs once at the longest side
``selfsup.val_image_size`` (0: the depth stage's size). Calling it with a network gives the share of
the validation views' pixels that ``selfsup.val_min_views`` sources confirm (``fusion.validated_depth``,
fixed N2, the depth stage's precision, no confidence threshold: only geometric agreement counts),
after the depth stage's planes pass and refinement (``selfsup.val_complete``): the check judges the
depth the run delivers, not the network's raw maps.

Why: held-out seed 931 (8 presets, 8 views 320×240), 40 steps of 128×160 with a pseudo-label round,
start vs adapted weights, against the change of the GT share within 1 %: the raw maps at 160 px
(the former check) rose by +0.068 on facade (GT −0.004) and fell by −0.022 on weak (GT +0.082); the
completed maps at 160 px rose on all 8; the completed maps at the depth's 320 px, 3 views, rose by
≥ 0.002 (``MIN_GAIN``) on 5 scenes (GT +0.082, +0.025, +0.001, −0.002, −0.001) and by less, or fell,
on the other 3 (GT −0.004, −0.005, −0.001). Keeping the adaptation only where the check rose gives
+0.013 within 1 % over the 8 scenes (all kept: +0.012), with no scene below −0.002.

``EarlyStop`` turns the checks into decisions: keep going, stop (no gain in ``patience`` checks),
or discard (the first check is no better than the start weights). With ``selfsup.val_sfm_guard`` a
check is a gain only if the same maps also meet the scene's SfM points (``sfm_agreement``) no worse
than the start weights' maps did, less ``SFM_TOLERANCE``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from .config import PipelineConfig
from .fusion import MapStore, validated_depth
from .log import logger
from .scene import Scene
from .workspace import Workspace

VAL_SOURCES = 3
"""Sources per validation view (N2 ≤ this)."""
MIN_GAIN = 0.002
"""A check must beat the best share so far by this much (0.2 % of the pixels) to count as a gain."""
SFM_TOLERANCE = 0.002
"""With the SfM guard: how far below the start weights' SfM agreement a check may fall and still gain."""
SFM_WITHIN = 0.01
"""An SfM observation agrees when the depth map is within this fraction of the point's depth."""


class _Maps(MapStore):
    """A MapStore over depth maps held in memory (no confidence: all ones)."""

    def __init__(self, ws: Workspace, scene: Scene, maps: dict[int, np.ndarray]) -> None:
        super().__init__(ws, scene, capacity=len(maps) + 2)
        self.maps = maps

    def has_depth(self, i: int) -> bool:
        return i in self.maps

    def depth(self, i: int) -> np.ndarray:
        return self.maps[i]

    def confidence(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        return np.ones(shape, np.float32)


class Validation:
    """Confirmed share of the validation views with a given network (module docstring)."""

    def __init__(self, conf: PipelineConfig, ws: Workspace, scene: Scene) -> None:
        from . import depth as dp
        from .selfsup import eval_items

        sc = conf.selfsup
        self.ws, self.scene = ws, scene
        dp.fill_sources(scene, max(conf.depth.num_views - 1, VAL_SOURCES))
        dconf = dataclasses.replace(conf.depth, max_image_size=sc.val_image_size or conf.depth.max_image_size)
        self.fconf = dataclasses.replace(conf.fusion, min_consistent_views=max(1, sc.val_min_views),
                                         merge=False, conf_threshold=0.0)
        refs = eval_items(len(scene), sc.val_views)
        self.sources = {i: [s for s in scene.views[i].sources if s != i][:VAL_SOURCES] for i in refs}
        self.bf16 = conf.depth.bf16
        self.complete, self.completion = sc.val_complete, conf.fusion
        self.planes, self.refine = conf.depth.planes, conf.depth.refine
        self.inputs, fallback = {}, dp.scene_range(scene)
        for i in sorted(set(refs) | {s for ss in self.sources.values() for s in ss}):
            try:
                self.inputs[i] = dp.view_inputs(ws, scene, i, dconf, fallback)
            except dp.UnusableView as e:
                logger.info(f"validation: skipping {e}")
        self.sources = {i: [s for s in ss if s in self.inputs] for i, ss in self.sources.items()
                        if i in self.inputs}
        # the depth stage's choice for the scene (else a check at 640×480 compiles what the stage avoids)
        self.compiled = dp.scene_uses_compiled_kernels(conf.model, dconf, scene.views)
        self.guard = sc.val_sfm_guard
        self.last_sfm = float("nan")
        self._points: dict | None = None

    def _completed(self, store: _Maps, maps: dict[int, np.ndarray]) -> _Maps:
        """The maps after the depth stage's last pass (planes, sky, refinement; ``selfsup.val_complete``),
        each view's from the network maps of those of its sources the validation holds."""
        from .planes import complete_views

        done = complete_views(store, list(maps), self.completion, self.planes, self.refine)
        return _Maps(self.ws, self.scene, {i: done[i][0] if i in done else d for i, d in maps.items()})

    @torch.no_grad()
    def __call__(self, model: torch.nn.Module, device: torch.device) -> float:
        """Share (0–1) of the validation views' pixels confirmed; the network is left in eval mode."""
        from . import depth as dp
        from .models import fasttaps
        from .runtime import bf16_supported

        model.eval()
        fasttaps.set_enabled(self.compiled)
        maps, bf16 = {}, self.bf16 and bf16_supported(device)
        for i, inp in self.inputs.items():
            d, c = dp.predict(model, inp, device, bf16)
            dp.drop_out_of_range(d, c, inp.bounds)
            maps[i] = d
        store = _Maps(self.ws, self.scene, maps)
        if self.complete:
            store = self._completed(store, maps)
        kept = total = 0
        for i, sources in self.sources.items():
            d, _ = validated_depth(store, i, sources, self.fconf)
            kept, total = kept + int((d > 0).sum()), total + d.size
        if self.guard:
            self.last_sfm = self.sfm_agreement(store.maps)
        return kept / max(total, 1)

    def sfm_agreement(self, maps: dict[int, np.ndarray]) -> float:
        """Share of the SfM observations in the validation's views (references and sources, maps
        (H, W) at the validation's size) whose depth the map meets within ``SFM_WITHIN``; nan without
        SfM points."""
        from .pseudo import sfm_labels

        if self._points is None:
            self._points = sfm_labels(self.ws, self.scene, {i: d.shape[:2] for i, d in maps.items()})
        hits = [p.agreement(maps[i], SFM_WITHIN)[0] for i, p in self._points.items()]
        total = sum(len(h) for h in hits)
        return sum(int(h.sum()) for h in hits) / total if total else float("nan")


@dataclass
class EarlyStop:
    """Decisions from successive validation scores (higher is better); ``before``: the start weights'."""

    before: float
    patience: int = 2
    best: float = float("nan")
    best_step: int = 0
    bad: int = 0
    history: list[list[float]] = field(default_factory=list)
    """[step, score] of every check, the start weights' (step 0) first."""
    sfm_before: float = float("nan")
    """The start weights' SfM agreement (the guard; nan: no guard)."""
    sfm_history: list[list[float]] = field(default_factory=list)
    """[step, SfM agreement] of every guarded check."""

    def __post_init__(self) -> None:
        if not self.history:
            self.best, self.history = self.before, [[0, self.before]]

    def update(self, step: int, score: float, sfm: float = float("nan")) -> str:
        """'better' (new best: keep these weights), 'go' (no gain yet), 'stop' (``patience`` checks
        without gain) or 'discard' (the first check is no better than the start weights). With the
        guard (``sfm_before`` and ``sfm`` set) a score gains only if ``sfm`` ≥ ``sfm_before`` −
        ``SFM_TOLERANCE``.

        Example:
            >>> e = EarlyStop(0.30, patience=2)
            >>> [e.update(s, v) for s, v in [(10, 0.35), (20, 0.36), (30, 0.359), (40, 0.36)]]
            ['better', 'better', 'go', 'stop']
            >>> e.best_step, EarlyStop(0.30).update(10, 0.30)
            (20, 'discard')
            >>> EarlyStop(0.30, sfm_before=0.72).update(10, 0.35, sfm=0.71)  # consistent, not right
            'discard'
        """
        first = len(self.history) == 1
        self.history.append([step, round(score, 5)])
        guarded = np.isfinite(self.sfm_before) and np.isfinite(sfm)
        if guarded:
            self.sfm_history.append([step, round(sfm, 5)])
        if score >= self.best + MIN_GAIN and not (guarded and sfm < self.sfm_before - SFM_TOLERANCE):
            self.best, self.best_step, self.bad = score, step, 0
            return "better"
        if first:
            return "discard"
        self.bad += 1
        return "stop" if self.bad >= self.patience else "go"

    def state(self) -> dict:
        return dataclasses.asdict(self)
