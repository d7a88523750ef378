"""`patchrecon report WORKSPACE`: the self-contained report.html of any workspace."""

from __future__ import annotations

from pathlib import Path

import typer

from ..report.config import ReportConfig
from .app import app

_D = ReportConfig()


@app.command()
def report(
    workspace: Path = typer.Argument(..., help="Workspace (any stage done: sfm, depth, fuse, ...)."),
    out: Path = typer.Option(None, "--out", help="Output file (default WORKSPACE/report.html)."),
    metrics: Path = typer.Option(None, "--metrics",
                                 help="Evaluation results: demo's metrics.json or eval --json."),
    gt_points: Path = typer.Option(None, "--gt-points", help="GT cloud (PLY) for precision / recall curves."),
    units: str = typer.Option(None, "--units", help="Units of the tolerances, for the labels (e.g. mm)."),
    max_points: int = typer.Option(_D.max_points, "--max-points", help="Points drawn in the 3D view."),
    thumb_width: int = typer.Option(_D.thumb_width, "--thumb-width", help="Thumbnail width in pixels."),
) -> None:
    """Write WORKSPACE/report.html: summary, 3D cloud + cameras, per-view maps, loss, metrics.

    A `demo` folder's recon/ finds its metrics and GT by itself. Opens offline: nothing is fetched.
    """
    from ..log import console
    from ..report import main

    conf = ReportConfig(max_points=max_points, thumb_width=thumb_width)
    path = main(workspace, out, conf, metrics=metrics, gt_points=gt_points, units=units)
    console.print(f"report → {path}")
