"""Benchmark harness: run (scene, config) rows, evaluate each against its ground truth, and write one
markdown + CSV table (metrics, wall time, peak memory) plus results.json with everything.

A row names a scene and a runner:

- ``scene``: ``synth:<preset>`` (generated once into OUT/scenes/, options in ``synth``: views,
  width, height, seed, ...) or a folder holding ``images/`` and, for metrics, ``gt_points.ply``
  (+ ``gt_depth/``, ``weak_masks/``, ``gt_colmap/``) — the layout ``patchrecon synth`` writes;
- ``runner`` (``RUNNERS``, or ``"package.module:function"``): ``pipeline`` runs
  ``patchrecon.pipeline.run`` with the row's ``config`` (preset name or config.yaml) and ``set``
  overrides (known cameras from gt_colmap/ unless ``known_cameras: false``; ``options.adapt``);
  ``cloud`` evaluates an existing cloud (``options.cloud``; eval-only); ``gt_noise`` perturbs the GT
  points (``options.sigma``, ``options.keep``): a calibration row for the metrics themselves.
  A runner is ``f(row, scene_dir, work_dir) -> Path`` returning a workspace (fused.ply, depth/) or
  a .ply file.

Metrics: DTU accuracy / completeness / overall and F-score per tolerance (row ``eval``:
tolerances, max_dist, density), depth abs-rel and share within 1 % overall and on the weakly
textured pixels. Each row runs in its own process by default, so its peak RSS is its own.

    .venv/bin/python pipelines/benchmark.py --rows sanity --out bench_out     # eval-only, seconds
    .venv/bin/python pipelines/benchmark.py --rows weak --out bench_out       # the pipeline (minutes)
    .venv/bin/python pipelines/benchmark.py rows.yaml --out bench_out         # your own list

rows.yaml::

    - {name: weak-fast, scene: "synth:weak", synth: {views: 12, width: 320, height: 240},
       runner: pipeline, config: fast, set: ["fusion.min_consistent_views=3"]}
    - {name: mine, scene: path/to/synthetic_scene, runner: cloud, options: {cloud: path/to/fused.ply}}
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from patchrecon.errors import PatchreconError  # noqa: E402
from patchrecon.evaluation.report import fmt, jsonable  # noqa: E402
from patchrecon.utils import peak_rss_mb  # noqa: E402
from patchrecon.workspace import write_json_atomic, write_text_atomic  # noqa: E402


@dataclass
class Row:
    name: str
    scene: str
    """'synth:<preset>' or a scene folder."""
    runner: str = "pipeline"
    config: str = "default"
    """Config preset name or path of a config.yaml (pipeline runner)."""
    set: list[str] = field(default_factory=list)
    """'key=value' config overrides (pipeline runner)."""
    synth: dict = field(default_factory=dict)
    """Arguments of patchrecon.synthetic.generate for 'synth:' scenes."""
    known_cameras: bool = True
    """Pipeline runner: give the scene's gt_colmap/ as known cameras."""
    options: dict = field(default_factory=dict)
    """Runner-specific options."""
    eval: dict = field(default_factory=dict)
    """evaluate_cloud arguments: tolerances ('1,2,5'), max_dist, density."""


# -- runners ----------------------------------------------------------------------------------------
def run_pipeline(row: Row, scene: Path, work: Path) -> Path:
    """The whole patchrecon pipeline on the scene's photos."""
    from patchrecon.cli.app import build_config
    from patchrecon.pipeline import RunOptions, run

    is_file = row.config.endswith((".yaml", ".yml"))
    conf = build_config("default" if is_file else row.config, Path(row.config) if is_file else None, row.set)
    cameras = scene / "gt_colmap" if row.known_cameras and (scene / "gt_colmap").is_dir() else None
    run(scene / "images", work, conf, RunOptions(cameras=cameras, adapt=row.options.get("adapt", True)))
    return work


def run_cloud(row: Row, scene: Path, work: Path) -> Path:
    """Evaluate an existing point cloud (options.cloud)."""
    if "cloud" not in row.options:
        raise PatchreconError(f"row '{row.name}': runner 'cloud' needs options.cloud")
    return Path(row.options["cloud"])


