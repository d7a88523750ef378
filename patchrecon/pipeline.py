"""The `run` recipe: sfm → views → selfsupervise → depth → fuse (→ mesh), resumable stage by stage.

Each stage is a module with a ``main()`` that reads only what the previous stage wrote into the
workspace; this module only calls them in order, writes ``config.yaml`` first and prints one summary.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

from .config import PipelineConfig, dump_yaml
from .errors import Interrupted, PatchreconError
from .executor import Executor, open_executor
from .log import console, logger, recorded_warnings
from .utils import peak_rss_mb, release_free_memory
from .workspace import Workspace


@dataclass
class RunOptions:
    """What `run` does besides the per-stage configs."""

    cameras: Path | None = None
    """Known cameras (COLMAP model): triangulate only, no pose estimation."""
    sparse: Path | None = None
    """An existing SfM result to reuse."""
    adapt: bool = True
    """Self-supervise the network on the scene before depth inference."""
    mesh: bool = False
    """Also build a Poisson mesh."""
    overwrite: bool = False
    """Redo every stage instead of resuming."""
    report: bool = True
    """Write WS/report.html at the end (patchrecon.report; skipped with a warning without plotly)."""
    executor: Executor | None = None
    """An open executor for the stages to share; None: `run` opens one from ``conf.executor`` (a
    private Ray instance then starts once, at the first stage that hands it work)."""


STAGES = ("sfm", "views", "selfsupervise", "depth", "fuse", "mesh")
SUMMARY_ROWS = ("sfm", "views", "selfsupervise", "depth", "planes", "fuse", "mesh")
"""The summary's rows: the stages, and the depth stage's last pass (``patchrecon.planes``)."""


def run(images: Path, out: Path, conf: PipelineConfig | None = None,
        opts: RunOptions | None = None) -> Workspace:
    """Photos in ``images`` → reconstruction in ``out``. Returns the workspace.

    One run at a time per folder (``Workspace.lock``); Ctrl-C raises ``Interrupted`` saying where
    it stopped. A rerun continues from the finished stages and views."""
    if not Path(images).is_dir():
        raise PatchreconError(f"image folder {images} does not exist")
    ws = Workspace(out)
    with ws.lock():
        stale = ws.remove_stale_temps()
        if stale:
            logger.info(f"removed {len(stale)} temporary file(s) an interrupted run left in {ws.root}")
        return _run(images, out, conf, opts)


def _run(images: Path, out: Path, conf: PipelineConfig | None, opts: RunOptions | None) -> Workspace:
    conf = conf or PipelineConfig()
    opts = opts or RunOptions()
    images, out = Path(images), Path(out)
    if not images.is_dir():
        raise PatchreconError(f"image folder {images} does not exist")
    ws = Workspace(out)
    out.mkdir(parents=True, exist_ok=True)
    dump_yaml(conf, ws.config_yaml)
    t0 = time.perf_counter()
    with recorded_warnings() as warnings, open_executor(opts.executor or conf.executor) as ex:
        opts = replace(opts, executor=ex)
        for stage in stages_for(opts):
            logger.info(f"── {stage}")
            run_stage(stage, conf, images, ws, opts)
            dump_yaml(conf, ws.config_yaml)  # stages may record notes (e.g. a switched-off loss term)
    summary = ws.read_summary()
    summary["run"] = {"seconds": round(time.perf_counter() - t0, 1), "peak_rss_mb": round(peak_rss_mb(), 1),
                      "stages": list(stages_for(opts)), "warnings": warnings}
    from .workspace import write_json_atomic

    write_json_atomic(ws.summary_json, summary)
    print_summary(ws)
    if opts.report:
        write_report(ws)
    return ws


def write_report(ws: Workspace, **kwargs) -> Path | None:
    """WS/report.html (patchrecon.report.main with ``kwargs``), its path printed; a failure is a
    warning, never the end of a finished run."""
    from . import report

    try:
        path = report.main(ws.root, **kwargs)
    except Exception as e:  # the reconstruction is done: the report must not fail the run
        logger.warning(f"report.html not written: {e}")
        return None
    console.print(f"report → {path}")
    return path


def run_stage(stage: str, conf: PipelineConfig, images: Path, ws: Workspace, opts: RunOptions) -> None:
    """One stage of `run`; Ctrl-C inside it becomes ``Interrupted`` naming the stage and its progress."""
    try:
        STAGE_RUNNERS[stage](conf, images, ws, opts)
    except KeyboardInterrupt as e:
        raise Interrupted(where_stopped(conf, ws, stage)) from e
    finally:
        release_free_memory()  # what the stage freed, before the next one allocates its own


def where_stopped(conf: PipelineConfig, ws: Workspace, stage: str) -> str:
    """'stage depth (2 of 5 views done, stopped at view 002.png)': what an interrupted stage had done."""
    try:
        detail = PROGRESS[stage](conf, ws) if stage in PROGRESS else ""
    except Exception:  # noqa: BLE001 - a half-written workspace must not hide the interruption
        detail = ""
    return f"stage {stage} ({detail})" if detail else f"stage {stage}"


def _depth_progress(conf: PipelineConfig, ws: Workspace) -> str:
    from .depth import output_paths
    from .scene import Scene

    views = Scene.from_json(ws.scene_json).views
    done = [all(p.exists() for p in output_paths(ws, v).values()) for v in views]
    at = next((v.name for v, d in zip(views, done, strict=True) if not d), None)
    return f"{sum(done)} of {len(views)} views done" + (f", stopped at view {at}" if at else "")


def _selfsup_progress(conf: PipelineConfig, ws: Workspace) -> str:
    from .models.registry import read_checkpoint
    from .selfsup import PARTIAL

    partial = ws.checkpoints / PARTIAL
    if not partial.exists():
        return f"no progress checkpoint yet of {conf.selfsup.steps} steps"
    return f"step {int(read_checkpoint(partial)['step'])} of {conf.selfsup.steps} kept in {partial}"


PROGRESS = {"depth": _depth_progress, "selfsupervise": _selfsup_progress}
"""Per stage: what an interrupted stage had done, read from the workspace."""


def stages_for(opts: RunOptions) -> list[str]:
    """The stages `run` executes for these options, in order."""
    skip = set()
    if not opts.adapt:
        skip.add("selfsupervise")
    if not opts.mesh:
        skip.add("mesh")
    return [s for s in STAGES if s not in skip]


def _sfm(conf: PipelineConfig, images: Path, ws: Workspace, opts: RunOptions) -> None:
    from . import sfm

    sfm.main(conf.sfm, images, ws.root, cameras=opts.cameras, sparse=opts.sparse, overwrite=opts.overwrite)


def _views(conf: PipelineConfig, images: Path, ws: Workspace, opts: RunOptions) -> None:
    from . import views

    views.main(conf.views, ws.root, overwrite=opts.overwrite)


def _selfsupervise(conf: PipelineConfig, images: Path, ws: Workspace, opts: RunOptions) -> None:
    """Adaptation sized to the scene (``selfsup.auto_size``, ``selfsup_sizing.plan_for``): its steps,
    crop and time budget, validation with early stop, or none when it cannot pay off."""
    from . import selfsup

    plan = None
    if conf.selfsup.auto_size and (opts.overwrite or not selfsup.finished(ws.root)):
        from .selfsup_sizing import plan_for

        plan = plan_for(conf, ws)
        if not plan.skip:
            steps_s, fixed_s = 60 * plan.max_minutes, plan.budget_s - 60 * plan.max_minutes
            share = plan.budget_s / plan.rest_s if plan.rest_s > 0 else 0.0
            when = (f"≤ {steps_s:.0f} s + ~{fixed_s:.0f} s of validation (≤ {plan.budget_s:.0f} s: "
                    f"{share:.2g} of the depth + fusion estimated at {plan.rest_s:.0f} s)"
                    if plan.rest_s > 0 else f"≤ {steps_s:.0f} s (selfsup.steps set)")
            logger.info(f"adaptation sized to the scene: ≤ {plan.steps} steps of {plan.width}x{plan.height} "
                        f"in {when}, validated after {plan.val_every} steps")
    selfsup.main(conf, ws.root, overwrite=opts.overwrite, executor=opts.executor or conf.executor, plan=plan)


def _depth(conf: PipelineConfig, images: Path, ws: Workspace, opts: RunOptions) -> None:
    from . import depth

    depth.main(conf.depth, conf.model, ws.root, overwrite=opts.overwrite,
               executor=opts.executor or conf.executor, fusion=conf.fusion)


def _fuse(conf: PipelineConfig, images: Path, ws: Workspace, opts: RunOptions) -> None:
    from . import fusion

    fusion.main(conf.fusion, ws.root, overwrite=opts.overwrite, executor=opts.executor or conf.executor)


def _mesh(conf: PipelineConfig, images: Path, ws: Workspace, opts: RunOptions) -> None:
    from . import mesh

    mesh.main(conf.mesh, ws.root, overwrite=opts.overwrite)


STAGE_RUNNERS = {"sfm": _sfm, "views": _views, "selfsupervise": _selfsupervise, "depth": _depth,
                 "fuse": _fuse, "mesh": _mesh}


def print_summary(ws: Workspace) -> None:
    """One table: what each stage did, its wall time and peak memory, and where the outputs are."""
    from rich.table import Table

    summary = ws.read_summary()
    table = Table(title=f"patchrecon run → {ws.root}", show_lines=False)
    for col in ("stage", "result", "seconds", "peak MiB"):
        table.add_column(col)
    for stage in SUMMARY_ROWS:
        info = summary.get(stage)
        if info is None:
            continue
        result = ", ".join(f"{k}={_fmt(v)}" for k, v in info.items()
                           if k not in ("seconds", "peak_rss_mb") and not isinstance(v, (dict, list)))
        table.add_row(stage, result[:90], _fmt(info.get("seconds", "")), _fmt(info.get("peak_rss_mb", "")))
    console.print(table)
    outputs = [p for p in (ws.fused_ply, ws.mesh_ply, ws.depth, ws.scene_json) if p.exists()]
    console.print("outputs: " + "  ".join(str(p) for p in outputs))


def _fmt(v: object) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)
