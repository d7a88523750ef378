"""How much self-supervision a scene is worth: the rule `run` sizes the adaptation with.

``size_adaptation`` is the rule (pure numbers in, a ``Plan`` out); ``plan_for`` feeds it the scene's
view count and image size and the estimated seconds of one depth view (``estimated_view_time``:
``DEPTH_S_PER_MPIX_VIEW``, measured here), and keeps every field the user set away from its default.
Timing a depth view instead (``time_depth_view``) cost 13 s on the scene below (the process's
kernel compilation and two views, as much as its whole depth stage), so it is not the default; the
planned steps hardly depend on the machine anyway: the budget and a step both scale with the depth
time, only fusion's share does not.

Measured with ``pipelines/bench_sizing.py`` (stop 39: 2-core AMD EPYC, AVX2, fp32, tcmalloc, 2 threads,
shipped network, N1 = 5, 4 training sources; the depth stage's figures from each workspace's default
`run`), per view of the depth stage:

| scene | depth stage | planes pass | fusion | a check (4 views) | a step 160×128 / 320×256 |
|---|---|---|---|---|---|
| weak, 8 views 320×240 | 0.88 s | 0.61 s | 0.27 s | 3.9 s | 1.02 s / – (288×224: 3.5 s) |
| templeSR, 13 views 640×480 | 2.72 s | 1.02 s | 0.46 s | 11.5 s | 1.09–1.14 s / 4.37 s |
| rich, 30 views 640×480 | 1.96–2.17 s | 1.84 s | 0.80 s | 13.7 s | 1.16–1.30 s / 5.01 s |

The constants below are their round middles (at 640×480 the estimated rest of `run` is within 10 % of
the measured one on both scenes; at 320×240 it is 35 % short, where a view's fixed costs weigh more).
Until this stop they dated from an older, slower depth stage on the AVX-512-bf16 machine (a depth view
2.0 s at 320×240 in bf16, a 128×160 step 7.8 s): they put the rest of a templeSR run at 116 s and
a check at 58 s (measured 55 s and 10 s), and a step at 6.4 s (1.1 s), so no scene adapted.
Now the 30-view scene's budget buys ~16 steps (it bought 5), fewer than ``selfsup.min_steps`` (40:
fewer did not pay there, see its docstring), so it is still skipped; a scene of 48 or more such views
adapts. The 13- and 8-view ones get no step: their checks alone cost more than a third of the rest.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from functools import partial as bind

from .config import PipelineConfig, SelfSupConfig
from .errors import PatchreconError
from .log import logger
from .selfsup_validation import VAL_SOURCES
from .workspace import Workspace

DEPTH_S_PER_MPIX_VIEW = 1.6
"""The depth stage's seconds (the network's pass: inputs, inference, maps written) per megapixel per
view of the N1 group (measured: 1.77 templeSR and 1.41 for 30 views, both 640×480; 2.28 at 320×240)."""
STEP_COST = 3.5
"""Seconds of one training pixel-view (2 groups × (1 + sources) views per step, forward + backward,
fp32) per second of one pixel-view of the depth stage (measured: templeSR 2.8–3.2 over the five
crops, 30 views 640×480 4.0–5.0, 320×240 2.2–2.4)."""
FUSE_S_PER_MPIX = 2.0
"""Fusion seconds per megapixel of depth map (measured: templeSR 1.48, 30 views 640×480 2.60, 8 views
320×240 3.47)."""
STEPS_PER_VIEW = 5
"""Planned steps per view (8 views → 40 steps: the steps of the measured gains in the model card)."""
MAX_STEPS = 300
CROPS = ((256, 320), (224, 288), (192, 256), (160, 224), (128, 160))
"""Crop (height, width) candidates, largest first; the first that fits the images and lets the
planned steps fit the budget is taken (else the smallest)."""
COMPLETED_VIEW = 1.6
"""Seconds of a depth view with the planes pass (and refinement, refit) per second of the network's
pass alone: a view of the rest of `run`, a completed pseudo-label (measured: templeSR 1.37, 30 views
640×480 1.85, 8 views 320×240 1.70)."""
CHECK_VIEW = 1.4
"""Seconds of a validation check per view it holds (the completed depth of a view and its
``VAL_SOURCES`` sources at N1 = 4, fusion's test of the first) per second of the depth stage's view,
with the depth stage's choice of kernels (measured: templeSR 1.05, 30 views 640×480 1.74, 8 views
320×240 1.12; with the compiled kernels, which those scenes' depth stages do not use: 0.93 and 1.37)."""
CHECKS = 1
"""Validations over the planned steps when ``val_every`` is 0: one, after the last step (keep the
adaptation or the start weights), since a check is a completed depth pass of its views."""


@dataclass
class Plan:
    """The adaptation `run` does on a scene (``skip`` non-empty: none, and why)."""

    steps: int
    height: int
    width: int
    max_minutes: float
    """The steps' time (the adaptation's clock starts at its first step): the budget less the fixed passes."""
    val_every: int
    rest_s: float
    """Estimated seconds of depth + fusion."""
    budget_s: float
    step_s: float
    """Estimated seconds per step at the chosen crop."""
    skip: str = ""
    calibrate_s: float = 0.0
    """Seconds the sizing itself took (with ``time_depth_view``: the timed depth inference)."""
    pseudo_rounds: int = 0
    """Pseudo-label rounds, each one labelling pass over every view (0: photometric adaptation alone,
    as configured or because the passes did not fit the budget)."""


def check_every(steps: int) -> int:
    """Steps between validations: about ``CHECKS`` over ``steps``, at least 5.

    Example:
        >>> check_every(40), check_every(3), check_every(300)
        (40, 5, 300)
    """
    return max(5, math.ceil(steps / CHECKS))


def round_bounds(steps: int, rounds: int) -> list[tuple[int, int]]:
    """The [start, stop) steps of each round: ``steps`` split evenly (one round when rounds ≤ 0).

    Example:
        >>> round_bounds(10, 0), round_bounds(10, 2), round_bounds(5, 2)
        ([(0, 10)], [(0, 5), (5, 10)], [(0, 2), (2, 5)])
    """
    n = max(1, rounds)
    cuts = [round(steps * k / n) for k in range(n + 1)]
    return list(zip(cuts[:-1], cuts[1:], strict=True))


def adaptation_rounds(steps: int, pseudo_rounds: int, teacher: str = "start") -> list[tuple[int, int, bool]]:
    """The rounds of an adaptation: [start, stop) steps and whether the round trains on pseudo-labels.
    ``teacher`` 'start': ``pseudo_rounds`` labelled rounds; 'adapted': a photometric round first, then
    the labelled ones (the steps are split over them all).

    Example:
        >>> adaptation_rounds(40, 0), adaptation_rounds(40, 1), adaptation_rounds(80, 1, "adapted")
        ([(0, 40, False)], [(0, 40, True)], [(0, 40, False), (40, 80, True)])
    """
    if teacher not in ("start", "adapted"):
        raise PatchreconError(f"selfsup.pseudo_teacher must be 'start' or 'adapted', got '{teacher}'")
    first = pseudo_rounds > 0 and teacher == "adapted"
    bounds = round_bounds(steps, pseudo_rounds + first)
    return [(a, b, pseudo_rounds > 0 and not (first and r == 0)) for r, (a, b) in enumerate(bounds)]


def rest_per_view(view_s: float, depth_px: int) -> float:
    """Seconds of the rest of `run` per view: its depth (``view_s``), planes pass and fusion."""
    return COMPLETED_VIEW * view_s + FUSE_S_PER_MPIX * depth_px / 1e6


def crop_fits(image_hw: tuple[int, int], crop: tuple[int, int]) -> bool:
    return crop[0] <= image_hw[0] and crop[1] <= image_hw[1]


def size_adaptation(n_views: int, image_hw: tuple[int, int], view_s: float, depth_px: int,
                    n1: int = 5, sources: int = 4, share: float = 1 / 3, min_steps: int = 40,
                    val_views: int = 0, label_passes: int = 0, rounds: int = 1,
                    crops: tuple[tuple[int, int], ...] = CROPS) -> Plan:
    """The rule: ``n_views`` views whose adaptation images are ``image_hw`` (h, w), one depth view
    of ``depth_px`` pixels with ``n1`` views taking ``view_s`` seconds.

    rest = n_views · (COMPLETED_VIEW · view_s + FUSE_S_PER_MPIX · depth_px / 1e6) (the network's pass,
    the planes pass, fusion); budget = share · rest; steps = clip(STEPS_PER_VIEW · n_views, min_steps,
    MAX_STEPS) on the largest crop of ``crops`` inside the images whose steps fit (step = STEP_COST ·
    view_s · 2(1 + sources) · crop px / (n1 · depth_px)), else the steps the smallest crop affords;
    fewer than ``min_steps`` → ``skip``. The budget first pays the fixed passes: the validation's
    checks (start weights, the end of each of ``rounds``) of ``val_views`` views and their sources,
    ``CHECK_VIEW`` · ``view_s`` a view held, and ``label_passes`` pseudo-labelling passes over every
    view, each a completed depth view (``COMPLETED_VIEW`` · ``view_s``). The plan's ``pseudo_rounds``
    is ``label_passes``.

    Example:
        >>> p = size_adaptation(8, (240, 320), 0.6, 320 * 240)
        >>> p.skip != "", round(p.rest_s, 1), round(p.budget_s, 1)
        (True, 8.9, 3.0)
        >>> p = size_adaptation(100, (480, 640), 2.5, 640 * 480)
        >>> p.skip, p.steps, (p.height, p.width), p.val_every
        ('', 131, (128, 160), 131)
        >>> size_adaptation(100, (480, 640), 2.5, 640 * 480, val_views=1).steps  # two checks of 4 views
        107
        >>> size_adaptation(100, (480, 640), 2.5, 640 * 480, val_views=1, rounds=2).steps  # and a third
        95
    """
    rest = n_views * rest_per_view(view_s, depth_px)
    budget = share * rest
    checked = min(n_views, val_views * (1 + VAL_SOURCES))
    fixed = view_s * (CHECK_VIEW * (1 + max(rounds, 1)) * checked + COMPLETED_VIEW * label_passes * n_views)
    want = min(MAX_STEPS, max(min_steps, STEPS_PER_VIEW * n_views))
    fitting = [c for c in crops if crop_fits(image_hw, c)] or [crops[-1]]

    def step_s(crop: tuple[int, int]) -> float:
        return STEP_COST * view_s * 2 * (1 + sources) * crop[0] * crop[1] / (n1 * max(depth_px, 1))

    left = max(budget - fixed, 0.0)
    crop = next((c for c in fitting if want * step_s(c) <= left), fitting[-1])
    steps = min(want, int(left // step_s(crop)))
    plan = Plan(steps, crop[0], crop[1], left / 60, check_every(steps), rest, budget, step_s(crop),
                pseudo_rounds=label_passes)
    if steps < min_steps:
        passes = f" after ~{fixed:.0f} s of validation and labelling" if fixed > 0 else ""
        plan.skip = (f"{budget:.0f} s (≤ {share:.2g} of the ~{rest:.0f} s of depth + fusion) buys{passes} "
                     f"{steps} steps of ~{step_s(crop):.1f} s, fewer than selfsup.min_steps = {min_steps}")
    return plan


def explicit(sc: SelfSupConfig, *names: str) -> bool:
    """Any of the fields ``names`` set away from its default."""
    default = SelfSupConfig()
    return any(getattr(sc, n) != getattr(default, n) for n in names)


def time_depth_view(conf: PipelineConfig, ws: Workspace) -> tuple[float, int]:
    """(seconds, pixels) of the depth of view 0 as the depth stage runs it (its size, N1, bf16,
    start weights): the second of two calls. The first pays the process's one-off warm-up (kernel
    compilation: 10–20 s here, once per process, so the depth stage then does not pay it again)."""
    from . import depth as dp
    from .runtime import bf16_supported, load_weights, setup_device
    from .scene import Scene

    scene = Scene.from_json(ws.scene_json)
    dp.fill_sources(scene, conf.depth.num_views - 1)
    dp.scene_uses_compiled_kernels(conf.model, conf.depth, scene.views)  # the stage's kernels
    device = setup_device(conf.depth.device)
    model = load_weights(conf.selfsup.weights, conf.model, ws.checkpoints).model.to(device).eval()
    inp = dp.view_inputs(ws, scene, 0, conf.depth, dp.scene_range(scene))
    bf16 = conf.depth.bf16 and bf16_supported(device)
    dp.predict(model, inp, device, bf16)
    t0 = time.perf_counter()
    dp.predict(model, inp, device, bf16)
    return time.perf_counter() - t0, inp.size[0] * inp.size[1]


def estimated_view_time(conf: PipelineConfig, ws: Workspace) -> tuple[float, int]:
    """(seconds, pixels) of the depth of view 0 at the depth stage's size, from ``DEPTH_S_PER_MPIX_VIEW``."""
    from .depth import depth_size
    from .scene import Scene

    h, w = depth_size(Scene.from_json(ws.scene_json).views[0], conf.depth.max_image_size)
    return DEPTH_S_PER_MPIX_VIEW * h * w / 1e6 * max(2, conf.depth.num_views), h * w


def image_size(conf: PipelineConfig, ws: Workspace) -> tuple[int, tuple[int, int]]:
    """(view count, (h, w) of view 0 resized to ``selfsup.max_image_size``)."""
    from .data import resize_scale
    from .scene import Scene

    views = Scene.from_json(ws.scene_json).views
    v = views[0]
    s = resize_scale(v.width, v.height, conf.selfsup.max_image_size)
    return len(views), (int(v.height * s), int(v.width * s))


def plan_for(conf: PipelineConfig, ws: Workspace, view_time=estimated_view_time) -> Plan:
    """The plan for this workspace, with the fields the user set kept (``SelfSupConfig.auto_size``)."""
    sc = conf.selfsup
    n, hw = image_size(conf, ws)
    if explicit(sc, "steps"):  # the user's step count: their (or the default) time cap, no skip
        crop = (sc.height, sc.width) if explicit(sc, "height", "width") else \
            next((c for c in CROPS if crop_fits(hw, c)), CROPS[-1])
        return Plan(sc.steps, *crop, sc.max_minutes, sc.val_every or check_every(sc.steps), 0.0,
                    60 * sc.max_minutes, 0.0, pseudo_rounds=sc.pseudo_rounds)
    t0 = time.perf_counter()
    view_s, px = view_time(conf, ws)
    calibrate_s = time.perf_counter() - t0
    share = sc.budget_share
    if explicit(sc, "max_minutes"):  # the user's time: share of nothing, all of theirs
        share = 60 * sc.max_minutes / max(n * rest_per_view(view_s, px), 1e-9)
    crops = ((sc.height, sc.width),) if explicit(sc, "height", "width") else CROPS  # the user's crop
    size = bind(size_adaptation, n, hw, view_s, px, conf.depth.num_views, conf.train.num_sources, share,
                sc.min_steps, sc.val_views, crops=crops)
    rounds = len(adaptation_rounds(sc.steps, max(sc.pseudo_rounds, 0), sc.pseudo_teacher))
    plan = size(max(sc.pseudo_rounds, 0), rounds)
    if plan.skip and sc.pseudo_rounds > 0:  # the labelling passes do not fit: photometric alone, if that does
        plain = size(0)
        if not plain.skip:
            logger.info(f"self-supervision without pseudo-labels: with their labelling, {plan.skip}")
            plan = plain
    plan.val_every, plan.calibrate_s = sc.val_every or plan.val_every, calibrate_s
    return plan


def apply(plan: Plan, sc: SelfSupConfig) -> SelfSupConfig:
    """``sc`` with the plan's steps, crop, minutes, validation and pseudo-label rounds."""
    return dataclasses.replace(sc, steps=plan.steps, height=plan.height, width=plan.width,
                               max_minutes=plan.max_minutes, val_every=plan.val_every, validate=True,
                               pseudo_rounds=plan.pseudo_rounds)
