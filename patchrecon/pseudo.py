"""Pseudo-labels for self-training: the current network's depth, what fusion confirms, SfM points.

One labelling pass (``make_labels``) on a workspace:

1. depth of every view with the given network (``depth.view_inputs`` / ``depth.predict``, N1 views,
   longest side ``selfsup.max_image_size``: the size adaptation crops from), in fp32 (labels are
   targets at 0.3 %: bf16 depth labelled 0.12–0.14 instead of 0.20–0.28 of the pixels, less
   precisely — measured while the bf16 path made its relative poses in bf16, fixed in stop 28),
   out-of-range depths dropped, written to ``pseudo/depth/``; with
   ``selfsup.pseudo_complete`` those maps then go through the depth stage's planes pass and
   refinement (``complete_maps``);
2. fusion's verdict on those maps (``fusion.validated_depth``, N2 = ``selfsup.pseudo_min_views``,
   relative depth error ``selfsup.pseudo_max_depth_error``, the other thresholds from ``fusion``):
   a kept pixel is a label with its fused depth, weight ``min(1, (views − 1) / FULL_SUPPORT)``
   (views: the reference and its agreeing sources);
3. the SfM track points of ``sparse/`` (``selfsup.pseudo_sfm``), projected into each view of their
   track: depth = camera z at the nearest pixel, weight ``min(1, (track − 1) / FULL_SUPPORT) /
   (1 + (error / 1 px)²)``; a point replaces a fused label of lower weight.

Written per view, each file atomically, ``labels.json`` last (its presence marks a complete pass)::

    WS/pseudo/<stem>.npz          depth (h, w) float32 (0 = none), weight (h, w) float32 in [0, 1],
                                  kind (h, w) uint8: 0 none, 1 fusion, 2 SfM
    WS/pseudo/depth/<stem>.{depth,conf}.pfm   the labelling network's depth and confidence
    WS/pseudo/labels.json         round, network, step, per-view label counts
"""

from __future__ import annotations

import dataclasses
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import PipelineConfig
from .io.pfm import write_pfm
from .log import logger
from .scene import Scene
from .utils import timed
from .workspace import Workspace, atomic_path, write_json_atomic

FULL_SUPPORT = 4
"""Agreeing sources (fusion) or further track views (SfM) that give a label the full weight 1."""
MAX_SFM_ERROR = 2.0
"""SfM points with a larger mean reprojection error (pixels) are not used."""
FUSED, SFM = 1, 2


def pseudo_root(ws: Workspace) -> Path:
    return ws.root / "pseudo"


def label_path(ws: Workspace, stem: str) -> Path:
    return pseudo_root(ws) / f"{stem}.npz"


@dataclass(frozen=True)
class LabelMaps(Workspace):
    """The workspace as fusion reads it, with the labelling pass's depth maps as its ``depth/``."""

    depth = property(lambda self: self.root / "pseudo" / "depth")


# ---------------------------------------------------------------------------------------------
# 1. the depth pass


def depth_pass(conf: PipelineConfig, ws: Workspace, scene: Scene, model: torch.nn.Module,
               device: torch.device) -> list[int]:
    """Depth + confidence of every usable view into ``pseudo/depth/``; returns the views done."""
    from . import depth as dp

    dconf = dataclasses.replace(conf.depth, max_image_size=conf.selfsup.max_image_size)
    maps, fallback, done = LabelMaps(ws.root), dp.scene_range(scene), []
    dp.scene_uses_compiled_kernels(conf.model, dconf, scene.views)
    model.eval()
    for i, view in enumerate(scene.views):
        try:
            inp = dp.view_inputs(ws, scene, i, dconf, fallback)
        except dp.UnusableView as e:
            logger.info(f"pseudo-labels: skipping {e}")
            continue
        d, c = dp.predict(model, inp, device, False)
        dp.drop_out_of_range(d, c, inp.bounds)
        write_pfm(maps.depth_path(view.stem), d)
        write_pfm(maps.conf_path(view.stem), c)
        done.append(i)
    if conf.selfsup.pseudo_complete and done:
        complete_maps(conf, maps, scene, done)
    return done


def complete_maps(conf: PipelineConfig, maps: Workspace, scene: Scene, done: list[int]) -> None:
    """The depth stage's last pass on the labelling maps (``selfsup.pseudo_complete``): planes, sky
    and refinement (``depth.planes``, ``depth.refine``) of every view in ``done``, all computed from
    the network's maps before any is rewritten (each view's pass reads its sources' maps)."""
    from .fusion import MapStore
    from .planes import complete_views

    store = MapStore(maps, scene, capacity=conf.fusion.num_sources + 2)
    out = complete_views(store, done, conf.fusion, conf.depth.planes, conf.depth.refine)
    for i, (d, c) in out.items():
        write_pfm(maps.depth_path(scene.views[i].stem), d)
        write_pfm(maps.conf_path(scene.views[i].stem), c)


