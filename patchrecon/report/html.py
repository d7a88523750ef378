"""The report page: HTML sections around the plotly figures, with plotly.js inlined once.

Nothing is fetched when the page opens: plotly.js comes from the plotly wheel, images are data
URIs, styles are inline; the page has no external ``src`` or ``href``.
"""

from __future__ import annotations

import html
import json
import math
from datetime import UTC, datetime

from .collect import Contents, ViewEntry
from .metrics import GroundTruth, cloud_section
from .thumbs import Thumbs

PLOTLY_CONFIG = {"displaylogo": False, "responsive": True}

CSS = """
body{font:14px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;
  color:#1d2330;background:#f4f5f8}
main{max-width:1280px;margin:0 auto;padding:16px 24px 48px}
h1{font-size:22px;margin:8px 0 2px} h2{font-size:17px;margin:28px 0 8px;border-bottom:1px solid #d7dbe3}
.sub{color:#5b6475;font-size:12px}
.cards{display:flex;flex-wrap:wrap;gap:10px;margin:12px 0}
.card{background:#fff;border:1px solid #dde1ea;border-radius:8px;padding:8px 12px;min-width:120px}
.card b{display:block;font-size:18px} .card span{color:#5b6475;font-size:12px}
table{border-collapse:collapse;background:#fff;font-size:13px}
td,th{border:1px solid #e1e4eb;padding:3px 8px;text-align:left}
th{background:#eef0f5} td.n{text-align:right;
  font-variant-numeric:tabular-nums}
.box{border-radius:8px;padding:8px 14px;margin:10px 0} .box ul{margin:4px 0;padding-left:20px}
.missing{background:#fff6e0;border:1px solid #f0c36d} .warn{background:#fdecec;border:1px solid #e8a0a0}
.plot{background:#fff;border:1px solid #dde1ea;border-radius:8px;margin:8px 0}
.view{background:#fff;border:1px solid #dde1ea;border-radius:8px;padding:8px;margin:10px 0}
.view .meta{font-size:12px;color:#3a4354;margin-bottom:6px}
.thumbs{display:flex;gap:6px;flex-wrap:wrap} figure{margin:0} figcaption{font-size:11px;color:#5b6475}
.thumbs img{display:block;border-radius:4px;background:#111}
.none{display:flex;align-items:center;justify-content:center;
  background:#eceef3;color:#7a8294;font-size:12px;border-radius:4px}
pre{background:#fff;border:1px solid #dde1ea;border-radius:8px;
  padding:10px;overflow:auto;font-size:12px;max-height:480px}
"""


def esc(x: object) -> str:
    return html.escape(str(x))


def fmt(x: object, digits: int = 4) -> str:
    """Numbers for tables: floats to ``digits`` significant digits, None/NaN as '–'."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, float):
        return f"{x:.0f}" if abs(x) >= 10 ** digits else f"{x:.{digits}g}"
    return str(x)


def table(header: list[str], rows: list[list[object]]) -> str:
    """An HTML table; numeric cells right-aligned."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(_cell(c) for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _cell(c: object) -> str:
    cls = ' class="n"' if isinstance(c, (int, float)) or c is None else ""
    return f"<td{cls}>{esc(fmt(c))}</td>"


def figure_div(fig, div_id: str) -> str:
    """A plotly figure (or a figure dict, rendered as it is: ``figures.scene_figure``) as a div +
    script (plotly.js itself is in the page head)."""
    import plotly.io as pio

    body = pio.to_html(fig, validate=False, full_html=False, include_plotlyjs=False, config=PLOTLY_CONFIG,
                       div_id=div_id)
    return f'<div class="plot">{body}</div>'


def cards(contents: Contents) -> str:
    s = contents.summary
    sfm, fuse, mesh = s.get("sfm", {}), s.get("fuse", {}), contents.mesh
    items = [("photos found", sfm.get("images", _count_photos(contents))),
             ("photos registered", sfm.get("registered", len(contents.views) or None)),
             ("SfM points", sfm.get("points")), ("SfM reprojection error (px)", sfm.get("mean_reproj_error")),
             ("fused points", fuse.get("points", _fused_count(contents))),
             ("mesh triangles", mesh["faces_total"] if mesh else None),
             ("run time (s)", s.get("run", {}).get("seconds")), ("peak memory (MiB)", _peak(s))]
    return '<div class="cards">' + "".join(
        f'<div class="card"><b>{esc(fmt(v, 3))}</b><span>{esc(k)}</span></div>' for k, v in items) + "</div>"


def _fused_count(contents: Contents) -> int | None:
    cloud = contents.cloud
    return cloud["count"] if cloud is not None and cloud["label"] == "fused cloud" else None


def _count_photos(contents: Contents) -> int | None:
    images = contents.root / "images"
    return sum(1 for p in images.iterdir() if p.is_file()) if images.is_dir() else None


def _peak(summary: dict) -> float | None:
    peaks = [v.get("peak_rss_mb") for v in summary.values() if isinstance(v, dict) and v.get("peak_rss_mb")]
    return max(peaks) if peaks else None


