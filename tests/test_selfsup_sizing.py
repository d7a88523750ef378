"""Adaptation worth its minutes: the sizing rule, the budget cap, explicit settings kept, early stop on
validation with the best weights kept, the discard and skip paths (start weights, said once)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from patchrecon import pipeline, selfsup
from patchrecon import selfsup_sizing as sz
from patchrecon.config import PipelineConfig, SelfSupConfig
from patchrecon.scene import Scene
from patchrecon.selfsup_validation import EarlyStop, Validation
from patchrecon.workspace import Workspace
from tests.test_data import make_plane_scene, plane_depth
from tests.test_selfsup import _adapt_conf, _start, _weights_changed

torch.set_num_threads(1)


# -- the rule -----------------------------------------------------------------------------------


def test_a_small_scene_is_skipped_and_a_large_one_gets_steps_within_its_budget() -> None:
    small = sz.size_adaptation(8, (240, 320), 0.88, 320 * 240)  # the measured weak scene, this CPU
    assert small.skip and "min_steps" in small.skip and small.steps < 20
    per_view = sz.COMPLETED_VIEW * 0.88 + sz.FUSE_S_PER_MPIX * 0.0768  # depth, planes pass, fusion
    assert small.rest_s == pytest.approx(8 * per_view)
    assert small.budget_s == pytest.approx(small.rest_s / 3)
    large = sz.size_adaptation(100, (480, 640), 2.5, 640 * 480)
    assert not large.skip and 20 <= large.steps <= sz.MAX_STEPS
    assert large.steps * large.step_s <= large.budget_s <= large.rest_s / 3 + 1e-9  # the cap
    assert large.max_minutes == pytest.approx(large.budget_s / 60)
    assert large.val_every == sz.check_every(large.steps) == large.steps  # one check, after the last step
    checked = sz.size_adaptation(100, (480, 640), 2.5, 640 * 480, val_views=3)
    labelled = sz.size_adaptation(100, (480, 640), 2.5, 640 * 480, val_views=3, label_passes=1)
    fixed = sz.CHECK_VIEW * 2.5 * 2 * 3 * (1 + 3)  # two checks of 3 views + 3 sources each
    assert checked.steps * checked.step_s + fixed <= checked.budget_s and checked.steps < large.steps
    assert checked.max_minutes == pytest.approx((checked.budget_s - fixed) / 60)  # the steps' minutes
    assert checked.steps * checked.step_s + fixed + checked.step_s > checked.budget_s  # no step left out
    assert labelled.skip and "validation and labelling" in labelled.skip  # a pass over 100 views
    more = sz.size_adaptation(200, (480, 640), 2.5, 640 * 480)
    assert more.steps > large.steps  # more views: more budget, more steps


def test_the_measured_scenes_get_the_plans_their_timings_afford() -> None:
    """The figures of bench_sizing.py (module docstring): templeSR's 13 views 640×480 (2.72 s a depth
    view) afford no step after their two checks; 30 views 640×480 (2.17 s) afford ~16 steps of the
    smallest crop, fewer than min_steps (40), and the plan's time (steps + checks, as measured) stays
    within a third of the measured rest of that run (144 s); 60 such views afford min_steps."""
    temple = sz.size_adaptation(13, (478, 640), 2.72, 640 * 478, val_views=1)
    assert temple.skip and temple.steps < 20
    thirty = sz.size_adaptation(30, (480, 640), 2.17, 640 * 480, val_views=1)
    assert thirty.skip and 10 <= thirty.steps < 40 and (thirty.height, thirty.width) == (128, 160)
    measured = thirty.steps * 1.3 + 2 * 13.7  # a step and a check as timed on that scene
    assert measured <= 144 / 3 * 1.15  # within the third, less the model's spread
    sixty = sz.size_adaptation(60, (480, 640), 2.17, 640 * 480, val_views=1)
    assert not sixty.skip and sixty.steps >= 40


def test_steps_follow_the_views_and_the_crop_grows_with_the_budget_but_stays_inside_the_images() -> None:
    rich = sz.size_adaptation(10, (480, 640), 1.0, 640 * 480, share=100.0)  # budget to spare
    assert not rich.skip and rich.steps == 10 * sz.STEPS_PER_VIEW and (rich.height, rich.width) == (256, 320)
    few = sz.size_adaptation(2, (480, 640), 1.0, 640 * 480, share=100.0)
    assert few.steps == 40  # min_steps
    many = sz.size_adaptation(1000, (480, 640), 1.0, 640 * 480, share=100.0)
    assert many.steps == sz.MAX_STEPS
    small_images = sz.size_adaptation(10, (200, 300), 1.0, 300 * 200, share=100.0)
    assert (small_images.height, small_images.width) == (192, 256)
    tight = sz.size_adaptation(40, (480, 640), 1.0, 640 * 480, share=1.0)
    assert tight.height * tight.width < rich.height * rich.width
    assert tight.steps * tight.step_s <= tight.budget_s
    half = sz.size_adaptation(400, (480, 640), 8.0, 640 * 480, share=1 / 6)
    full = sz.size_adaptation(400, (480, 640), 8.0, 640 * 480, share=1 / 3)
    assert half.budget_s == pytest.approx(full.budget_s / 2) and half.steps < full.steps


def _timer(calls: list):
    def view_time(conf, ws):
        calls.append(1)
        return 8.0, 640 * 480
    return view_time


def test_plan_for_sizes_only_what_the_user_left_at_its_default(tmp_path: Path) -> None:
    ws = Workspace(make_plane_scene(tmp_path / "ws", n_views=4, width=80, height=64))
    conf, calls = PipelineConfig(), []
    conf.selfsup.max_image_size = 640
    plan = sz.plan_for(conf, ws, _timer(calls))
    assert calls and plan.skip and plan.budget_s == pytest.approx(plan.rest_s / 3)
    assert (plan.height, plan.width) == (128, 160)  # the images are 64x80: the smallest crop
    view_s, px = sz.estimated_view_time(conf, ws)  # the default: the measured constant, no inference
    assert px == 64 * 80 and view_s == pytest.approx(sz.DEPTH_S_PER_MPIX_VIEW * 64 * 80 / 1e6 * 5)
    conf.selfsup.max_minutes = 30.0  # explicit time: the budget is the user's
    plan = sz.plan_for(conf, ws, _timer(calls))
    assert plan.budget_s == pytest.approx(1800) and not plan.skip and plan.steps == 40
    conf.selfsup.steps, calls[:] = 7, []  # explicit steps: kept, no timing, no skip
    conf.selfsup.height, conf.selfsup.width = 64, 96
    plan = sz.plan_for(conf, ws, _timer(calls))
    assert (plan.steps, plan.height, plan.width, plan.max_minutes) == (7, 64, 96, 30.0) and not calls
    assert not plan.skip and plan.val_every == 7  # one check, after the last step
    sc = sz.apply(plan, SelfSupConfig())
    assert sc.validate and (sc.steps, sc.height, sc.width, sc.val_every) == (7, 64, 96, 7)


def test_an_explicit_crop_is_the_crop_the_steps_are_sized_for(tmp_path: Path) -> None:
    ws = Workspace(make_plane_scene(tmp_path / "ws", n_views=4, width=320, height=256))
    conf = PipelineConfig()
    conf.selfsup.pseudo_rounds = 0  # (the photometric budget: no labelling pass to pay first)
    conf.selfsup.max_minutes = 0.95  # 57 s: two checks (11.2 s) + 40 steps of 192×256 (1.12 s), not 224×288
    chosen = sz.plan_for(conf, ws, lambda c, w: (1.0, 640 * 480))
    assert not chosen.skip and chosen.steps == 40 and (chosen.height, chosen.width) == (192, 256)
    conf.selfsup.height, conf.selfsup.width = 224, 288  # 40 of its steps (1.47 s) overrun the budget
    mine = sz.plan_for(conf, ws, lambda c, w: (1.0, 640 * 480))
    assert (mine.height, mine.width) == (224, 288) and mine.step_s > chosen.step_s
    assert mine.steps == 31 and mine.skip and mine.steps * mine.step_s <= mine.budget_s


def test_the_demo_leaves_its_adaptation_to_the_sizing_which_skips_it_on_its_scene(tmp_path: Path) -> None:
    """`make demo` adapts as `run` would: not fixed steps (its 20 steps and their two completed checks
    cost 100 s of its 166 s on this CPU, and the check discarded them)."""
    from patchrecon.demo import DemoScene, demo_config

    conf, scene = demo_config(), DemoScene()
    assert conf.selfsup.auto_size and not sz.explicit(conf.selfsup, "steps", "max_minutes")
    ws = Workspace(make_plane_scene(tmp_path / "ws", n_views=scene.num_views, width=scene.width,
                                    height=scene.height))
    plan = sz.plan_for(conf, ws)
    assert plan.skip and "min_steps" in plan.skip
    assert plan.budget_s == pytest.approx(plan.rest_s / 3) and plan.budget_s < 30


# -- early stopping -------------------------------------------------------------------------------


def test_early_stop_on_a_plateau_keeps_the_best_and_discards_a_first_check_without_gain() -> None:
    e = EarlyStop(0.40, patience=2)
    scores = [0.45, 0.50, 0.52, 0.521, 0.519]  # a plateau after step 30
    verdicts = [e.update(10 * (k + 1), s) for k, s in enumerate(scores)]
    assert verdicts == ["better", "better", "better", "go", "stop"] and (e.best_step, e.best) == (30, 0.52)
    assert EarlyStop(0.40).update(10, 0.40) == "discard"
    assert EarlyStop(0.40).update(10, 0.30) == "discard"
    again = EarlyStop(**EarlyStop(0.4).state())  # the resumed state
    assert again.history == [[0, 0.4]] and again.best == 0.4


def test_the_sfm_guard_keeps_a_gain_only_where_the_sfm_points_do_not_fall() -> None:
    e = EarlyStop(0.40, patience=2, sfm_before=0.72)
    # a higher share whose SfM agreement fell by more than the tolerance is no gain; within it, it is
    assert [e.update(10, 0.45, 0.70), e.update(20, 0.46, 0.7185), e.update(30, 0.50, 0.73)] == \
        ["discard", "better", "better"]
    assert e.sfm_history == [[10, 0.7], [20, 0.7185], [30, 0.73]] and e.best_step == 30
    unguarded = EarlyStop(0.40)
    assert unguarded.update(10, 0.45, 0.10) == "better" and unguarded.sfm_history == []
    again = EarlyStop(**e.state())  # the resumed state keeps the guard
    assert again.sfm_before == 0.72 and again.update(40, 0.60, 0.60) == "go"


def test_the_validation_measures_its_maps_against_the_sfm_points(tmp_path) -> None:
    from patchrecon.pseudo import SfmPoints

    ws = Workspace(make_plane_scene(tmp_path / "ws", n_views=5, sources=True))
    conf = PipelineConfig()
    conf.selfsup.val_image_size, conf.selfsup.val_complete, conf.selfsup.val_sfm_guard = 0, False, True
    scene = Scene.from_json(ws.scene_json)
    val = Validation(conf, ws, scene)
    rng = np.random.default_rng(1)
    points = {}
    for i, inp in val.inputs.items():  # 50 exact points per view, as a sparse model would give
        h, w = inp.size
        v = scene.views[i]
        d = plane_depth(v.K, v.extrinsic, h, w)
        uv = np.stack([rng.integers(0, w, 50), rng.integers(0, h, 50)], 1)
        points[i] = SfmPoints(uv=uv, depth=d[uv[:, 1], uv[:, 0]], weight=np.ones(50))
    val._points = points

    class Scaled(torch.nn.Module):
        def __init__(self, factor: float) -> None:
            super().__init__()
            self.factor = factor

        def forward(self, images, K, E, lo, hi):
            h, w = images.shape[-2:]
            d = plane_depth(K[0, 0].double().numpy(), E[0, 0].double().numpy(), h, w) * self.factor
            d = torch.from_numpy(d).float()[None]
            return {"depth": d, "confidence": torch.ones_like(d)}

    val(Scaled(1.0), torch.device("cpu"))
    right = val.last_sfm
    val(Scaled(1.02), torch.device("cpu"))  # 2 % too far everywhere
    assert right > 0.95 and val.last_sfm < 0.05, (right, val.last_sfm)
    conf.selfsup.val_sfm_guard = False
    off = Validation(conf, ws, scene)
    off(Scaled(1.0), torch.device("cpu"))
    assert np.isnan(off.last_sfm)


def _plateau(scores: list[float], seen: list | None = None):
    """A Validation.__call__ returning ``scores`` one by one (the start weights' first); the weights
    it saw go into ``seen``."""
    it = iter(scores)

    def call(self, model, device):
        if seen is not None:
            seen.append({k: v.clone() for k, v in model.state_dict().items()})
        return next(it)
    return call


def _val_conf(steps: int, every: int, start: Path) -> PipelineConfig:
    conf = _adapt_conf(steps, start)
    conf.selfsup.validate, conf.selfsup.val_every, conf.selfsup.val_patience = True, every, 2
    conf.selfsup.eval_views = 1
    return conf


def test_selfsupervise_stops_on_a_validation_plateau_and_keeps_the_best_step(tmp_path, monkeypatch) -> None:
    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    start = _start(tmp_path / "start.pt")
    seen: list[dict] = []
    monkeypatch.setattr(Validation, "__call__", _plateau([0.2, 0.3, 0.4, 0.4, 0.4, 0.9, 0.9], seen))
    path = selfsup.main(_val_conf(10, 1, start), ws)
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    assert s["steps"] == 4 and s["stopped"] == "stop" and s["kept_step"] == 2, s  # not 10 steps
    assert [v[0] for v in s["validation"]] == [0, 1, 2, 3, 4] and "discarded" not in s
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["step"] == 2 and _weights_changed(path, start) > 1e-4

    def diff(a: dict, b: dict) -> float:
        return max(float((a[k].float() - b[k].float()).abs().max()) for k in a if a[k].is_floating_point())
    assert len(seen) == 5 and diff(ckpt["model"], seen[2]) == 0.0 and diff(ckpt["model"], seen[4]) > 0
    with open(ws / "logs" / "selfsup_log.csv") as f:
        assert len(f.readlines()) == 1 + 4
    assert not [p.name for p in (ws / "checkpoints").glob("adapting*.pt")]  # the best and partial files


def test_a_first_check_without_gain_discards_the_adaptation(tmp_path, monkeypatch) -> None:
    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    start = _start(tmp_path / "start.pt")
    monkeypatch.setattr(Validation, "__call__", _plateau([0.5, 0.45]))
    path = selfsup.main(_val_conf(12, 3, start), ws)
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    assert s["steps"] == 3 and s["stopped"] == "discard" and s["kept_step"] == 0
    assert "beat the start weights' 50.00%" in s["discarded"], s
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["discarded"] == s["discarded"] and _weights_changed(path, start) == 0.0


def test_the_minutes_are_the_steps_a_slow_start_check_does_not_eat_them(tmp_path, monkeypatch) -> None:
    """The time budget starts at the first step: a start weights' check that takes longer than the
    whole budget (0.5 s against 0.3 s) leaves the steps their time; before, the adaptation ended with
    0 steps (a 30-view scene: 52 s of setup and check against a 45 s plan)."""
    import time

    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    start = _start(tmp_path / "start.pt")
    scores = iter([0.2, 0.9])

    def slow_first(self, model, device):
        score = next(scores)
        if score == 0.2:
            time.sleep(0.5)
        return score
    monkeypatch.setattr(Validation, "__call__", slow_first)
    conf = _val_conf(3, 0, start)
    conf.selfsup.max_minutes = 0.005  # 0.3 s
    selfsup.main(conf, ws)
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    assert s["steps"] >= 1 and [v[1] for v in s["validation"]] == [0.2, 0.9], s


def test_the_confirmed_share_is_high_for_the_true_depth_and_low_for_a_wrong_one(tmp_path) -> None:
    ws = Workspace(make_plane_scene(tmp_path / "ws", n_views=5, sources=True))
    conf = PipelineConfig()
    conf.selfsup.val_image_size, conf.selfsup.val_views, conf.selfsup.val_complete = 0, 2, False
    val = Validation(conf, ws, Scene.from_json(ws.scene_json))
    assert len(val.sources) == 2 and all(len(s) >= 2 for s in val.sources.values())

    class Fake(torch.nn.Module):
        def __init__(self, noise: float) -> None:
            super().__init__()
            self.noise, self.rng = noise, np.random.default_rng(0)

        def forward(self, images, K, E, lo, hi):
            h, w = images.shape[-2:]
            d = plane_depth(K[0, 0].double().numpy(), E[0, 0].double().numpy(), h, w)
            d = d * (1 + self.noise * self.rng.standard_normal(d.shape))
            d = torch.from_numpy(np.clip(d, float(lo), float(hi))).float()[None]
            return {"depth": d, "confidence": torch.ones_like(d)}

    right, wrong = val(Fake(0.0), torch.device("cpu")), val(Fake(0.05), torch.device("cpu"))
    assert right > 0.8 and wrong < 0.3, (right, wrong)  # measured 0.93 / 0.06
    conf.selfsup.val_complete = True  # the depth stage's planes pass and refinement first
    completed = Validation(conf, ws, Scene.from_json(ws.scene_json))
    right, wrong = completed(Fake(0.0), torch.device("cpu")), completed(Fake(0.05), torch.device("cpu"))
    assert right > 0.6 and wrong < 0.3 and right > 4 * wrong, (right, wrong)  # measured 0.76 / 0.11


def test_the_validation_maps_take_the_depth_stage_s_size_unless_told(tmp_path) -> None:
    ws = Workspace(make_plane_scene(tmp_path / "ws", n_views=5, sources=True, width=160, height=128))
    conf = PipelineConfig()
    conf.depth.max_image_size = 96

    def sizes() -> set:
        return {inp.size for inp in Validation(conf, ws, Scene.from_json(ws.scene_json)).inputs.values()}

    assert conf.selfsup.val_image_size == 0 and sizes() == {(77, 96)}  # (h, w) of 128x160 at ≤ 96
    conf.selfsup.val_image_size = 64
    assert sizes() == {(51, 64)}


# -- the skip path in run -------------------------------------------------------------------------


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_run_skips_an_adaptation_its_budget_cannot_pay_for_and_says_why_once(tmp_path) -> None:
    from patchrecon.log import logger

    ws = Workspace(make_plane_scene(tmp_path / "ws", n_views=4, sources=True))
    start = _start(tmp_path / "start.pt")
    conf = _adapt_conf(150, start)  # the default steps: sized to the scene
    conf.selfsup.height, conf.selfsup.width = 256, 320
    conf.depth.bf16, conf.depth.num_views = False, 3
    lines, level = _Lines(), logger.level
    logger.addHandler(lines)
    logger.setLevel(logging.INFO)
    try:
        pipeline._selfsupervise(conf, ws.root / "images", ws, pipeline.RunOptions())
    finally:
        logger.removeHandler(lines)
        logger.setLevel(level)
    s = json.loads(ws.summary_json.read_text())["selfsupervise"]
    assert "min_steps" in s["skipped"] and s["steps"] == 0 and s["plan"]["skip"] == s["skipped"]
    said = [x for x in lines.lines if "skipped" in x]
    assert len(said) == 1 and "depth uses the start weights" in said[0], lines.lines
    path = ws.checkpoints / "adapted.pt"
    assert _weights_changed(path, start) == 0.0 and torch.load(path, weights_only=True)["discarded"]
    assert not (ws.root / "logs" / "selfsup_log.csv").exists()  # not one step spent


def test_pseudo_label_rounds_that_do_not_fit_are_dropped_before_the_adaptation(tmp_path: Path) -> None:
    """A labelling pass over every view costs more than the budget of a third of the depth stage: the
    plan adapts photometrically (rounds 0) when that fits, and keeps the rounds when the budget has room."""
    ws = Workspace(make_plane_scene(tmp_path / "ws", n_views=150, width=80, height=64))
    conf = PipelineConfig()
    conf.selfsup.pseudo_rounds = 1
    plan = sz.plan_for(conf, ws, lambda c, w: (8.0, 640 * 480))
    assert not plan.skip and plan.pseudo_rounds == 0 and plan.steps >= conf.selfsup.min_steps
    assert sz.apply(plan, conf.selfsup).pseudo_rounds == 0
    conf.selfsup.budget_share = 3.0
    roomy = sz.plan_for(conf, ws, lambda c, w: (8.0, 640 * 480))
    assert not roomy.skip and roomy.pseudo_rounds == 1 and sz.apply(roomy, conf.selfsup).pseudo_rounds == 1
