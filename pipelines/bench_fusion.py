"""Fusion benchmark: wall time and peak memory of `patchrecon fuse` on analytic depth maps.

The scene is a ground plane z = 0 with spheres on it, seen by cameras on a DTU-like arc (49 by
default, 1600x1200), every depth map computed exactly by ray casting (plus optional relative noise).
The workspace is generated in a child process, so the peak RSS printed is the fusion's own.

    .venv/bin/python pipelines/bench_fusion.py                    # 49 views, 1600x1200
    .venv/bin/python pipelines/bench_fusion.py --views 10 --width 400 --height 300

``make_workspace`` and ``surface_distance`` are also used by tests/test_fusion.py.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.io.pfm import write_pfm  # noqa: E402
from patchrecon.scene import Scene, View  # noqa: E402
from patchrecon.synthetic.cameras import look_at  # noqa: E402
from patchrecon.workspace import Workspace  # noqa: E402

SPHERES = ((0.0, 0.0, 0.4, 0.4), (0.6, 0.3, 0.2, 0.2), (-0.5, 0.5, 0.25, 0.25))
"""(cx, cy, cz, r) of the spheres standing on the ground plane z = 0."""


def arc_cameras(num_views: int, radius: float = 3.0, seed: int = 0, arc: float = 120.0) -> list[np.ndarray]:
    """Cameras on rows of an arc above the scene (azimuth 0–``arc``°, elevation 30–60°), jittered."""
    rng = np.random.default_rng(seed)
    rows = max(1, int(round(np.sqrt(num_views / 3))))
    per_row = int(np.ceil(num_views / rows))
    cams = []
    for k in range(num_views):
        r, c = divmod(k, per_row)
        az = np.deg2rad(arc * (c + 0.5) / per_row + rng.uniform(-2, 2))
        el = np.deg2rad(30.0 + 30.0 * (r + 0.5) / rows + rng.uniform(-2, 2))
        center = radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cams.append(look_at(center, np.array([0.0, 0.0, 0.2]) + rng.normal(0, 0.05, 3)))
    return cams


def render_depth(K: np.ndarray, E: np.ndarray, width: int, height: int,
                 spheres=SPHERES) -> tuple[np.ndarray, np.ndarray]:
    """Exact depth (H, W) float32 (0 = no hit) and world points (H, W, 3) of the plane+spheres scene."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera z = 1
    R, t = E[:, :3], E[:, 3]
    C = -R.T @ t
    dirs = rays_cam @ R  # world directions; a point at parameter s has camera depth s
    best = np.where(dirs[..., 2] < -1e-9, -C[2] / np.minimum(dirs[..., 2], -1e-9), np.inf)
    for cx, cy, cz, r in spheres:
        oc = C - np.array([cx, cy, cz])
        a = np.sum(dirs * dirs, -1)
        b = 2 * dirs @ oc
        disc = b * b - 4 * a * (oc @ oc - r * r)
        s = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        best = np.where((disc > 0) & (s > 0) & (s < best), s, best)
    depth = np.where(np.isfinite(best), best, 0.0)
    return depth.astype(np.float32), C + dirs * depth[..., None]


def surface_distance(points: np.ndarray, spheres=SPHERES) -> np.ndarray:
    """(N,) distance of world points (N, 3) to the plane+spheres surface."""
    d = np.abs(points[:, 2])
    for cx, cy, cz, r in spheres:
        d = np.minimum(d, np.abs(np.linalg.norm(points - [cx, cy, cz], axis=1) - r))
    return d


