"""Held-out depth quality of checkpoints: the depth stage (``--adapt N``: after N steps of
``selfsupervise`` on the scene; ``--fuse``: then fusion, scored on the GT points) on synthetic scenes of
every preset with seeds no training run used, against their exact GT depth.

Each scene becomes a workspace the way a user's would (its GT cameras + sparse points → views, so
depth ranges come from sparse points); every checkpoint then writes its depth maps into its own copy
of that workspace. Per checkpoint and preset it reports the share of depths within 1 % (of the valid
pixels and of all GT pixels), the same on the weakly textured pixels, and the confidence's use as a
filter: AUC of confidence vs |error| < 1 % and the share of correct depths among those with confidence
above ``fusion.conf_threshold``.

    .venv/bin/python pipelines/eval_depth.py --out /tmp/evd --weights old=/tmp/ck/teacher0.pt \\
        --weights new=runs/ft/checkpoints/last.pt --seeds 931 932

Writes OUT/results.json (every number, per scene) and OUT/depth.md (the table, means over seeds).
Selection of a recipe uses one set of seeds; the numbers a model card reports use another.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "pipelines"))

from pretrain import TRAIN_PRESETS, TRAINED_SEEDS, synthetic_workspace  # noqa: E402

from patchrecon.log import logger, setup_logging  # noqa: E402


def confidence_stats(pred: np.ndarray, conf: np.ndarray, gt: np.ndarray, threshold: float) -> dict:
    """Additive counts of one view: correct (|error| < 1 %) among valid depths, above the threshold,
    and the confidences themselves (for the AUC)."""
    valid = (gt > 0) & (pred > 0) & np.isfinite(pred)
    correct = np.abs(pred[valid] - gt[valid]) < 0.01 * gt[valid]
    c = conf[valid]
    above = c > threshold
    return {"conf": c, "correct": correct, "above": int(above.sum()),
            "above_correct": int(correct[above].sum())}


def auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` for ``positive`` (Mann–Whitney U with tied ranks)."""
    from scipy.stats import rankdata

    n_pos, n = int(positive.sum()), len(positive)
    if n_pos == 0 or n_pos == n:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * (n - n_pos)))


def evaluate(ws: Path, scene: Path, threshold: float) -> dict:
    """Depth and confidence metrics of one workspace's depth maps against the scene's GT (each map
    read once: the sums of ``evaluation.depth`` on all and on the weak pixels, the confidence counts)."""
    from patchrecon.evaluation.depth import _region, add_sums, depth_metrics, depth_sums, match_views
    from patchrecon.evaluation.depth import resample_nearest as resample
    from patchrecon.io.pfm import read_pfm

    parts, all_sums, weak_sums = [], None, None
    for stem, p_path, g_path in match_views(ws / "depth", scene / "gt_depth"):
        pred = read_pfm(p_path)
        gt = resample(read_pfm(g_path), *pred.shape[:2])
        weak_mask = resample(_region(scene / "weak_masks", stem), *gt.shape)
        s, w = depth_sums(pred, gt), depth_sums(pred, gt, weak_mask)
        all_sums = s if all_sums is None else add_sums(all_sums, s)
        weak_sums = w if weak_sums is None else add_sums(weak_sums, w)
        parts.append(confidence_stats(pred, read_pfm(ws / "depth" / f"{stem}.conf.pfm"), gt, threshold))
    depth, weak = depth_metrics(all_sums), depth_metrics(weak_sums)
    c = np.concatenate([p["conf"] for p in parts])
    ok = np.concatenate([p["correct"] for p in parts])
    above = sum(p["above"] for p in parts)
    return {"within1": depth["within"]["1"], "within1_total": depth["within_total"]["1"],
            "abs_rel": depth["abs_rel"], "valid_share": depth["valid_share"],
            "weak_within1": weak["within"]["1"], "weak_within1_total": weak["within_total"]["1"],
            "conf_auc": auc(c, ok), "above_share": above / max(len(c), 1),
            "above_precision": sum(p["above_correct"] for p in parts) / max(above, 1)}


