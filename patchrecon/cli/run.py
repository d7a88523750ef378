"""`patchrecon run IMAGES OUT`: the whole pipeline, resumable stage by stage."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import (
    ConfigOpt,
    ExecutorOpt,
    OverwriteOpt,
    PresetOpt,
    RayAddressOpt,
    SetOpt,
    app,
    apply_options,
    build_config,
    executor_options,
)


@app.command()
def run(
    images: Path = typer.Argument(..., help="Folder of photos (never modified)."),
    out: Path = typer.Argument(..., help="Output workspace (also a COLMAP dense workspace)."),
    cameras: Path = typer.Option(None, "--cameras", help="Known cameras (COLMAP model): triangulate only."),
    sparse: Path = typer.Option(None, "--sparse", help="Reuse an existing SfM model."),
    max_image_size: int = typer.Option(None, "--max-image-size", help="Longest side for SfM and depth maps."),
    adapt: bool = typer.Option(True, "--adapt/--no-adapt", help="Self-supervise the network on the scene."),
    weights: str = typer.Option(None, "--weights", help="Start checkpoint: path, 'default', 'none'."),
    mesh: bool = typer.Option(False, "--mesh", help="Also build a Poisson mesh (mesh.ply)."),
    min_consistent_views: int = typer.Option(
        None, "--min-consistent-views",
        help="N2 of fusion, everywhere (default: per pixel, from the views that see it)."),
    max_reproj_error: float = typer.Option(None, "--max-reproj-error", help="Fusion: pixels."),
    max_depth_error: float = typer.Option(None, "--max-depth-error", help="Fusion: relative depth."),
    conf_threshold: float = typer.Option(None, "--conf-threshold", help="Fusion: minimum confidence."),
    preset: str = PresetOpt,
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    overwrite: bool = OverwriteOpt,
    executor: str = ExecutorOpt,
    ray_address: str = RayAddressOpt,
) -> None:
    """Photos → sfm → views → selfsupervise → depth → fuse (→ mesh)."""
    from ..pipeline import RunOptions
    from ..pipeline import run as run_pipeline

    conf = build_config(preset, config, set_, {
        "sfm.max_image_size": max_image_size, "depth.max_image_size": max_image_size,
        "fusion.min_consistent_views": min_consistent_views, "fusion.max_reproj_error": max_reproj_error,
        "fusion.max_depth_error": max_depth_error, "fusion.conf_threshold": conf_threshold,
        "selfsup.weights": weights, "depth.weights": None if adapt else weights})
    apply_options(conf, executor_options(executor, ray_address))
    run_pipeline(images, out, conf, RunOptions(cameras=cameras, sparse=sparse, adapt=adapt, mesh=mesh,
                                               overwrite=overwrite))