def texture(points: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR colours of world points (H, W, 3): a smooth, checker-modulated pattern."""
    check = (np.floor(points[..., 0] * 8) + np.floor(points[..., 1] * 8)) % 2
    base = 0.5 + 0.25 * np.sin(points * 7.0)
    return np.clip(255 * base * (0.6 + 0.4 * check[..., None]), 0, 255).astype(np.uint8)


def nearest_sources(centers: np.ndarray, k: int) -> list[list[int]]:
    """Sources of each camera: the ``k`` nearest other camera centres, nearest first."""
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    np.fill_diagonal(dist, np.inf)
    return [list(map(int, np.argsort(row)[:k])) for row in dist]


def make_workspace(root: Path, num_views: int = 6, width: int = 80, height: int = 60, seed: int = 0,
                   noise: float = 0.0, num_sources: int = 10, depth_scale: float = 1.0,
                   image_ext: str = ".png", arc: float = 120.0, spheres=SPHERES,
                   focal: float = 0.9) -> Workspace:
    """A workspace with scene.json, images, exact (or noisy) depth and confidence maps.

    ``noise``: relative Gaussian depth noise; ``depth_scale``: depth maps at this share of the
    image size (the images keep ``width`` x ``height``); ``arc``: azimuth span of the cameras;
    ``focal``: focal length in image widths (0.9: a 58° field of view; 4.5: a telephoto like dinoSR's).
    """
    ws = Workspace(root)
    rng = np.random.default_rng(seed)
    f = focal * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    cams = arc_cameras(num_views, seed=seed, arc=arc)
    centers = np.array([-E[:, :3].T @ E[:, 3] for E in cams])
    sources = nearest_sources(centers, min(num_sources, num_views - 1))
    views = [View(f"view_{i:03d}{image_ext}", width, height, K, E, 1.0, 6.0, src, [1.0] * len(src))
             for i, (E, src) in enumerate(zip(cams, sources, strict=True))]
    ws.images.mkdir(parents=True, exist_ok=True)
    for view in views:
        _write_view(ws, view, depth_scale, noise, rng, spheres)
    meta = {"synthetic": "plane+spheres", "spheres": [list(s) for s in spheres]}
    Scene(views, meta=meta).to_json(ws.scene_json)
    return ws


def _write_view(ws: Workspace, view: View, depth_scale: float, noise: float, rng, spheres) -> None:
    _, pts = render_depth(view.K, view.cam_from_world, view.width, view.height, spheres)
    cv2.imwrite(str(ws.images / view.name), texture(pts))
    w, h = int(round(view.width * depth_scale)), int(round(view.height * depth_scale))
    depth, _ = render_depth(view.scaled_K(w, h), view.cam_from_world, w, h, spheres)
    if noise:
        depth *= (1 + noise * rng.standard_normal(depth.shape)).astype(np.float32)
    write_pfm(ws.depth_path(view.stem), depth)
    write_pfm(ws.conf_path(view.stem), np.where(depth > 0, 0.9, 0.0).astype(np.float32))


def sample_points(path: Path, max_points: int = 2_000_000) -> np.ndarray:
    """At most ``max_points`` points (N, 3), evenly strided, of a fused.ply (read in chunks)."""
    from patchrecon.io.ply import read_ply

    return read_ply(path, max_points=max_points)["xyz"]


def run_fusion(ws: Path, conf) -> dict:
    """Fuse ``ws`` in this process; returns wall and CPU seconds (the machine may be shared), peak RSS,
    points and the distance of the points to the analytic surface."""
    from patchrecon import fusion
    from patchrecon.utils import peak_rss_mb

    t0, c0 = time.perf_counter(), time.process_time()
    path = fusion.main(conf, ws, overwrite=True)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    rss = peak_rss_mb()
    summary = Workspace(ws).read_summary()["fuse"]
    err = surface_distance(sample_points(path))
    return {"seconds": round(seconds, 1), "cpu_seconds": round(cpu, 1), "peak_rss_mb": round(rss, 1),
            "points": summary["points"],
            "mean_kept_share": round(float(np.mean(list(summary["kept_share"].values()))), 3),
            "surface_error_median": float(np.median(err)), "surface_error_p99": float(np.quantile(err, 0.99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=49)
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1200)
    ap.add_argument("--noise", type=float, default=0.002, help="relative depth noise")
    ap.add_argument("--out", type=Path, default=None, help="workspace (default: a temp folder)")
    ap.add_argument("--generate-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_fusion_"))
    if args.generate_only:
        make_workspace(out, args.views, args.width, args.height, noise=args.noise, image_ext=".jpg")
        return
    if not Workspace(out).scene_json.exists():
        t0 = time.perf_counter()
        subprocess.run([sys.executable, __file__, "--generate-only", "--out", str(out), "--views",
                        str(args.views), "--width", str(args.width), "--height", str(args.height),
                        "--noise", str(args.noise)], check=True)
        print(f"generated {args.views} views {args.width}x{args.height} in {time.perf_counter() - t0:.1f} s")
    from patchrecon.config import FusionConfig

    result = run_fusion(out, FusionConfig())
    print(json.dumps({"views": args.views, "size": [args.width, args.height], "workspace": str(out),
                      **result}))


if __name__ == "__main__":
    main()