def cloud_metrics(ws: Path, scene: Path, conf) -> dict:
    """Fusion of the workspace's depth maps (``conf.fusion``) against the GT points: F@1/2/5, accuracy,
    completeness (the scenes' units, as the benchmark harness measures synthetic scenes)."""
    from patchrecon import fusion
    from patchrecon.evaluation.pointcloud import evaluate_cloud, read_points

    fusion.main(conf.fusion, ws)
    pts = read_points(ws / "fused.ply")
    if len(pts) == 0:
        return {"f2": 0.0, "f1": 0.0, "f5": 0.0, "points": 0}
    c = evaluate_cloud(pts, read_points(scene / "gt_points.ply"), tolerances=("1", "2", "5"), max_dist=20.0,
                       density=0.2)
    return {"f1": c["fscore"]["1"], "f2": c["fscore"]["2"], "f5": c["fscore"]["5"],
            "accuracy": c["accuracy"], "completeness": c["completeness"], "points": len(pts)}


DONE = "eval_depth.done"
"""Written into a scene's run once its depth stage has finished: a run stopped part-way (its network
maps written, its planes pass not) is redone, not scored."""


def run_weights(name: str, spec: str, scenes: list[tuple[Path, Path]], out: Path, sets: list[str],
                fuse: bool = False, adapt: int = 0) -> dict:
    """Depth maps of every scene with ``spec`` (in OUT/runs/<name>/<scene>) and their metrics; with
    ``adapt`` > 0, ``selfsupervise`` (that many steps, the ``selfsup`` settings of ``sets``) on the
    scene first and depth from the adapted weights."""
    from patchrecon import depth, selfsup
    from patchrecon import views as views_stage
    from patchrecon.cli.app import build_config
    from patchrecon.config import replace_path

    conf = build_config("default", None, sets)
    replace_path(conf, "depth.weights", spec)
    if adapt > 0:
        replace_path(conf, "selfsup.weights", spec)
        replace_path(conf, "selfsup.steps", adapt)
        replace_path(conf, "depth.weights", "adapted")
    res = {}
    for scene, ws in scenes:
        target = out / "runs" / name / ws.name
        if not (target / DONE).exists():  # never run, or stopped part-way (maps of an unfinished stage)
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(ws, target, ignore=shutil.ignore_patterns("depth", "pseudo", "checkpoints"))
            if any(s.startswith("views.") for s in sets):  # sources and depth ranges by these settings
                views_stage.main(conf.views, target, overwrite=True)
            t0 = time.time()
            if adapt > 0:
                selfsup.main(conf, target)
            depth.main(conf.depth, conf.model, target, fusion=conf.fusion)
            logger.info(f"{name} {ws.name}: {'adaptation + ' if adapt else ''}depth {time.time() - t0:.1f} s")
            (target / DONE).write_text(f"{time.time() - t0:.1f} s\n")
        res[ws.name] = {"preset": ws.name.split("_", 1)[1].rsplit("_", 1)[0],
                        **evaluate(target, scene, conf.fusion.conf_threshold)}
        if fuse:
            res[ws.name].update(cloud_metrics(target, scene, conf))
    return res


KEYS = ("within1", "within1_total", "weak_within1", "abs_rel", "conf_auc", "above_precision", "f2")


