"""View selection stage: co-visibility score, ranked sources, best source, depth range per view.

Reads the SfM workspace (``sparse/``: COLMAP model of undistorted PINHOLE cameras, ``images/``) or an
MVSNet-format dataset (``--from-mvsnet``), writes ``scene.json`` and the MVSNet export
(``cams/<id>_cam.txt``, ``cams/image_names.txt``, ``pair.txt``; id i = ``scene.views[i]``).

- ``covisibility``: score of METHOD.md, sum of G(θ) over shared sparse points, vectorised over tracks.
- ``geometry``: depth ranges (robust percentiles of the camera-z of the view's own sparse points and of
  its sources' points that project into it, widened by the wider of ``depth_margin`` × length and
  COLMAP's relative ``depth_stretch``), scene bounds, and the geometric fallback score (frustum
  overlap × G(camera angle)) for weakly textured views.
- ``selection``: per view, co-visibility sources unless fewer than ``min_sources`` of them share
  ``min_shared_points`` points, then the fallback; depth range from the scene box when a view has
  fewer than ``min_points_for_range`` points. ``View.source_kind`` / ``range_kind`` say which.
- ``mvsnet_import``: ``--from-mvsnet DIR``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import ViewsConfig, to_dict
from ..io.mvsnet import write_mvsnet_export
from ..log import logger
from ..scene import Scene
from ..utils import timed
from ..workspace import Workspace
from .covisibility import covisibility, g_theta
from .selection import select_views
from .sparse_model import SparseModel, load_sparse

__all__ = ["main", "covisibility", "g_theta", "select_views", "load_sparse", "SparseModel", "summarize"]


def main(conf: ViewsConfig, out: Path, overwrite: bool = False, from_mvsnet: Path | None = None,
         cam_format: str = "auto") -> Path:
    """Select sources and depth ranges for the workspace ``out``; returns the path of scene.json.

    Skips when scene.json exists, unless ``overwrite``. ``from_mvsnet``: build the scene from an
    MVSNet-format dataset instead of ``out/sparse`` (``cam_format``: 'auto', 'mvsnet', 'patchmatchnet').
    """
    ws = Workspace(out)
    if ws.scene_json.exists() and not overwrite:
        logger.info(f"views: {ws.scene_json} exists; skipped (use --overwrite to redo)")
        return ws.scene_json
    ws.scene_json.unlink(missing_ok=True)
    with timed() as info:
        scene = _build(conf, ws, from_mvsnet, cam_format)
        scene.meta["views_config"] = to_dict(conf)
        if from_mvsnet is None or Path(from_mvsnet).resolve() != ws.root.resolve():
            write_mvsnet_export(scene, ws.root, conf.mvsnet_depth_num)
        scene.to_json(ws.scene_json)
    stats = summarize(scene)
    ws.update_summary("views", {**stats, **info})
    ws.mark_done("views")
    logger.info(summary_line(stats, info["seconds"]))
    return ws.scene_json


def _build(conf: ViewsConfig, ws: Workspace, from_mvsnet: Path | None, cam_format: str) -> Scene:
    if from_mvsnet is not None:
        from .mvsnet_import import scene_from_mvsnet

        return scene_from_mvsnet(conf, Path(from_mvsnet), ws, cam_format)
    model = load_sparse(ws.sparse)
    missing = [n for n in model.names if not (ws.images / n).exists()]
    if missing:
        from ..errors import PatchreconError

        raise PatchreconError(f"{len(missing)} images of {ws.sparse} are missing from {ws.images} "
                              f"(first: {missing[0]}); rerun `patchrecon sfm` with --overwrite")
    scene = select_views(model, conf)
    scene.meta["source"] = "sfm"
    return scene


def summarize(scene: Scene) -> dict:
    """Counts and depth-range statistics of a selected scene (for summary.json and the closing line)."""
    v = scene.views
    dmin = np.array([x.depth_min for x in v], dtype=float)
    dmax = np.array([x.depth_max for x in v], dtype=float)
    nsrc = np.array([len(x.sources) for x in v])
    return {
        "views": len(v),
        "points": int(scene.meta.get("points", 0)),
        "mean_sources": round(float(nsrc.mean()), 2) if len(v) else 0.0,
        "min_sources": int(nsrc.min()) if len(v) else 0,
        "geometric_sources": sum(x.source_kind == "geometric" for x in v),
        "scene_ranges": sum(x.range_kind == "scene" for x in v),
        "depth_min": float(dmin.min()) if len(v) else None,
        "depth_max": float(dmax.max()) if len(v) else None,
        "median_depth_range": [float(np.median(dmin)), float(np.median(dmax))] if len(v) else None,
    }


def summary_line(stats: dict, seconds: float) -> str:
    med = stats["median_depth_range"] or [float("nan")] * 2
    return (f"views: {stats['views']} views, {stats['mean_sources']:.1f} sources each on average "
            f"(min {stats['min_sources']}), geometric fallback for {stats['geometric_sources']}, "
            f"scene-box depth range for {stats['scene_ranges']}; depth {stats['depth_min']:.4g}–"
            f"{stats['depth_max']:.4g} (median range {med[0]:.4g}–{med[1]:.4g}); {seconds:.1f} s")