def run_gt_noise(row: Row, scene: Path, work: Path) -> Path:
    """GT points with Gaussian noise (options.sigma, scene units) and a random share kept (options.keep);
    with options.depth_sigma also GT depth maps × (1 + N(0, depth_sigma)) as work/depth/<stem>.depth.pfm."""
    from patchrecon.io.pfm import read_pfm, write_pfm
    from patchrecon.io.ply import read_ply, write_ply

    rng = np.random.default_rng(row.options.get("seed", 0))
    gt = read_ply(scene / "gt_points.ply")["xyz"]
    keep = rng.random(len(gt)) < float(row.options.get("keep", 1.0))
    pts = gt[keep] + rng.normal(0.0, float(row.options.get("sigma", 0.0)), (int(keep.sum()), 3))
    write_ply(work / "fused.ply", pts)
    if "depth_sigma" in row.options:
        for path in sorted((scene / "gt_depth").glob("*.pfm")):
            d = read_pfm(path)
            noisy = d * (1.0 + rng.normal(0.0, float(row.options["depth_sigma"]), d.shape))
            write_pfm(work / "depth" / f"{path.stem}.depth.pfm", noisy.astype(np.float32))
    return work


RUNNERS: dict[str, Callable[[Row, Path, Path], Path]] = {
    "pipeline": run_pipeline,
    "cloud": run_cloud,
    "gt_noise": run_gt_noise,
}


def get_runner(name: str, runners: dict | None = None) -> Callable[[Row, Path, Path], Path]:
    table = runners or RUNNERS
    if name in table:
        return table[name]
    if ":" in name:
        module, func = name.split(":", 1)
        return getattr(importlib.import_module(module), func)
    raise PatchreconError(f"unknown runner '{name}' (choose from {', '.join(table)} or 'module:function')")


# -- scenes and evaluation --------------------------------------------------------------------------
def resolve_scene(row: Row, out: Path) -> Path:
    """The scene folder of a row, generating 'synth:' scenes (kept between runs)."""
    if not row.scene.startswith("synth:"):
        path = Path(row.scene)
        if not path.is_dir():
            raise PatchreconError(f"row '{row.name}': scene folder {path} not found")
        return path
    from patchrecon.synthetic import generate

    preset = row.scene.split(":", 1)[1]
    s = {"num_views": 20, "width": 640, "height": 480, "seed": 0, **row.synth}
    folder = out / "scenes" / f"{preset}-s{s['seed']}-{s['num_views']}v-{s['width']}x{s['height']}"
    return generate(preset, folder, **s)


def evaluate_result(row: Row, scene: Path, result: Path) -> dict:
    """Cloud metrics (result .ply or result/fused.ply) and depth metrics (result/depth) vs the scene GT."""
    from patchrecon.evaluation import evaluate_cloud, evaluate_depth_dirs, read_points

    metrics: dict = {}
    cloud = result if result.suffix == ".ply" else result / "fused.ply"
    if cloud.is_file() and (scene / "gt_points.ply").is_file():
        e = {"tolerances": "1,2,5", "max_dist": 20.0, "density": 0.2, **row.eval}
        tols = [t.strip() for t in str(e["tolerances"]).split(",")]
        metrics["cloud"] = evaluate_cloud(read_points(cloud), read_points(scene / "gt_points.ply"), tols,
                                          max_dist=float(e["max_dist"]), density=float(e["density"]))
    depth = result / "depth"
    if result.is_dir() and depth.is_dir() and (scene / "gt_depth").is_dir():
        metrics["depth"] = evaluate_depth_dirs(depth, scene / "gt_depth")["overall"]
        if (scene / "weak_masks").is_dir():
            weak = evaluate_depth_dirs(depth, scene / "gt_depth", scene / "weak_masks")
            metrics["depth_weak"] = weak["overall"]
    return metrics


