"""Held-out photos: how well a scene's cloud predicts a photo that neither its depth maps nor its
fusion saw — the check used on real scenes without ground-truth geometry (PSNR where the cloud
covers the photo, and how much of it it covers), so fusion or depth settings can be compared there.

For each held-out view k of a finished workspace (its cameras registered with the others): a copy of
the scene without k, the depth maps of the views that used k as a source recomputed (the others are
linked), each fusion variant fused, and the cloud rendered into k's camera — points as one-pixel
splats, those behind a nearer splat within ``--occlusion`` px hidden — and compared with k's photo.

    .venv/bin/python pipelines/eval_heldout.py WS --out /tmp/ho --holdout 100_7102 100_7105 \\
        --variant default: --variant s50:fusion.adaptive_share=0.5

Depth settings apply to the recomputed maps with ``--set`` (compare them on two workspaces whose
other maps were made with the same settings).

Prints one JSON line per (held-out view, variant): points, coverage (share of the photo's pixels a
visible point lands on; of its foreground with ``--foreground N``: pixels brighter than N grey
levels), psnr over the covered pixels, the mean absolute error there. Writes OUT/results.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.evaluation.masks import project_pixels  # noqa: E402
from patchrecon.scene import Scene  # noqa: E402
from patchrecon.workspace import Workspace  # noqa: E402


def scene_without(scene: Scene, k: int) -> Scene:
    """The scene minus view ``k``: source indices renumbered, ``k`` dropped from every source list."""
    def renum(i: int) -> int:
        return i - 1 if i > k else i

    views = []
    for i, v in enumerate(scene.views):
        if i == k:
            continue
        keep = [j for j, s in enumerate(v.sources) if s != k]
        scores = [v.scores[j] for j in keep] if len(v.scores) == len(v.sources) else v.scores
        views.append(replace(v, sources=[renum(v.sources[j]) for j in keep], scores=scores))
    return Scene(views, meta={**scene.meta, "held_out": scene.views[k].name})


def prepare(ws: Workspace, k: int, out: Path, num_views: int) -> Workspace:
    """OUT/<stem of k>: images and sparse linked, the scene without k, the depth maps of the views
    that did not use k as one of their ``num_views`` - 1 sources linked (the network's own maps where the
planes pass kept them: the sub-workspace's depth stage runs that pass itself; the rest are computed
later)."""
    from patchrecon.depth import output_paths
    from patchrecon.planes import NetworkMaps

    scene = Scene.from_json(ws.scene_json)
    sub = Workspace(out / scene.views[k].stem)
    sub.root.mkdir(parents=True, exist_ok=True)
    for name in ("images", "sparse"):
        link = sub.root / name
        if not link.exists() and (ws.root / name).exists():
            link.symlink_to((ws.root / name).resolve())
    scene_without(scene, k).to_json(sub.scene_json)
    network = NetworkMaps(ws.root)  # the network's own maps where the planes pass rewrote depth/
    for i, v in enumerate(scene.views):
        if i == k or k in v.sources[:num_views - 1]:
            continue
        sources = output_paths(ws, v)
        for key, path in (("depth", network.depth_path(v.stem)), ("conf", network.conf_path(v.stem))):
            if path.exists():
                sources[key] = path
        for src, dst in zip(sources.values(), output_paths(sub, v).values(), strict=True):
            dst.parent.mkdir(parents=True, exist_ok=True)
            if src.exists() and not dst.exists():
                dst.symlink_to(src.resolve())
    return sub


def render(points: np.ndarray, colors: np.ndarray, view, height: int, width: int,
           occlusion: int) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) with colours (N, 3) 0..255 seen from ``view`` at (height, width) → (image (H, W, 3)
    float32 RGB, covered (H, W) bool): the nearest splat per pixel; a point farther than 1 % behind
    the nearest splat within ``occlusion`` px is hidden (it shows through a hole of the surface)."""
    inside, row, col, z = project_pixels(points, view, height, width)
    idx = np.flatnonzero(inside)
    pix = row[idx].astype(np.int64) * width + col[idx].astype(np.int64)
    zbuf = np.full(height * width, np.inf, np.float32)
    np.minimum.at(zbuf, pix, z[idx].astype(np.float32))
    near = cv2.erode(zbuf.reshape(height, width), np.ones((2 * occlusion + 1,) * 2, np.uint8)).reshape(-1)
    vis = z[idx] <= near[pix] * 1.01
    pix, idx = pix[vis], idx[vis]
    count = np.bincount(pix, minlength=height * width).astype(np.float32)
    img = np.stack([np.bincount(pix, weights=colors[idx, c], minlength=height * width) for c in range(3)], 1)
    covered = count > 0
    img[covered] /= count[covered, None]
    return img.reshape(height, width, 3).astype(np.float32), covered.reshape(height, width)


