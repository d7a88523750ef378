"""`patchrecon demo OUT`: a built-in weakly textured synthetic scene, the whole pipeline, and its
metrics against the exact ground truth. The embedded default of `make demo` (< 10 min on 2 cores).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .config import PipelineConfig, preset, replace_path
from .log import console
from .pipeline import RunOptions, run, write_report


@dataclass
class DemoScene:
    """The built-in scene (patchrecon.synthetic), small enough for 2 cores."""

    preset: str = "weak"
    """Synthetic preset: near-uniform white surfaces, the case PatchMVSNet targets."""
    num_views: int = 12
    width: int = 480
    height: int = 360
    seed: int = 7
    tolerances: tuple[str, ...] = ("1", "2", "5")
    """F-score tolerances in the scene's units (mm)."""
    max_dist: float = 20.0
    """DTU distance cap (mm)."""
    density: float = 0.2
    """DTU downsampling density (mm)."""


def demo_config() -> PipelineConfig:
    """The `fast` preset at the scene's full size, with the adaptation sized as `run` sizes it
    (``selfsup_sizing``: ≤ ``budget_share`` of depth + fusion, skipped when ``min_steps`` do not fit),
    so the demo stays well under 10 minutes on 2 cores. On its 12 views of 480×360 a third of depth +
    fusion (~20 s) buys no step, so `run` skips the adaptation and says why (20 fixed steps and their
    two completed checks took 100 s of a 166 s demo on this CPU, and the check discarded them)."""
    conf = preset("fast")
    replace_path(conf, "depth.max_image_size", 0)
    return conf


def demo(out: Path, conf: PipelineConfig | None = None, scene: DemoScene | None = None,
         overwrite: bool = False, adapt: bool = True) -> dict:
    """Generate the scene into OUT/scene, reconstruct into OUT/recon, evaluate → OUT/metrics.json."""
    from . import synthetic

    out, scene = Path(out), scene or DemoScene()
    conf = conf or demo_config()
    src = synthetic.generate(scene.preset, out / "scene", seed=scene.seed, num_views=scene.num_views,
                             width=scene.width, height=scene.height)
    ws = run(src / "images", out / "recon", conf, RunOptions(cameras=src / "gt_colmap", adapt=adapt,
                                                                  overwrite=overwrite, report=False))
    results = evaluate_demo(ws.root, src, scene)
    from .evaluation.report import print_report, write_json

    write_json(results, out / "metrics.json")

    console.rule("demo: reconstruction vs exact ground truth")
    print_report(results)
    console.print(f"metrics → {out / 'metrics.json'}")
    write_report(ws, metrics=results, gt_points=src / "gt_points.ply", units="mm")
    return results


def evaluate_demo(ws_root: Path, src: Path, scene: DemoScene) -> dict:
    """Fused cloud vs GT points (DTU + P/R/F) and depth maps vs GT depth (all, weak-texture only)."""
    from .evaluation.depth import evaluate_depth_dirs
    from .evaluation.pointcloud import evaluate_cloud, read_points
    from .workspace import Workspace

    ws = Workspace(ws_root)
    cloud = evaluate_cloud(read_points(ws.fused_ply), read_points(src / "gt_points.ply"),
                           tolerances=scene.tolerances, max_dist=scene.max_dist, density=scene.density)
    depth = evaluate_depth_dirs(ws.depth, src / "gt_depth")
    weak = evaluate_depth_dirs(ws.depth, src / "gt_depth", region_dir=src / "weak_masks")
    return {"cloud": cloud, "depth": depth["overall"], "depth_weak": weak["overall"]}
