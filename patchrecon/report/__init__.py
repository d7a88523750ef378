"""``report.html`` of a workspace (one self-contained file) and the live viewer (``viewer``).

``main(ws)`` reads whatever the workspace holds (``collect``) and writes ``WS/report.html``:
the run summary, a plotly 3D view of the fused cloud, mesh and camera frusta (``figures``), per-view
thumbnails photo | depth | confidence | fused cloud on the view (``thumbs``), the self-supervision loss curve
and, given ground truth, the metrics with precision / recall curves (``metrics``). Missing parts
are listed with the command that makes them. Nothing in the page is fetched from the network.

Example (from Python)::

    from patchrecon.report import main as write_report
    write_report("out")                      # → out/report.html
"""

from __future__ import annotations

from pathlib import Path

from ..errors import PatchreconError
from ..log import logger
from ..utils import timed
from ..workspace import Workspace, write_text_atomic
from .collect import Contents, collect
from .config import ReportConfig
from .metrics import GroundTruth, demo_ground_truth, load_ground_truth

__all__ = ["ReportConfig", "collect", "main", "report_path"]

INSTALL_REPORT = "pip install 'patchrecon[report]'"


def report_path(ws: Path) -> Path:
    """Where ``main`` writes the report of workspace ``ws``."""
    return Workspace(ws).root / "report.html"


def main(ws: Path, out: Path | None = None, conf: ReportConfig | None = None,
         metrics: Path | dict | None = None, gt_points: Path | None = None, units: str | None = None) -> Path:
    """Write the report of workspace ``ws`` to ``out`` (default ``ws/report.html``); returns its path.

    ``metrics``: evaluation results (demo's metrics.json, ``eval --json``, or the dict);
    ``gt_points``: the GT cloud, for dense precision / recall curves. Both are found by themselves
    when ``ws`` is the ``recon/`` folder of a `demo`; ``units`` labels the tolerances (None: the
    demo scene's, else none).
    """
    conf = conf or ReportConfig()
    _require_plotly()
    with timed() as info:
        contents = collect(ws, conf)
        demo_metrics, demo_gt, demo_units = demo_ground_truth(contents.root)
        if metrics is None and gt_points is None:
            metrics, gt_points = demo_metrics, demo_gt
        units = demo_units if units is None else units
        fused = Workspace(contents.root).fused_ply
        gt = load_ground_truth(metrics, gt_points, fused, conf.curve_points, units)
        text = render(contents, gt, conf)
        out = Path(out) if out is not None else report_path(contents.root)
        write_text_atomic(out, text)
    logger.info("report: %.1f MB in %.1f s → %s", out.stat().st_size / 1e6, info["seconds"], out)
    return out


def _require_plotly() -> None:
    try:
        import plotly  # noqa: F401
    except ImportError as e:
        raise PatchreconError(f"the report needs plotly: {INSTALL_REPORT}") from e


def render(contents: Contents, gt: GroundTruth | None, conf: ReportConfig) -> str:
    """The whole page as a string."""
    import plotly.offline

    from . import html

    body = [html.notices(contents), html.cards(contents),
            "<h2>Stages</h2>", html.stage_table(contents.summary),
            "<h2>3D view</h2>", _scene(contents, conf), "<h2>Ground-truth metrics</h2>", _metrics(gt),
            "<h2>Self-supervision</h2>", _loss(contents), f"<h2>Views ({len(contents.views)})</h2>",
            _views(contents, conf), "<h2>Config</h2>", html.config_block(contents.config_text)]
    title = f"patchrecon report — {contents.root.name}"
    return html.page(title, "\n".join(body), plotly.offline.get_plotlyjs())


def _scene(contents: Contents, conf: ReportConfig) -> str:
    from . import html
    from .figures import scene_figure

    if contents.cloud is None and contents.mesh is None and not contents.views:
        return "<p>nothing to show in 3D yet (no cameras, no points)</p>"
    return html.figure_div(scene_figure(contents, conf), "scene3d")


def _metrics(gt: GroundTruth | None) -> str:
    from . import html
    from .figures import pr_figure

    out = html.metrics_section(gt)
    if gt is not None and gt.curve:
        out += html.figure_div(pr_figure(gt.curve, gt.units), "prcurve")
    return out


def _loss(contents: Contents) -> str:
    from . import html
    from .figures import loss_figure

    s = contents.summary.get("selfsupervise", {})
    line = (f"<p>{s.get('steps', '?')} steps: loss {html.fmt(s.get('loss_before'))} → "
            f"{html.fmt(s.get('loss_after'))} (mean over the evaluation views)</p>") if s else ""
    if not contents.loss:
        return line + "<p>no self-supervision log (logs/selfsup_log.csv)</p>"
    return line + html.figure_div(loss_figure(contents.loss), "losscurve")


def _views(contents: Contents, conf: ReportConfig) -> str:
    from . import html
    from .thumbs import view_thumbs

    if not contents.views:
        return "<p>no cameras yet</p>"
    xyz = _kept_points(contents)
    step = max(1, -(-len(contents.views) // conf.max_views))
    shown = contents.views[::step]
    note = f"<p>{len(shown)} of {len(contents.views)} views shown</p>" if step > 1 else ""
    return note + "".join(html.view_block(v, view_thumbs(v, xyz, conf), conf.thumb_width) for v in shown)


KEPT_MAX_POINTS = 2_000_000
"""Points of fused.ply read to mark the pixels the cloud covers (an even stride above this)."""


def _kept_points(contents: Contents):
    from ..io.ply import read_ply

    ply = Workspace(contents.root).fused_ply
    if not ply.is_file():
        return None
    try:
        return read_ply(ply, max_points=KEPT_MAX_POINTS)["xyz"]
    except PatchreconError:
        return None
