"""The paper's ablation (Table 5 loss rows, view-number rows) on a synthetic weak-texture scene with
exact GT, through the benchmark harness. Every loss row adapts the *same* start weights on the scene
(``selfsupervise``) with its own loss terms, then depth → fuse → eval; the view-number rows reuse the
patch row's adapted checkpoint and change only N1 (views per depth map) and N2 (fusion).

    .venv/bin/python pipelines/ablation.py --out runs/ablation --steps 60
    .venv/bin/python pipelines/ablation.py --out runs/ablation --weights none   # from random init

Writes OUT/benchmark.md / .csv / results.json and OUT/ablation.md (with per-stage times and memory).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "pipelines"))

from benchmark import Row, run_benchmark  # noqa: E402

SCENE = {"num_views": 10, "width": 320, "height": 240, "seed": 905}
"""Held-out weak-texture scene (seed not used by pretrain.py)."""
# The CPU budget: VGG features off in every row (same for all, so the comparison stays fair).
COMMON = ["loss.w_feature=0.0", "selfsup.height=128", "selfsup.width=160", "selfsup.max_image_size=320",
          "train.bf16=false", "fusion.conf_threshold=0.3"]
LOSS_ROWS = {
    "pixel": ["loss.photometric=pixel", "loss.w_smooth=0.0", "loss.w_geometric=0.0"],
    "pixel+smooth+geometric": ["loss.photometric=pixel"],
    "patch+smooth+geometric": ["loss.photometric=patch"],
}
VIEW_ROWS = {"N1=5,N2=4": (5, 4), "N1=4,N2=4": (4, 4), "N1=4,N2=3": (4, 3)}


def rows(out: Path, steps: int, weights: str) -> list[Row]:
    base = COMMON + [f"selfsup.steps={steps}", f"selfsup.weights={weights}", "selfsup.max_minutes=30"]
    loss = [Row(name, "synth:weak", "pipeline", "default", set=base + extra, synth=SCENE)
            for name, extra in LOSS_ROWS.items()]
    adapted = out / "runs" / "patch+smooth+geometric" / "checkpoints" / "adapted.pt"
    views = [Row(name, "synth:weak", "pipeline", "default", synth=SCENE, options={"adapt": False},
                 set=COMMON + [f"depth.weights={adapted}", f"depth.num_views={n1}",
                               f"fusion.min_consistent_views={n2}"])
             for name, (n1, n2) in VIEW_ROWS.items()]
    return loss + views


def stage_table(out: Path, names: list[str]) -> str:
    """Seconds and peak MiB of every stage of every row, from each workspace's summary.json."""
    stages = ("sfm", "views", "selfsupervise", "depth", "fuse")
    lines = ["| row | " + " | ".join(f"{s} s / MiB" for s in stages) + " |", "|---" * (len(stages) + 1) + "|"]
    for name in names:
        path = out / "runs" / name / "summary.json"
        summary = json.loads(path.read_text()) if path.exists() else {}
        cells = [f"{summary[s].get('seconds', '')} / {summary[s].get('peak_rss_mb', '')}" if s in summary
                 else "–" for s in stages]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=REPO / "runs" / "ablation")
    p.add_argument("--steps", type=int, default=60, help="self-supervision steps of each loss row")
    p.add_argument("--weights", default="default", help="start weights of every loss row")
    args = p.parse_args(argv)
    rs = rows(args.out, args.steps, args.weights)
    md, _ = run_benchmark(rs, args.out)
    text = (f"# Ablation on synthetic 'weak' (seed {SCENE['seed']}, {SCENE['num_views']} views "
            f"{SCENE['width']}x{SCENE['height']}), start weights '{args.weights}', {args.steps} adaptation "
            f"steps per loss row\n\n{md.read_text()}\n## Stage times and peak memory\n\n"
            f"{stage_table(args.out, [r.name for r in rs])}\n")
    (args.out / "ablation.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
