"""Measure the constants of ``patchrecon.selfsup_sizing`` on a workspace, beside the module's values.

The sizing rule estimates a scene's depth + planes + fusion time and the cost of an adaptation from a few
constants. This script measures each on a workspace that a default `run` made:

- the depth stage's seconds a view (``summary.json``: its ``depth`` seconds over its views; without
  them, the network's alone, ``time_depth_view``, the second of two calls) → ``DEPTH_S_PER_MPIX_VIEW``;
- the planes pass over the depth stage (``summary.json``) → ``COMPLETED_VIEW``;
- a validation check (``selfsup_validation.Validation``: the completed depth of a view and its sources,
  fusion's test; the depth stage's choice of kernels) with the start weights, per view it holds and
  per second of a depth view → ``CHECK_VIEW``;
- adaptation steps at each crop of ``CROPS`` that fits (after one warm-up step) → ``STEP_COST``;
- fusion's seconds over its maps' megapixels (``summary.json``) → ``FUSE_S_PER_MPIX``.

Then it prints the plan ``size_adaptation`` makes with the module's constants and with the measured ones.
Each figure is the median of ``--repeats`` timings; nothing else should run beside it.

    .venv/bin/python pipelines/bench_sizing.py /tmp/temple_ws --repeats 3
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon import selfsup_sizing as sz  # noqa: E402
from patchrecon.config import load_yaml, preset  # noqa: E402
from patchrecon.workspace import Workspace  # noqa: E402


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def check_seconds(conf, ws: Workspace, repeats: int) -> tuple[float, int]:
    """(median seconds of one validation check with the start weights, views it holds)."""
    from patchrecon.runtime import load_weights, setup_device
    from patchrecon.scene import Scene
    from patchrecon.selfsup_validation import Validation

    device = setup_device(conf.depth.device)
    model = load_weights(conf.selfsup.weights, conf.model, ws.checkpoints).model.to(device).eval()
    val = Validation(conf, ws, Scene.from_json(ws.scene_json))  # (the depth stage's kernels, as in `run`)
    return median_time(lambda: val(model, device), repeats), len(val.inputs)


def step_seconds(conf, ws: Workspace, crop: tuple[int, int], steps: int) -> float:
    """Median seconds of ``steps`` adaptation steps on ``crop`` (h, w), after one warm-up step."""
    from patchrecon.data import MVSDataset, read_workspace
    from patchrecon.selfsup import _trainer
    from patchrecon.train import StepBatches

    conf.selfsup.height, conf.selfsup.width = crop
    t, _ = _trainer(conf, ws)
    data = MVSDataset([read_workspace(ws.root)], conf.train.num_sources, crop[0], crop[1],
                      conf.selfsup.max_image_size, conf.train.seed)
    batches = StepBatches(data, 1, conf.train.seed)
    t.step(batches[0])
    times = []
    for s in range(1, steps + 1):
        batch = batches[s]
        t0 = time.perf_counter()
        t.step(batch)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def stage_seconds(ws: Workspace) -> dict[str, float]:
    """The seconds per view of the depth stage's network pass, its planes pass and fusion, from the
    workspace's ``summary.json`` (empty without one)."""
    s = ws.read_summary()
    views = s.get("depth", {}).get("computed", 0)
    out = {k: s[k]["seconds"] / views for k in ("depth", "planes") if views and "seconds" in s.get(k, {})}
    fused = s.get("fuse", {}).get("views_fused", 0)
    if fused and "seconds" in s["fuse"]:
        out["fuse"] = s["fuse"]["seconds"] / fused
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("workspace", type=Path)
    p.add_argument("--repeats", type=int, default=3, help="timings per figure (median)")
    p.add_argument("--steps", type=int, default=3, help="timed adaptation steps per crop")
    p.add_argument("--crops", default="", help="HxW list (default: every crop of CROPS that fits)")
    args = p.parse_args(argv)

    ws = Workspace(args.workspace)
    config = (lambda: load_yaml(ws.config_yaml)) if ws.config_yaml.exists() else (lambda: preset("default"))
    conf = config()
    n_views, hw = sz.image_size(conf, ws)
    n1, sources = conf.depth.num_views, conf.train.num_sources
    stage = stage_seconds(ws)
    times = [sz.time_depth_view(conf, ws) for _ in range(args.repeats)]  # (compiled kernels where they apply)
    predict_s, px = statistics.median(t for t, _ in times), times[0][1]
    est_s, _ = sz.estimated_view_time(conf, ws)
    view_s = stage.get("depth", predict_s)  # the stage's seconds per view, else the network's alone
    check_s, held = check_seconds(conf, ws, args.repeats)
    crops = ([tuple(int(v) for v in c.split("x")) for c in args.crops.split(",")] if args.crops
             else [c for c in sz.CROPS if sz.crop_fits(hw, c)] or [sz.CROPS[-1]])
    rows = []
    for crop in crops:
        s = step_seconds(config(), ws, crop, args.steps)
        rows.append((crop, s, s * n1 * px / (view_s * 2 * (1 + sources) * crop[0] * crop[1])))
    measured = {
        "DEPTH_S_PER_MPIX_VIEW": view_s / (px / 1e6 * max(2, n1)),
        "COMPLETED_VIEW": 1 + stage["planes"] / view_s if "planes" in stage else None,
        "CHECK_VIEW": check_s / (held * view_s),
        "STEP_COST": statistics.median(c for _, _, c in rows),
        "FUSE_S_PER_MPIX": stage["fuse"] / (px / 1e6) if "fuse" in stage else None,
    }
    froms = {
        "DEPTH_S_PER_MPIX_VIEW": f"the depth stage {view_s:.2f} s a view (summary.json; the network alone "
                                 f"{predict_s:.2f} s; estimated {est_s:.2f} s)",
        "COMPLETED_VIEW": f"the planes pass {stage.get('planes', float('nan')):.2f} s a view",
        "CHECK_VIEW": f"a check {check_s:.2f} s over {held} views",
        "STEP_COST": "; ".join(f"{c[1]}x{c[0]} {s:.2f} s ({cost:.2f})" for c, s, cost in rows),
        "FUSE_S_PER_MPIX": f"fusion {stage.get('fuse', float('nan')):.2f} s a view",
    }
    print(f"workspace {ws.root}: {n_views} views, depth maps {px / 1e6:.3f} Mpx, N1 {n1}, adaptation images "
          f"{hw[1]}x{hw[0]}, {torch.get_num_threads()} threads, medians of {args.repeats}")
    print("| constant | module | measured | from |")
    print("|---|---|---|---|")
    for name, value in measured.items():
        shown = "–" if value is None else f"{value:.2f}"
        print(f"| {name} | {getattr(sz, name)} | {shown} | {froms[name]} |")

    def plan_line(label: str, view_seconds: float) -> str:
        plan = sz.size_adaptation(n_views, hw, view_seconds, px, n1, sources, conf.selfsup.budget_share,
                                  conf.selfsup.min_steps, conf.selfsup.val_views)
        skip = f"; {plan.skip}" if plan.skip else ""
        return (f"plan with {label}: {plan.steps} steps of {plan.width}x{plan.height}, "
                f"rest {plan.rest_s:.0f} s, budget {plan.budget_s:.0f} s, a step {plan.step_s:.2f} s{skip}")

    print(plan_line("the module's constants", est_s))
    for name, value in measured.items():
        if value is not None and name != "DEPTH_S_PER_MPIX_VIEW":
            setattr(sz, name, value)
    print(plan_line("the measured ones", view_s))
    if stage:
        print(f"the workspace's depth + planes + fusion: {n_views * sum(stage.values()):.0f} s")


if __name__ == "__main__":
    from patchrecon.launch import ensure_allocator

    ensure_allocator()  # the allocator `run` uses (patchrecon.launch): one re-exec
    main()