def table(results: dict[str, dict], brief: bool = False) -> str:
    """Markdown: one row per (weights, preset), means over seeds, and an 'all' row per weights
    (``brief``: the 'all' rows alone, as a model card shows them)."""
    lines = ["| weights | preset | scenes | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 3) + "|"]
    for name, per_scene in results.items():
        presets = sorted({r["preset"] for r in per_scene.values()})
        for preset in ["all"] if brief else [*presets, "all"]:
            rows = [r for r in per_scene.values() if preset in ("all", r["preset"])]
            cells = []
            for k in KEYS:
                vals = [r[k] for r in rows if r.get(k) is not None and np.isfinite(r[k])]
                cells.append(f"{np.mean(vals):.4f}" if vals else "–")
            lines.append(f"| {name} | {preset} | {len(rows)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


GAIN_KEYS = ("within1", "weak_within1", "f2")


def gains(results: dict[str, dict], base: str | None = None) -> str:
    """Markdown: per weights, the mean over scenes of its paired difference to ``base`` ± the standard
    error of that mean (scene-to-scene spread / √n) and the scenes it wins, per key in GAIN_KEYS.
    ``base`` None: each weights against the one before it (the steps of a chain, e.g. old → new →
    + selfsupervise → + pseudo-label round)."""
    lines = ["| weights | vs | " + " | ".join(f"Δ {k} (± s.e.; wins)" for k in GAIN_KEYS) + " |",
             "|---" * (len(GAIN_KEYS) + 2) + "|"]
    names = list(results)
    for k, name in enumerate(names):
        ref = names[k - 1] if base is None else base
        if name == ref or (base is None and k == 0):
            continue
        lines.append(f"| {name} | {ref} | " + " | ".join(_gain_cell(results[name], results[ref], key)
                                                       for key in GAIN_KEYS) + " |")
    return "\n".join(lines)


def _gain_cell(per_scene: dict, base: dict, key: str) -> str:
    """'+mean ± s.e.; wins/n' of the paired differences on the scenes both have a finite ``key`` for."""
    pairs = [(r.get(key), base.get(s, {}).get(key)) for s, r in per_scene.items()]
    d = np.array([a - b for a, b in pairs
                  if a is not None and b is not None and np.isfinite(a) and np.isfinite(b)])
    se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
    return f"{d.mean():+.4f} ± {se:.4f}; {int((d > 0).sum())}/{len(d)}" if len(d) else "–"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--weights", action="append", required=True, metavar="NAME=SPEC",
                   help="a checkpoint to evaluate ('default', 'none' or a path), repeatable")
    p.add_argument("--seeds", type=int, nargs="+", default=[931, 932])
    p.add_argument("--presets", nargs="+", default=list(TRAIN_PRESETS))
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--adapt", type=int, default=0, help="selfsupervise steps before depth (0: none); "
                   "selfsup settings through --set (selfsup.pseudo_rounds=0: the photometric steps alone, "
                   "without the default pseudo-label round)")
    p.add_argument("--fuse", action="store_true", help="also fuse and score the cloud (F@1/2/5)")
    p.add_argument("--textures", type=Path, default=None, help="photo folder of the photo presets")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="views/depth/fusion config override for every checkpoint (repeatable)")
    p.add_argument("--chain", action="store_true", help="paired differences of each checkpoint to the one "
                   "before it (default: to the first)")
    p.add_argument("--brief", action="store_true", help="the table's means over all scenes only, no row "
                   "per preset (the paired differences are over the scenes either way)")
    args = p.parse_args(argv)
    setup_logging(False)
    clash = set(args.seeds) & set(TRAINED_SEEDS)
    if clash:
        p.error(f"seeds {sorted(clash)} are training seeds (pretrain.TRAINED_SEEDS): not held out")
    scenes = [synthetic_workspace(args.out / "scenes", preset, seed, args.views, args.width, args.height,
                                  args.textures)
              for preset in args.presets for seed in args.seeds]
    path = args.out / "results.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    for item in args.weights:
        name, _, spec = item.partition("=")
        results.setdefault(name, {}).update(run_weights(name, spec or name, scenes, args.out, args.sets,
                                                        args.fuse, args.adapt))
        path.write_text(json.dumps(results, indent=1))
    names = [i.partition("=")[0] for i in args.weights]
    asked = {ws.name for _, ws in scenes}
    asked_results = {n: {k: r for k, r in results[n].items() if k in asked} for n in names}
    md = table(asked_results, args.brief)
    if len(names) > 1:
        base = None if args.chain else names[0]
        md += "\n\nPaired differences over the scenes:\n\n" + gains(asked_results, base)
    (args.out / "depth.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    from patchrecon.launch import ensure_allocator

    ensure_allocator()  # tcmalloc, else glibc with huge pages (patchrecon.launch): one re-exec
    sys.exit(main())
