"""Read whatever a workspace holds into plain data for the report and the viewer.

Every part is optional: a workspace made by `sfm` alone has photos, a sparse model and no depth;
the report shows what exists and lists what is missing (``Contents.missing``), each with the
command that makes it. Only files the stages wrote are read (see ``patchrecon.workspace``).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import PatchreconError
from ..workspace import Workspace
from .config import ReportConfig


@dataclass
class ViewEntry:
    """One camera of the workspace and the files the stages wrote for it."""

    name: str
    stem: str
    width: int
    height: int
    K: np.ndarray
    """(3, 3) intrinsics of the undistorted image (OpenCV pixel centres)."""
    cam_from_world: np.ndarray
    """(3, 4) world→camera [R|t]."""
    sources: list[str] = field(default_factory=list)
    """Source view names, best first (empty before the views stage)."""
    depth_range: tuple[float, float] | None = None
    range_kind: str = ""
    image: Path | None = None
    depth: Path | None = None
    conf: Path | None = None
    kept_share: float | None = None
    """Share of its pixels fusion kept or merged (summary.json), None before fusion."""

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        R, t = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return -R.T @ t


@dataclass
class Contents:
    """Everything the report can show; None / empty where the workspace lacks it."""

    root: Path
    summary: dict
    config_text: str | None
    views: list[ViewEntry]
    cameras_from: str
    """'scene.json', 'sparse/' or '' (no cameras)."""
    cloud: dict | None
    """{'xyz' (N, 3), 'colors' (N, 3) uint8 | None, 'count': points in the file, 'label'}."""
    mesh: dict | None
    """{'vertices' (V, 3), 'faces' (F, 3), 'colors' (V, 3) uint8 | None, 'faces_total'}."""
    loss: list[dict]
    """Rows of logs/selfsup_log.csv (step, total and each term), empty when absent."""
    missing: list[str]
    warnings: list[str]


def collect(root: Path, conf: ReportConfig | None = None) -> Contents:
    """Read the workspace ``root`` (any stage may be missing)."""
    conf = conf or ReportConfig()
    ws = Workspace(Path(root))
    if not ws.root.is_dir():
        raise PatchreconError(f"workspace {ws.root} does not exist")
    problems: list[str] = []
    summary = read_summary(ws, problems)
    views, cameras_from = read_views(ws, summary, problems)
    cloud = read_cloud(ws, conf.max_points, problems)
    mesh = read_mesh(ws, conf.max_faces, problems)
    contents = Contents(ws.root, summary, _read_text(ws.config_yaml), views, cameras_from, cloud, mesh,
                        read_loss(ws.logs / "selfsup_log.csv"), [], [])
    contents.missing = find_missing(ws, contents)
    contents.warnings = problems + find_warnings(summary, views)
    return contents


def read_summary(ws: Workspace, problems: list[str]) -> dict:
    """summary.json, {} (and a problem) when it cannot be read."""
    try:
        summary = ws.read_summary()
    except (OSError, ValueError) as e:
        problems.append(f"cannot read {ws.summary_json}: {e}")
        return {}
    return summary if isinstance(summary, dict) else {}


def _read_text(path: Path) -> str | None:
    return path.read_text() if path.is_file() else None


def read_views(ws: Workspace, summary: dict, problems: list[str]) -> tuple[list[ViewEntry], str]:
    """Views from scene.json (with sources and ranges), else the cameras of sparse/, else none."""
    if ws.scene_json.is_file():
        try:
            return _scene_views(ws, summary), "scene.json"
        except PatchreconError as e:
            problems.append(str(e))
    if ws.sparse.is_dir():
        try:
            return _sparse_views(ws), "sparse/"
        except PatchreconError as e:
            problems.append(f"cannot read the cameras of {ws.sparse}: {e}")
    return [], ""


def _scene_views(ws: Workspace, summary: dict) -> list[ViewEntry]:
    from ..scene import Scene

    scene = Scene.from_json(ws.scene_json)
    kept = summary.get("fuse", {}).get("kept_share", {})
    out = []
    for v in scene.views:
        rng = (float(v.depth_min), float(v.depth_max)) if v.depth_min and v.depth_max else None
        names = [scene.views[s].name for s in v.sources if 0 <= s < len(scene.views)]
        out.append(_with_files(ws, ViewEntry(v.name, v.stem, v.width, v.height, v.K, v.cam_from_world,
                                             names, rng, v.range_kind, kept_share=kept.get(v.stem))))
    return out


def _sparse_views(ws: Workspace) -> list[ViewEntry]:
    from ..evaluation.masks import load_cameras

    out = []
    for c in load_cameras(ws.sparse):
        stem = Path(c.name).with_suffix("").as_posix().replace("/", "__")
        out.append(_with_files(ws, ViewEntry(c.name, stem, int(c.width), int(c.height),
                                             np.asarray(c.K), np.asarray(c.cam_from_world))))
    return out


def _with_files(ws: Workspace, v: ViewEntry) -> ViewEntry:
    def present(p: Path) -> Path | None:
        return p if p.is_file() else None

    v.image, v.depth, v.conf = present(ws.images / v.name), present(ws.depth_path(v.stem)), \
        present(ws.conf_path(v.stem))
    return v


def read_cloud(ws: Workspace, max_points: int, problems: list[str]) -> dict | None:
    """The fused cloud (an even subsample), else the SfM points, else None."""
    from ..io.ply import read_ply

    if ws.fused_ply.is_file():
        try:
            ply = read_ply(ws.fused_ply, max_points=max_points)
            return {"xyz": ply["xyz"], "colors": ply["colors"], "count": ply["count"], "label": "fused cloud"}
        except PatchreconError as e:
            problems.append(str(e))
    return _sparse_points(ws, max_points)


def _sparse_points(ws: Workspace, max_points: int) -> dict | None:
    if not ws.sparse.is_dir():
        return None
    from ..io.colmap import read_model

    try:
        rec = read_model(ws.sparse)
    except PatchreconError:
        return None
    pts = list(rec.points3D.values())
    if not pts:
        return None
    pts = pts[::max(1, len(pts) // max_points)]
    xyz = np.array([p.xyz for p in pts], np.float64)
    colors = np.array([p.color for p in pts], np.uint8)
    return {"xyz": xyz, "colors": colors, "count": len(rec.points3D), "label": "SfM points"}


def read_mesh(ws: Workspace, max_faces: int, problems: list[str]) -> dict | None:
    """mesh.ply (decimated to ``max_faces``) or None."""
    if not ws.mesh_ply.is_file():
        return None
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(ws.mesh_ply))
    total = len(mesh.triangles)
    if total == 0:
        problems.append(f"{ws.mesh_ply} holds no triangles (or cannot be read)")
        return None
    if total > max_faces:
        mesh = mesh.simplify_quadric_decimation(max_faces)
    colors = np.asarray(mesh.vertex_colors)
    return {"vertices": np.asarray(mesh.vertices), "faces": np.asarray(mesh.triangles),
            "colors": (np.clip(colors, 0, 1) * 255).astype(np.uint8) if len(colors) else None,
            "faces_total": total}


def read_loss(path: Path) -> list[dict]:
    """The self-supervision log as rows of floats (step, seconds, total, terms); [] when absent."""
    if not path.is_file():
        return []
    rows = []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            try:
                rows.append({k: float(v) for k, v in row.items() if v not in ("", None)})
            except ValueError:
                continue
    return rows


MISSING = [
    ("photos", "images/", "run `patchrecon sfm IMAGES WS`"),
    ("cameras", "sparse/ or scene.json", "run `patchrecon sfm IMAGES WS`"),
    ("sources and depth ranges", "scene.json", "run `patchrecon views WS`"),
    ("depth maps", "depth/", "run `patchrecon depth WS`"),
    ("fused cloud", "fused.ply", "run `patchrecon fuse WS`"),
    ("mesh", "mesh.ply", "run `patchrecon mesh WS` (or `run --mesh`)"),
    ("self-supervision loss curve", "logs/selfsup_log.csv", "run `patchrecon selfsupervise WS`"),
]


def find_missing(ws: Workspace, c: Contents) -> list[str]:
    """One line per part the workspace lacks: what, which file, which command makes it."""
    have = {
        "photos": any(v.image for v in c.views) or (ws.images.is_dir() and any(ws.images.iterdir())),
        "cameras": bool(c.views),
        "sources and depth ranges": c.cameras_from == "scene.json",
        "depth maps": any(v.depth for v in c.views),
        "fused cloud": c.cloud is not None and c.cloud["label"] == "fused cloud",
        "mesh": c.mesh is not None,
        "self-supervision loss curve": bool(c.loss),
    }
    return [f"{what} ({path}): {how}" for what, path, how in MISSING if not have[what]]


def find_warnings(summary: dict, views: list[ViewEntry]) -> list[str]:
    """Warnings recorded by the run plus those the summary implies (unregistered photos, views
    without depth or confidence)."""
    out = list(summary.get("run", {}).get("warnings", []))
    sfm = summary.get("sfm", {})
    if sfm.get("images") and sfm.get("registered", sfm["images"]) < sfm["images"]:
        out.append(f"SfM registered {sfm['registered']} of {sfm['images']} photos")
    fuse = summary.get("fuse", {})
    if fuse.get("views_missing"):
        out.append(f"no depth map for {len(fuse['views_missing'])} views: {', '.join(fuse['views_missing'])}")
    if fuse.get("views_without_confidence"):
        out.append(f"no confidence map for {len(fuse['views_without_confidence'])} views (taken as 1)")
    with_depth = sum(v.depth is not None for v in views)
    if 0 < with_depth < len(views):
        out.append(f"depth maps for {with_depth} of {len(views)} views")
    return list(dict.fromkeys(out))
