"""Evaluation of the shipped checkpoint (issue: out-of-the-box quality) through the benchmark harness:
default checkpoint vs random init vs default + selfsupervise, on held-out synthetic scenes (seeds not
used by pretrain.py), and on dinoSR with GT cameras (visual-hull precision, points fused).

    .venv/bin/python pipelines/eval_default.py --out runs/eval_default [--steps 20] [--no-real]

Writes OUT/eval.md (pasted into patchrecon/weights/MODEL_CARD.md) and the harness tables.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "pipelines"))

from ablation import COMMON  # noqa: E402
from benchmark import Row, run_benchmark  # noqa: E402
from pretrain import EVAL_SEEDS  # noqa: E402

SCENES = [("weak", EVAL_SEEDS[0]), ("lighting", EVAL_SEEDS[1])]
VARIANTS = {"none": ("none", False), "default": ("default", False), "default+selfsup": ("default", True)}
DINO = REPO.parent / "shared" / "data" / "middlebury_dinoSR"


def synthetic_rows(steps: int) -> list[Row]:
    rows = []
    for preset, seed in SCENES:
        synth = {"num_views": 8, "width": 320, "height": 240, "seed": seed}
        for name, (weights, adapt) in VARIANTS.items():
            sets = COMMON + [f"selfsup.weights={weights}", f"selfsup.steps={steps}",
                             f"depth.weights={'adapted' if adapt else weights}"]
            rows.append(Row(f"{preset}{seed}-{name}", f"synth:{preset}", "pipeline", "default", set=sets,
                            synth=synth, options={"adapt": adapt}))
    return rows


def dino_silhouettes(out: Path) -> Path:
    """Foreground masks of dinoSR's good-silhouette views: the object on a black background."""
    import cv2

    masks = out / "dino_masks"
    masks.mkdir(parents=True, exist_ok=True)
    for name in (DINO / "dinoSR_good_silhouette_images.txt").read_text().split():
        img = cv2.imread(str(DINO / "images" / name), cv2.IMREAD_GRAYSCALE)
        fg = cv2.morphologyEx((img > 20).astype(np.uint8) * 255, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        cv2.imwrite(str(masks / Path(name).with_suffix(".png").name), fg)
    return masks


def dino_row(out: Path, weights: str) -> dict:
    """Reconstruct dinoSR with GT cameras (no adaptation) and measure visual-hull precision."""
    from patchrecon.cli.app import build_config
    from patchrecon.evaluation.masks import load_cameras, load_masks, visual_hull_share
    from patchrecon.io.ply import read_ply
    from patchrecon.pipeline import RunOptions, run

    ws = out / f"dino-{weights}"
    conf = build_config("default", None, COMMON + [f"depth.weights={weights}", "depth.max_image_size=640"])
    run(DINO / "images", ws, conf, RunOptions(cameras=DINO / "gt_colmap", adapt=False))
    pts = read_ply(ws / "fused.ply")["xyz"]
    cams, masks = load_masks(dino_silhouettes(out), load_cameras(DINO / "gt_colmap"))
    hull = visual_hull_share(pts, cams, masks, dilate=2) if len(pts) else {"inside_share": float("nan")}
    return {"weights": weights, "points": int(len(pts)), "visual_hull_precision": hull["inside_share"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "runs" / "eval_default")
    p.add_argument("--steps", type=int, default=20, help="selfsupervise steps of the adapted rows")
    p.add_argument("--no-real", action="store_true")
    args = p.parse_args(argv)
    md, _ = run_benchmark(synthetic_rows(args.steps), args.out)
    text = f"## Held-out synthetic scenes (8 views 320x240; {args.steps} adaptation steps)\n\n"
    text += md.read_text()
    if not args.no_real and DINO.is_dir():
        dino = [dino_row(args.out, w) for w in ("none", "default")]
        (args.out / "dino.json").write_text(json.dumps(dino, indent=2))
        text += "\n## dinoSR, GT cameras, no adaptation (its photos and cameras are training data)\n\n"
        text += "| weights | points fused | visual-hull precision |\n"
        text += "|---|---|---|\n" + "".join(f"| {d['weights']} | {d['points']} | "
                                            f"{d['visual_hull_precision']:.3f} |\n" for d in dino)
    (args.out / "eval.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