def stage_table(summary: dict) -> str:
    """What each stage did (scalars only), its wall time and peak memory."""
    rows = []
    from ..pipeline import SUMMARY_ROWS

    for stage in SUMMARY_ROWS:
        info = summary.get(stage)
        if info is None:
            continue
        result = ", ".join(f"{k}={fmt(v, 3)}" for k, v in info.items()
                           if k not in ("seconds", "peak_rss_mb") and not isinstance(v, (dict, list)))
        rows.append([stage, result, info.get("seconds"), info.get("peak_rss_mb")])
    return table(["stage", "result", "seconds", "peak MiB"], rows) if rows else "<p>no stage has run yet</p>"


def notices(contents: Contents) -> str:
    """Boxes listing what the workspace lacks and the warnings of the run."""
    out = ""
    if contents.missing:
        out += _box("missing", "Not in this workspace (the report shows the rest)", contents.missing)
    if contents.warnings:
        out += _box("warn", "Warnings", contents.warnings)
    return out


def _box(cls: str, title: str, items: list[str]) -> str:
    lis = "".join(f"<li>{esc(i)}</li>" for i in items)
    return f'<div class="box {cls}" id="{cls}"><b>{esc(title)}</b><ul>{lis}</ul></div>'


def metrics_section(gt: GroundTruth | None) -> str:
    """Cloud metrics (DTU + P/R/F per tolerance) and depth metrics tables."""
    if gt is None:
        return "<p>No ground truth given (metrics appear for `demo`, or with --metrics / --gt-points).</p>"
    out, cloud = "", cloud_section(gt.results)
    if cloud:
        rows = [[k, cloud.get(k)] for k in ("accuracy", "completeness", "overall", "accuracy_median",
                                            "completeness_median")]
        rows += [[f"precision / recall / F @ {t} {gt.units}".strip(),
                  " / ".join(fmt(cloud[m][t], 3) for m in ("precision", "recall", "fscore"))]
                 for t in sorted(cloud.get("precision", {}), key=float)]
        out += table(["point cloud vs GT", "value"], rows)
    for key in ("depth", "depth_weak"):
        if isinstance(gt.results.get(key), dict):
            out += "<br>" + depth_table(gt.results[key], key)
    return out


def depth_table(res: dict, title: str) -> str:
    m = res.get("overall", res)
    within = m.get("within", {})
    header = [title, "abs-rel", "RMSE", "MAE", *(f"<{k}%" for k in within), "valid", "pixels"]
    return table(header, [["all", m.get("abs_rel"), m.get("rmse"), m.get("mae"), *within.values(),
                           m.get("valid_share"), m.get("pixels")]])


def view_block(v: ViewEntry, t: Thumbs, width: int) -> str:
    """One view: its name, depth range, sources (best first), what fusion kept and four thumbnails."""
    rng = f"{v.depth_range[0]:.4g} – {v.depth_range[1]:.4g} ({v.range_kind})" if v.depth_range else "–"
    src = ", ".join(v.sources[:10]) + (" …" if len(v.sources) > 10 else "") if v.sources else "–"
    meta = (f"<b>{esc(v.name)}</b> · {v.width}×{v.height} · depth range {esc(rng)}{_kept_text(v, t)}"
            f"<br>sources (best first): {esc(src)}")
    figs = "".join(_thumb(uri, cap, width, v) for uri, cap in (
        (t.photo, "photo"), (t.depth, "depth (2–98 %)"), (t.conf, "confidence (0–1)"),
        (t.kept, "fused cloud on this view")))
    return (f'<div class="view" data-view="{esc(v.stem)}"><div class="meta">{meta}</div>'
            f'<div class="thumbs">{figs}</div></div>')


def _kept_text(v: ViewEntry, t: Thumbs) -> str:
    """Fusion's own share (kept as reference or merged into another view's point, summary.json) and
    the share of the view's depth pixels the fused cloud lands on (the green of the fourth image)."""
    out = ""
    if v.kept_share is not None:
        out += f" · fusion kept {fmt(v.kept_share, 3)} of its pixels"
    if t.kept_share is not None:
        out += f" · the fused cloud covers {fmt(t.kept_share, 3)} of its depth pixels"
    return esc(out)


def _thumb(uri: str | None, caption: str, width: int, v: ViewEntry) -> str:
    if uri is None:
        h = round(v.height * width / max(1, v.width))
        return (f'<figure><div class="none" style="width:{width}px;height:{h}px">no {esc(caption.split()[0])}'
                f"</div><figcaption>{esc(caption)}</figcaption></figure>")
    return (f'<figure><img src="{uri}" width="{width}" alt="{esc(caption)}">'
            f"<figcaption>{esc(caption)}</figcaption></figure>")


def page(title: str, body: str, plotly_js: str) -> str:
    stamp = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>'
            f"<style>{CSS}</style><script>{plotly_js}</script></head><body><main>"
            f'<h1>{esc(title)}</h1><div class="sub">generated {stamp} by patchrecon</div>{body}'
            "</main></body></html>\n")


def config_block(text: str | None) -> str:
    if text is None:
        return "<p>no config.yaml in this workspace</p>"
    return ("<details><summary>config.yaml (the resolved config of the latest run)</summary>"
            f"<pre>{esc(text)}</pre></details>")


def json_block(obj: dict) -> str:
    return f"<pre>{esc(json.dumps(obj, indent=1, default=str))}</pre>"
