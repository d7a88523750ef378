"""Fusion study: the network's depth maps computed once per synthetic scene, then fused with several
fusion settings and each cloud evaluated against the exact ground truth (F-score, accuracy,
completeness, point count, time).

Scenes are ``synthetic.generate`` presets (known cameras from ``gt_colmap``, no adaptation, the
shipped checkpoint); depth maps are kept in OUT/ws/<scene>/ between runs, so only fusion reruns.

    .venv/bin/python pipelines/fusion_study.py --out /tmp/fstudy --seeds 11 \\
        --variant n2=2:fusion.min_consistent_views=2 --variant default:
    .venv/bin/python pipelines/fusion_study.py --out /tmp/fstudy --presets weak,rich --views 6

A variant is ``name:key=value,key=value`` (config keys of the ``fusion`` section; empty = defaults).
Prints a markdown table (one row per scene × variant) and writes OUT/results.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.config import preset as config_preset  # noqa: E402
from patchrecon.config import replace_path  # noqa: E402

ALL_PRESETS = ("rich", "weak", "lighting", "specular", "noisy", "facade", "facade_weak", "plane", "hard")


def prepare(preset: str, seed: int, views: int, width: int, height: int, out: Path,
            sets: list[str] | None = None) -> tuple[Path, Path]:
    """Scene folder and a workspace with depth maps (GT cameras, shipped network, no adaptation;
    ``sets``: ``depth.*`` overrides, e.g. of its last pass, which reruns when they change)."""
    from patchrecon import depth, sfm, synthetic
    from patchrecon import views as views_stage
    from patchrecon.cli.app import build_config

    name = f"{preset}-s{seed}-{views}v-{width}x{height}"
    scene = synthetic.generate(preset, out / "scenes" / name, seed=seed, num_views=views,
                               width=width, height=height)
    ws = out / "ws" / name
    conf = build_config("default", None, sets)
    if not (ws / "depth").is_dir() or not any((ws / "depth").glob("*.depth.pfm")):
        sfm.main(conf.sfm, scene / "images", ws, cameras=scene / "gt_colmap")
        views_stage.main(conf.views, ws)
    depth.main(conf.depth, conf.model, ws, fusion=conf.fusion)
    return scene, ws


def parse_variant(text: str) -> tuple[str, list[tuple[str, str]]]:
    """'name:key=v,key=v' → (name, [(fusion.key, v)])."""
    name, _, rest = text.partition(":")
    sets = []
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        sets.append((k if k.startswith("fusion.") else f"fusion.{k}", v))
    return name, sets


def fuse_variant(ws: Path, sets: list[tuple[str, str]], out_ply: Path) -> tuple[dict, float]:
    """Fuse the workspace's depth maps with the overrides into ``out_ply``; (stats, seconds)."""
    import yaml

    from patchrecon.fusion import fuse_scene
    from patchrecon.scene import Scene
    from patchrecon.workspace import Workspace

    conf = config_preset("default")
    for k, v in sets:
        replace_path(conf, k, yaml.safe_load(v))
    w = Workspace(ws)
    t0 = time.perf_counter()
    stats = fuse_scene(Scene.from_json(w.scene_json), w, conf.fusion, out_ply)
    return stats, time.perf_counter() - t0


def evaluate(scene: Path, ply: Path) -> dict:
    from patchrecon.evaluation import evaluate_cloud, read_points

    pts = read_points(ply)
    if len(pts) == 0:
        return {"points": 0}
    e = evaluate_cloud(pts, read_points(scene / "gt_points.ply"), ("1", "2", "5"), max_dist=20.0, density=0.2)
    return {"points": len(pts), "acc": e["accuracy"], "comp": e["completeness"], "overall": e["overall"],
            "F1": e["fscore"]["1"], "F2": e["fscore"]["2"], "F5": e["fscore"]["5"],
            "P2": e["precision"]["2"], "R2": e["recall"]["2"]}


def depth_metrics(scene: Path, ws: Path) -> dict:
    """Share of pixels within 1 % of GT depth (all, weakly textured) and abs-rel of the depth maps."""
    from patchrecon.evaluation import evaluate_depth_dirs

    out = {}
    for key, region in (("all", None), ("weak", scene / "weak_masks")):
        if region is not None and not region.is_dir():
            continue
        m = evaluate_depth_dirs(ws / "depth", scene / "gt_depth", region)["overall"]
        out[key] = {"within1": round(m["within"]["1"], 4), "within2": round(m["within"]["2"], 4),
                    "abs_rel": round(m["abs_rel"], 4)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--presets", default=",".join(ALL_PRESETS))
    ap.add_argument("--seeds", default="11")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--variant", action="append", default=[])
    ap.add_argument("--prepare-only", action="store_true")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="depth setting for the maps (e.g. depth.refine.rounds=2); in a copy of OUT")
    args = ap.parse_args(argv)
    variants = [parse_variant(v) for v in (args.variant or ["default:"])]
    records = []
    for preset in args.presets.split(","):
        for seed in map(int, args.seeds.split(",")):
            scene, ws = prepare(preset, seed, args.views, args.width, args.height, args.out, args.sets)
            if args.prepare_only:
                continue
            print(json.dumps({"scene": ws.name, "depth": depth_metrics(scene, ws)}), flush=True)
            for name, sets in variants:
                ply = args.out / "clouds" / ws.name / f"{name}.ply"
                stats, sec = fuse_variant(ws, sets, ply)
                rec = {"scene": ws.name, "variant": name, "seconds": round(sec, 2), **evaluate(scene, ply)}
                records.append(rec)
                print(json.dumps(rec), flush=True)
    if records:
        (args.out / "results.json").write_text(json.dumps(records, indent=1))
        print_table(records)
    return 0


def print_table(records: list[dict]) -> None:
    keys = ["points", "acc", "comp", "overall", "F1", "F2", "F5", "P2", "R2", "seconds"]
    print("| scene | variant | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 2) + "|")
    for r in records:
        vals = [f"{r[k]:.3f}" if isinstance(r.get(k), float) else str(r.get(k, "–")) for k in keys]
        print(f"| {r['scene']} | {r['variant']} | " + " | ".join(vals) + " |")
    by_variant: dict[str, list[float]] = {}
    for r in records:
        by_variant.setdefault(r["variant"], []).append(r.get("F2", 0.0))
    print("\nmean F2: " + ", ".join(f"{k} {np.mean(v):.4f}" for k, v in by_variant.items()))


if __name__ == "__main__":
    sys.exit(main())
