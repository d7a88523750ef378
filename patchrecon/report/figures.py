"""Plotly figures of the report: the 3D scene (cloud, mesh, camera frusta), the self-supervision
loss curve and the precision / recall curves over the tolerance."""

from __future__ import annotations

import numpy as np

from .collect import Contents, ViewEntry
from .config import ReportConfig

SCENE_HEIGHT = 640


def scene_extent(contents: Contents) -> float:
    """Diagonal of the 1–99 % box of the cloud, else of the camera centres (1 when neither)."""
    if contents.cloud is not None and len(contents.cloud["xyz"]) > 1:
        pts = contents.cloud["xyz"]
    else:
        pts = np.array([v.center for v in contents.views]).reshape(-1, 3)
    if len(pts) < 2:
        return 1.0
    lo, hi = np.percentile(pts, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo)) or 1.0


def frustum_lines(view: ViewEntry, depth: float) -> np.ndarray:
    """(16, 3) polyline of a camera frustum ``depth`` deep (NaN rows separate the segments):
    centre → each image corner, then the image rectangle.

    Example:
        >>> v = ViewEntry("a.png", "a", 2, 2, np.eye(3), np.hstack([np.eye(3), np.zeros((3, 1))]))
        >>> frustum_lines(v, 1.0)[1].round(2).tolist()
        [-0.5, -0.5, 1.0]
    """
    w, h = view.width, view.height
    px = np.array([[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [w - 0.5, h - 0.5, 1], [-0.5, h - 0.5, 1]])
    cam = (np.linalg.inv(view.K) @ px.T).T * depth
    R, t = view.cam_from_world[:, :3], view.cam_from_world[:, 3]
    corners = (cam - t) @ R  # R^T (x - t), row-wise
    c, nan = view.center, np.full(3, np.nan)
    rays = [row for k in corners for row in (c, k, nan)]
    return np.array([*rays, *corners, corners[0], nan])


def _rgb(colors: np.ndarray | None, n: int) -> list[str] | str:
    if colors is None:
        return "rgb(90,90,90)"
    return [f"rgb({r},{g},{b})" for r, g, b in colors[:n].tolist()]


def cloud_trace(cloud: dict):
    """The cloud's markers, in one grey: ``scene_figure`` puts the per-point colours in after
    plotly's validation (``_rgb`` gives them)."""
    import plotly.graph_objects as go

    xyz = np.asarray(cloud["xyz"], np.float32)
    return go.Scatter3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers", hoverinfo="skip",
                        marker={"size": 2, "color": _rgb(None, 0)},
                        name=f"{cloud['label']} ({len(xyz):,} of {cloud['count']:,} points)")


def mesh_trace(mesh: dict, visible: bool | str):
    """The mesh, light grey: ``scene_figure`` puts its vertex colours (when it has them) in after
    plotly's validation."""
    import plotly.graph_objects as go

    v, f = np.asarray(mesh["vertices"], np.float32), np.asarray(mesh["faces"], np.int32)
    return go.Mesh3d(x=v[:, 0], y=v[:, 1], z=v[:, 2], i=f[:, 0], j=f[:, 1], k=f[:, 2],
                     color="lightgrey", flatshading=False,
                     hoverinfo="skip", showlegend=True, visible=visible,
                     name=f"mesh ({len(f):,} of {mesh['faces_total']:,} triangles)")


def camera_traces(views: list[ViewEntry], depth: float) -> list:
    import plotly.graph_objects as go

    lines = np.concatenate([frustum_lines(v, depth) for v in views]).astype(np.float32)
    centres = np.array([v.center for v in views], np.float32)
    return [go.Scatter3d(x=lines[:, 0], y=lines[:, 1], z=lines[:, 2], mode="lines", hoverinfo="skip",
                         line={"color": "#ff5a4f", "width": 2}, name=f"cameras ({len(views)})"),
            go.Scatter3d(x=centres[:, 0], y=centres[:, 1], z=centres[:, 2], mode="markers",
                         marker={"size": 3, "color": "#ff5a4f"}, text=[v.name for v in views],
                         hovertemplate="%{text}<extra></extra>", showlegend=False, name="camera centres")]