# ---------------------------------------------------------------------------------------------
# 2. fusion's verdict, 3. SfM points


def fused_labels(conf: PipelineConfig, ws: Workspace, scene: Scene, done: list[int]
                 ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """View → (fused depth (h, w), weight (h, w)) of the pixels fusion keeps."""
    from .fusion import MapStore, validated_depth
    from .planes import sources_among

    sc = conf.selfsup
    fconf = dataclasses.replace(conf.fusion, min_consistent_views=sc.pseudo_min_views, merge=False,
                                max_depth_error=sc.pseudo_max_depth_error or conf.fusion.max_depth_error)
    store = MapStore(LabelMaps(ws.root), scene, capacity=fconf.num_sources + 2,
                     normal_radius=fconf.normal_radius)
    out = {}
    for i, sources in sources_among(scene, done, fconf.num_sources).items():
        d, views = validated_depth(store, i, sources, fconf)
        out[i] = (d, support_weight(views))
    return out


def support_weight(count: np.ndarray) -> np.ndarray:
    """Label weight from the number of views behind it (the reference / first view included).

    Example:
        >>> support_weight(np.array([0, 2, 3, 5, 9])).tolist()
        [0.0, 0.25, 0.5, 1.0, 1.0]
    """
    return np.clip((np.asarray(count, np.float32) - 1) / FULL_SUPPORT, 0, 1).astype(np.float32)


@dataclass
class SfmPoints:
    """The SfM observations of one view at the label size."""

    uv: np.ndarray
    """(N, 2) int pixel (column, row)."""
    depth: np.ndarray
    """(N,) camera z."""
    weight: np.ndarray
    """(N,) in (0, 1]."""

    def agreement(self, depth: np.ndarray, tolerance: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """A depth map (H, W) at this size against the observations → (within (N,) bool: the map's
        depth within ``tolerance`` · z of the point's, valid (N,) bool: the map has a depth there)."""
        d = depth[self.uv[:, 1], self.uv[:, 0]]
        valid = d > 0
        return valid & (np.abs(d - self.depth) < tolerance * self.depth), valid


def sfm_labels(ws: Workspace, scene: Scene, sizes: dict[int, tuple[int, int]]) -> dict[int, SfmPoints]:
    """Every view's SfM track points projected at its label size (h, w); {} without ``sparse/``."""
    from .errors import PatchreconError
    from .io.colmap import read_model

    try:
        rec = read_model(ws.sparse)
    except PatchreconError:
        logger.info(f"pseudo-labels: no SfM model in {ws.sparse}, fused depths only")
        return {}
    index = {v.name: i for i, v in enumerate(scene.views)}
    views = {im_id: index.get(im.name) for im_id, im in rec.images.items()}
    per_view: dict[int, list[tuple[np.ndarray, float]]] = {i: [] for i in sizes}
    for p in rec.points3D.values():
        if not p.error <= MAX_SFM_ERROR:
            continue
        track = [views.get(e.image_id) for e in p.track.elements]
        w = float(support_weight(len(track))) / (1 + float(p.error) ** 2)
        for i in {i for i in track if i in per_view}:
            per_view[i].append((np.asarray(p.xyz, np.float64), w))
    return {i: _project(scene.views[i], sizes[i], obs) for i, obs in per_view.items() if obs}


def _project(view, size: tuple[int, int], obs: list[tuple[np.ndarray, float]]) -> SfmPoints:
    """World points with weights → the ones inside the view (h, w) and its depth range."""
    h, w = size
    X = np.stack([o[0] for o in obs])
    weight = np.array([o[1] for o in obs], np.float32)
    P = X @ view.R.T + view.t
    z = P[:, 2]
    x = P @ view.scaled_K(w, h).T
    uv = np.rint(x[:, :2] / np.where(np.abs(x[:, 2:]) > 1e-12, x[:, 2:], 1e-12)).astype(np.int64)
    lo, hi = view.depth_min or 0.0, view.depth_max or np.inf
    ok = (z > 0) & (z >= lo) & (z <= hi) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return SfmPoints(uv[ok], z[ok].astype(np.float32), weight[ok])


def combine(fused: tuple[np.ndarray, np.ndarray], sfm: SfmPoints | None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth, weight, kind) maps (h, w): fused labels, SfM points where they weigh more."""
    depth, weight = fused[0].copy(), np.where(fused[0] > 0, fused[1], 0).astype(np.float32)
    kind = np.where(weight > 0, FUSED, 0).astype(np.uint8)
    if sfm is not None and len(sfm.depth):
        order = np.argsort(sfm.weight)  # the heaviest point of a pixel is written last
        u, v = sfm.uv[order, 0], sfm.uv[order, 1]
        better = sfm.weight[order] >= weight[v, u]
        u, v = u[better], v[better]
        depth[v, u], weight[v, u], kind[v, u] = sfm.depth[order][better], sfm.weight[order][better], SFM
    return depth, weight, kind


# ---------------------------------------------------------------------------------------------
# The pass


def write_labels(path: Path, depth: np.ndarray, weight: np.ndarray, kind: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, depth=depth.astype(np.float32), weight=weight.astype(np.float32), kind=kind)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())


def existing_labels(ws: Workspace, scene: Scene, key: dict) -> dict[int, Path] | None:
    """The label files of a finished pass made with ``key`` (round, network, step), or None."""
    meta = pseudo_root(ws) / "labels.json"
    if not meta.exists():
        return None
    info = json.loads(meta.read_text())
    if {k: info.get(k) for k in key} != key:
        return None
    files = {i: label_path(ws, scene.views[i].stem) for i in info["views"]}
    return files if all(p.exists() for p in files.values()) else None


def label_settings(conf: PipelineConfig) -> list:
    """The settings a finished labelling pass must match to be reused (part of its ``key``)."""
    sc = conf.selfsup
    out = [sc.max_image_size, sc.pseudo_min_views, sc.pseudo_max_depth_error, sc.pseudo_sfm,
           conf.depth.num_views]
    if sc.pseudo_complete:  # completed labels also depend on the passes' settings
        out.append(json.dumps([dataclasses.asdict(conf.depth.planes), dataclasses.asdict(conf.depth.refine)],
                              sort_keys=True))
    return out


def label_key(r: int, source: str, digest: str, step: int, conf: PipelineConfig) -> dict:
    """What a labelling pass is made of (``make_labels``' ``key``): round ``r``, the start network
    (``source`` path and ``digest`` of its file: ``default.pt`` is one path for every generation),
    the training ``step`` of the labelling network and ``label_settings``."""
    return {"round": r, "start_weights": source, "start_digest": digest, "step": step,
            "settings": label_settings(conf)}


def make_labels(conf: PipelineConfig, ws: Workspace, model: torch.nn.Module, device: torch.device,
                key: dict) -> tuple[dict[int, Path], dict]:
    """One labelling pass with ``model`` (module docstring) → (view index → label file, summary).

    ``key`` (round, network, step) is stored in ``labels.json``; a finished pass with the same key is
    reused (resume)."""
    from .depth import fill_sources

    scene = Scene.from_json(ws.scene_json)
    fill_sources(scene, max(conf.depth.num_views - 1, conf.fusion.num_sources))  # scene.json without any
    found = existing_labels(ws, scene, key)
    if found is not None:
        logger.info(f"pseudo-labels of round {key.get('round')} exist: reusing them")
        return found, json.loads((pseudo_root(ws) / "labels.json").read_text()).get("summary", {})
    (pseudo_root(ws) / "labels.json").unlink(missing_ok=True)
    with timed() as info:
        done = depth_pass(conf, ws, scene, model, device)
        fused = fused_labels(conf, ws, scene, done)
        sizes = {i: d.shape for i, (d, _) in fused.items()}
        sfm = sfm_labels(ws, scene, sizes) if conf.selfsup.pseudo_sfm else {}
        files, counts = {}, {"pixels": 0, "fused": 0, "sfm": 0}
        for i, maps in fused.items():
            depth, weight, kind = combine(maps, sfm.get(i))
            files[i] = label_path(ws, scene.views[i].stem)
            write_labels(files[i], depth, weight, kind)
            counts["pixels"] += depth.size
            counts["fused"] += int((kind == FUSED).sum())
            counts["sfm"] += int((kind == SFM).sum())
    summary = {"views": len(files), "fused_share": round(counts["fused"] / max(counts["pixels"], 1), 4),
               "sfm_pixels": counts["sfm"], "seconds": info["seconds"]}
    write_json_atomic(pseudo_root(ws) / "labels.json", {**key, "views": sorted(files), "summary": summary})
    logger.info(f"pseudo-labels (round {key.get('round')}): {summary['fused_share']:.1%} of the pixels "
                f"confirmed by fusion, {counts['sfm']} SfM pixels, {info['seconds']:.0f} s")
    return files, summary
