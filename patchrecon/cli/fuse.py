"""`patchrecon fuse WORKSPACE`: geometric-consistency fusion of the depth maps into fused.ply."""

from __future__ import annotations

from pathlib import Path

import typer

from ..config import FusionConfig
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

_D = FusionConfig()


@app.command()
def fuse(
    workspace: Path = typer.Argument(..., help="Workspace with scene.json and depth/ maps."),
    min_consistent_views: int = typer.Option(
        None, "--min-consistent-views",
        help="N2: sources that must agree, everywhere (default: per pixel, from how many sources see it)."),
    max_reproj_error: float = typer.Option(
        None, "--max-reproj-error", help=f"Round-trip error in pixels ({_D.max_reproj_error:g})."),
    max_depth_error: float = typer.Option(
        None, "--max-depth-error", help=f"Relative depth error ({_D.max_depth_error:g})."),
    conf_threshold: float = typer.Option(
        None, "--conf-threshold", help=f"Minimum confidence ({_D.conf_threshold:g})."),
    num_sources: int = typer.Option(
        None, "--num-sources", help=f"Sources checked per view ({_D.num_sources})."),
    preset: str = PresetOpt,
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    overwrite: bool = OverwriteOpt,
    executor: str = ExecutorOpt,
    ray_address: str = RayAddressOpt,
) -> None:
    """Fuse the depth maps of WORKSPACE into WORKSPACE/fused.ply (points, normals, colours)."""
    from .. import fusion
    from ..log import console
    from ..workspace import Workspace

    conf = build_config(preset, config, set_, {
        "min_consistent_views": min_consistent_views, "max_reproj_error": max_reproj_error,
        "max_depth_error": max_depth_error, "conf_threshold": conf_threshold, "num_sources": num_sources},
        section="fusion")
    apply_options(conf, executor_options(executor, ray_address))
    path = fusion.main(conf.fusion, workspace, overwrite=overwrite, executor=conf.executor)
    info = Workspace(workspace).read_summary().get("fuse", {})
    console.print(f"{info.get('points', '?')} points from {info.get('views_fused', '?')} views → {path}")
