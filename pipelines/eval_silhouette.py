"""Silhouette checks of a reconstruction of an object on a black background (templeSR, dinoSR):
share of fused points inside the object's silhouette in every photo (masks from the workspace's own
undistorted images, so any frame works: SfM or GT cameras), the same for mesh vertices, and the
peer's (OpenMVS) cloud in the same frame when given.

    .venv/bin/python pipelines/eval_silhouette.py WORKSPACE [--only dinoSR_good_silhouette_images.txt]
        [--peer ../shared/data/peer_openmvs/templeSR/openmvs_dense.ply] [--dilate 2]

Prints one JSON line per cloud: points, inside_share (inside every silhouette it lands in, masks
grown by ``--dilate`` px), per_photo_inside (mean over photos of the share of the points landing in
that photo that fall on the object).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.evaluation.masks import Camera, project_pixels, visual_hull_share  # noqa: E402
from patchrecon.io.ply import read_ply  # noqa: E402
from patchrecon.scene import Scene  # noqa: E402
from patchrecon.workspace import Workspace  # noqa: E402

BLACK = 20
"""Grey level below which a pixel is background (the sets' black cloth)."""


def object_masks(ws: Workspace, only: set[str] | None) -> tuple[list[Camera], list[np.ndarray]]:
    """Foreground masks (> BLACK, closed 5x5) of the workspace images, with their cameras."""
    cams, masks = [], []
    for v in Scene.from_json(ws.scene_json).views:
        if only and Path(v.name).name not in only:
            continue
        img = cv2.imread(str(ws.images / v.name), cv2.IMREAD_GRAYSCALE)
        fg = cv2.morphologyEx((img > BLACK).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        cams.append(Camera(v.name, v.K, v.cam_from_world, v.width, v.height))
        masks.append(fg > 0)
    return cams, masks


def per_photo_inside(points: np.ndarray, cams: list[Camera], masks: list[np.ndarray], dilate: int) -> float:
    """Mean over photos of the share of the points landing in a photo that land on the object."""
    shares = []
    kernel = np.ones((2 * dilate + 1, 2 * dilate + 1), np.uint8)
    for cam, mask in zip(cams, masks, strict=True):
        m = cv2.dilate(mask.astype(np.uint8), kernel) > 0 if dilate else mask
        inside, row, col, _ = project_pixels(points, cam, *m.shape)
        idx = np.flatnonzero(inside)
        if len(idx):
            shares.append(float(m[row[idx].astype(int), col[idx].astype(int)].mean()))
    return float(np.mean(shares)) if shares else float("nan")


def report(name: str, points: np.ndarray, cams, masks, dilate: int) -> dict:
    hull = visual_hull_share(points, cams, masks, dilate=dilate)
    return {"cloud": name, "points": len(points), "inside_share": round(hull["inside_share"], 4),
            "per_photo_inside": round(per_photo_inside(points, cams, masks, dilate), 4)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--only", type=Path, default=None, help="file listing the photos with a clean silhouette")
    ap.add_argument("--peer", type=Path, default=None)
    ap.add_argument("--cloud", type=Path, action="append", default=[], help="more clouds (default fused.ply)")
    ap.add_argument("--dilate", type=int, default=2)
    args = ap.parse_args(argv)
    ws = Workspace(args.workspace)
    only = set(args.only.read_text().split()) if args.only else None
    cams, masks = object_masks(ws, only)
    clouds = args.cloud or [ws.fused_ply]
    for path in clouds:
        print(json.dumps(report(str(path), read_ply(path)["xyz"], cams, masks, args.dilate)))
    if ws.mesh_ply.is_file():
        import open3d as o3d

        verts = np.asarray(o3d.io.read_triangle_mesh(str(ws.mesh_ply)).vertices)
        print(json.dumps(report("mesh vertices", verts, cams, masks, args.dilate)))
    if args.peer:
        print(json.dumps(report(f"peer {args.peer}", read_ply(args.peer)["xyz"], cams, masks, args.dilate)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
