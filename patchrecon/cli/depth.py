"""`patchrecon depth WORKSPACE`: depth and confidence maps for every view."""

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
def depth(
    workspace: Path = typer.Argument(..., help="Workspace with scene.json (after `patchrecon views`)."),
    num_views: int = typer.Option(None, "--num-views", help="N1: views per depth map, reference included."),
    max_image_size: int = typer.Option(None, "--max-image-size", help="Longest side of the depth maps."),
    weights: str = typer.Option(None, "--weights", help="'adapted' (default), 'default', 'none' or a path."),
    bf16: bool = typer.Option(None, "--bf16/--no-bf16", help="bf16 autocast (where supported)."),
    device: str = typer.Option(None, "--device", help="cpu or cuda."),
    preset: str = PresetOpt,
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    overwrite: bool = OverwriteOpt,
    executor: str = ExecutorOpt,
    ray_address: str = RayAddressOpt,
) -> None:
    """Depth + confidence per view (PFM, previews, COLMAP .geometric.bin depth and normal maps)."""
    from ..depth import main as run_depth
    from ..workspace import Workspace

    conf = build_config(preset, config, set_, {
        "num_views": num_views, "max_image_size": max_image_size, "weights": weights, "bf16": bf16,
        "device": device}, section="depth")
    apply_options(conf, executor_options(executor, ray_address))
    out = run_depth(conf.depth, conf.model, workspace, overwrite=overwrite, executor=conf.executor,
                    fusion=conf.fusion)
    info = Workspace(workspace).read_summary().get("depth", {})
    if info:
        typer.echo(f"{info.get('computed', 0)} depth maps computed, {len(info.get('skipped', []))} skipped, "
                   f"{info.get('seconds', 0):.1f} s → {out}")
    else:
        typer.echo(f"depth maps: {out}")