def compare(ws: Workspace, view, cloud_path: Path, max_size: int, occlusion: int, foreground: float) -> dict:
    """Coverage, PSNR and mean absolute error of the cloud rendered into ``view`` against its photo."""
    from patchrecon.io.ply import read_ply

    photo = cv2.cvtColor(cv2.imread(str(ws.images / view.name)), cv2.COLOR_BGR2RGB)
    s = min(1.0, max_size / max(photo.shape[:2]))
    h, w = round(photo.shape[0] * s), round(photo.shape[1] * s)
    photo = cv2.resize(photo, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    ply = read_ply(cloud_path)
    img, covered = render(ply["xyz"], ply["colors"].astype(np.float32), view, h, w, occlusion)
    region = photo.max(axis=2) > foreground if foreground > 0 else np.ones((h, w), bool)
    err = (img - photo)[covered & region]
    mse = float((err ** 2).mean()) if err.size else float("nan")
    return {"points": len(ply["xyz"]), "coverage": round(float((covered & region).sum() / region.sum()), 4),
            "psnr": round(10 * np.log10(255.0 ** 2 / mse), 3) if err.size else None,
            "mae": round(float(np.abs(err).mean()), 3) if err.size else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--holdout", nargs="+", required=True, help="stems of the views to hold out")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=V,KEY=V",
                    help="fusion/depth settings to compare (repeatable; default: the defaults)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="settings of the recomputed depth maps and of every variant "
                    "(e.g. depth.ground_prior=true)")
    ap.add_argument("--max-size", type=int, default=800, help="longest side the photo is compared at")
    ap.add_argument("--occlusion", type=int, default=2)
    ap.add_argument("--foreground", type=float, default=0.0)
    args = ap.parse_args(argv)
    from patchrecon import depth, fusion
    from patchrecon.cli.app import build_config
    from patchrecon.log import setup_logging

    setup_logging(False)
    ws = Workspace(args.workspace)
    scene = Scene.from_json(ws.scene_json)
    stems = [v.stem for v in scene.views]
    variants = [(v.partition(":")[0], [s for s in v.partition(":")[2].split(",") if s])
                for v in (args.variant or ["default:"])]
    results = []
    for stem in args.holdout:
        if stem not in stems:
            raise SystemExit(f"no view {stem!r} in {ws.scene_json}")
        k = stems.index(stem)
        base = build_config("default", None, args.sets)
        sub = prepare(ws, k, args.out, base.depth.num_views)
        depth.main(base.depth, base.model, sub.root, fusion=base.fusion)
        for name, sets in variants:
            conf = build_config("default", None, [*args.sets, *sets])
            ply = sub.root / f"{name}.ply"
            fusion.fuse_scene(Scene.from_json(sub.scene_json), sub, conf.fusion, ply)
            rec = {"holdout": stem, "variant": name,
                   **compare(ws, scene.views[k], ply, args.max_size, args.occlusion, args.foreground)}
            results.append(rec)
            print(json.dumps(rec), flush=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