def view_from_cameras(views: list[ViewEntry]) -> dict:
    """A plotly scene camera whose up is the cameras' mean up (−y of the image) and whose eye sits
    on the side the cameras look from, so a COLMAP model (any orientation) starts upright."""
    up = -np.mean([v.cam_from_world[1, :3] for v in views], axis=0)
    back = -np.mean([v.cam_from_world[2, :3] for v in views], axis=0)
    up = up / (np.linalg.norm(up) or 1.0)
    back = back - up * (back @ up)
    norm = np.linalg.norm(back)
    back = back / norm if norm > 1e-6 else np.array([1.0, 1.0, 0.0])
    eye = 1.6 * back + 0.9 * up
    return {"up": dict(zip("xyz", up.tolist(), strict=True)),
            "eye": dict(zip("xyz", eye.tolist(), strict=True))}


def scene_figure(contents: Contents, conf: ReportConfig) -> dict:
    """The 3D view: fused cloud (or SfM points), the mesh (legend toggle), the camera frusta, as a
    plotly figure dict (``html.figure_div`` renders it unvalidated). The per-point and per-vertex
    colours go into the dict after plotly has validated the rest: its check of 80 k colour strings
    took 7.4 s of the demo's 12 s report on the 2-core machine, the dict takes them as they are."""
    import plotly.graph_objects as go

    traces, colors = [], {}  # trace index → (key, colour strings)
    if contents.cloud is not None:
        colors[len(traces)] = ("marker", _rgb(contents.cloud["colors"], len(contents.cloud["xyz"])))
        traces.append(cloud_trace(contents.cloud))
    mesh = contents.mesh
    if mesh is not None:
        if mesh["colors"] is not None:
            colors[len(traces)] = ("vertexcolor", _rgb(mesh["colors"], len(mesh["vertices"])))
        traces.append(mesh_trace(mesh, "legendonly" if traces else True))
    if contents.views:
        traces += camera_traces(contents.views, conf.frustum_scale * scene_extent(contents))
    fig = go.Figure(traces)
    if contents.views:
        fig.update_layout(scene_camera=view_from_cameras(contents.views))
    fig.update_layout(height=SCENE_HEIGHT, margin={"l": 0, "r": 0, "t": 30, "b": 0},
                      scene={"aspectmode": "data", "bgcolor": "#1b1f27", "xaxis": {"visible": False},
                             "yaxis": {"visible": False}, "zaxis": {"visible": False}},
                      legend={"x": 0.01, "y": 0.99, "bgcolor": "rgba(255,255,255,0.7)"},
                      paper_bgcolor="white", title_font_size=12,
                      title="drag to rotate, scroll to zoom; click a legend entry to toggle")
    out = fig.to_dict()
    for k, (key, values) in colors.items():
        trace = out["data"][k]
        if key == "marker":
            trace["marker"]["color"] = values
        else:
            trace.pop("color", None)
            trace["vertexcolor"] = values
    return out


def loss_figure(rows: list[dict]):
    """Total and per-term self-supervision loss against the step (log scale)."""
    import plotly.graph_objects as go

    steps = [r.get("step", i) for i, r in enumerate(rows)]
    terms = [k for k in rows[0] if "/" not in k and k not in ("step", "epoch", "lr", "seconds")]
    terms.sort(key=lambda k: (k != "total", k))
    fig = go.Figure([go.Scatter(x=steps, y=[r.get(k) for r in rows], mode="lines+markers", name=k,
                                line={"width": 3 if k == "total" else 1.5}) for k in terms])
    fig.update_layout(height=360, margin={"l": 50, "r": 10, "t": 30, "b": 40}, xaxis_title="step",
                      yaxis_title="loss (log scale)", yaxis_type="log", title="self-supervision loss")
    return fig


def pr_figure(curve: dict, units: str = ""):
    """Precision, recall and F-score against the tolerance; ``curve``: {tolerance, precision,
    recall, fscore} lists (the tolerances the metrics were computed at, or a denser grid)."""
    import plotly.graph_objects as go

    tol = curve["tolerance"]
    fig = go.Figure([go.Scatter(x=tol, y=curve[k], mode="lines+markers", name=k)
                     for k in ("precision", "recall", "fscore")])
    fig.update_layout(height=360, margin={"l": 50, "r": 10, "t": 30, "b": 40},
                      xaxis_title=f"tolerance {units}".strip(), yaxis_title="share", yaxis_range=[0, 1.02],
                      title="precision / recall / F-score over the tolerance")
    return fig