def run_row(row: Row, out: Path, runners: dict | None = None) -> dict:
    """Scene → runner → evaluation for one row, in this process. Never raises: errors go in 'status'."""
    record = {"row": asdict(row), "status": "ok", "metrics": {}, "run_seconds": None, "eval_seconds": None}
    try:
        scene = resolve_scene(row, out)
        work = out / "runs" / row.name
        work.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        result = get_runner(row.runner, runners)(row, scene, work)
        t1 = time.perf_counter()
        record["metrics"] = evaluate_result(row, scene, Path(result))
        record.update(run_seconds=round(t1 - t0, 2), eval_seconds=round(time.perf_counter() - t1, 2),
                      scene=str(scene), result=str(result))
    except Exception as e:  # one failing row must not lose the others
        kind = "" if isinstance(e, PatchreconError) else f"{type(e).__name__}: "
        record["status"] = f"error: {kind}{e}"
    record["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return record


def run_row_isolated(row: Row, out: Path) -> dict:
    """``run_row`` in a child process: its peak RSS is the row's own."""
    with tempfile.TemporaryDirectory() as tmp:
        spec, res = Path(tmp) / "row.json", Path(tmp) / "result.json"
        spec.write_text(json.dumps(asdict(row)))
        proc = subprocess.run([sys.executable, __file__, "--one-row", str(spec), "--out", str(out),
                               "--result", str(res)], capture_output=False)
        if res.is_file():
            return json.loads(res.read_text())
    status = f"error: child process exited with {proc.returncode}"
    return {"row": asdict(row), "status": status, "metrics": {}}


# -- tables -----------------------------------------------------------------------------------------
def table_rows(records: list[dict]) -> tuple[list[str], list[list]]:
    """Column names and one list of raw values per record."""
    tols: list[str] = []
    for r in records:
        for t in r["metrics"].get("cloud", {}).get("fscore", {}):
            tols += [t] if t not in tols else []
    cols = ["name", "scene", "runner", "config", "accuracy", "completeness", "overall",
            *(f"F@{t}" for t in tols), "depth_abs_rel", "depth_within_1%", "weak_abs_rel", "weak_within_1%",
            "run_s", "eval_s", "peak_rss_mb", "status"]
    rows = []
    for r in records:
        m, row = r["metrics"], r["row"]
        c, d, w = m.get("cloud", {}), m.get("depth", {}), m.get("depth_weak", {})
        rows.append([row["name"], row["scene"], row["runner"], row["config"], c.get("accuracy"),
                     c.get("completeness"), c.get("overall"), *(c.get("fscore", {}).get(t) for t in tols),
                     d.get("abs_rel"), d.get("within", {}).get("1"),
                     w.get("abs_rel"), w.get("within", {}).get("1"),
                     r.get("run_seconds"), r.get("eval_seconds"), r.get("peak_rss_mb"), r["status"]])
    return cols, rows


def write_tables(records: list[dict], out: Path) -> tuple[Path, Path]:
    cols, rows = table_rows(records)
    rows = [[None if isinstance(v, float) and not np.isfinite(v) else v for v in row] for row in rows]
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(fmt(v) if not isinstance(v, str) else v for v in row) + " |" for row in rows]
    md_path, csv_path = out / "benchmark.md", out / "benchmark.csv"
    write_text_atomic(md_path, "\n".join(md) + "\n")
    with tempfile.NamedTemporaryFile("w", newline="", delete=False, dir=out, suffix=".csv") as f:
        csv.writer(f).writerows([cols, *[["" if v is None else v for v in row] for row in rows]])
    Path(f.name).replace(csv_path)
    write_json_atomic(out / "results.json", jsonable(records))
    return md_path, csv_path


def run_benchmark(rows: list[Row], out: Path, isolate: bool = True,
                  runners: dict | None = None) -> tuple[Path, Path]:
    """Run every row (each in its own process unless ``isolate`` is False or custom ``runners`` are
    given) and write OUT/benchmark.md, OUT/benchmark.csv and OUT/results.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    for row in rows:
        rec = run_row_isolated(row, out) if isolate and runners is None else run_row(row, out, runners)
        records.append(rec)
        print(f"[{len(records)}/{len(rows)}] {row.name}: {rec['status']}", flush=True)
    return write_tables(records, out)


# -- row sets and command line ------------------------------------------------------------------------
SMALL = {"num_views": 12, "width": 320, "height": 240}
ROW_SETS: dict[str, list[Row]] = {
    "sanity": [Row(f"gt-sigma{s}-keep{k}", "synth:weak", "gt_noise", "-", synth=SMALL,
                   options={"sigma": s, "keep": k, "depth_sigma": s / 100})
               for s, k in ((0.0, 1.0), (0.5, 1.0), (2.0, 1.0), (0.5, 0.5))],
    "weak": [Row("weak-fast", "synth:weak", "pipeline", "fast", synth=SMALL),
             Row("rich-fast", "synth:rich", "pipeline", "fast", synth=SMALL)],
}


def load_rows(source: str) -> list[Row]:
    if source in ROW_SETS:
        return ROW_SETS[source]
    import yaml

    try:
        items = yaml.safe_load(Path(source).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise PatchreconError(f"cannot read rows {source}: {e}") from e
    items = items.get("rows", items) if isinstance(items, dict) else items
    try:
        return [Row(**item) for item in items]
    except TypeError as e:
        raise PatchreconError(f"bad row in {source}: {e}") from e


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rows", nargs="?", help="rows YAML/JSON file")
    p.add_argument("--rows", dest="row_set", choices=sorted(ROW_SETS), help="a built-in row set")
    p.add_argument("--out", type=Path, default=Path("bench_out"))
    p.add_argument("--no-isolate", action="store_true", help="run rows in this process")
    p.add_argument("--one-row", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.one_row:  # child process of run_row_isolated
        write_json_atomic(a.result, jsonable(run_row(Row(**json.loads(a.one_row.read_text())), a.out)))
        return 0
    if not (a.row_set or a.rows):
        p.error("give a rows file or --rows NAME")
    try:
        rows = load_rows(a.row_set or a.rows)
        md, _ = run_benchmark(rows, a.out, isolate=not a.no_isolate)
    except PatchreconError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(md.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
