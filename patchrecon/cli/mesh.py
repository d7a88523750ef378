"""`patchrecon mesh WORKSPACE`: Poisson mesh of fused.ply → mesh.ply."""

from __future__ import annotations

from pathlib import Path

import typer

from ..config import MeshConfig
from .app import ConfigOpt, OverwriteOpt, PresetOpt, SetOpt, app, build_config

_D = MeshConfig()


@app.command()
def mesh(
    workspace: Path = typer.Argument(..., help="Workspace with fused.ply (from `patchrecon fuse`)."),
    depth: int = typer.Option(None, "--depth", help=f"Poisson octree depth ({_D.depth}; 10 for detail)."),
    density_quantile: float = typer.Option(
        None, "--density-quantile",
        help=f"Trim vertices below this Poisson-density quantile ({_D.density_quantile:g})."),
    crop: bool = typer.Option(None, "--crop/--no-crop", help="Crop to the points' enlarged bounding box."),
    preset: str = PresetOpt,
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Screened Poisson surface of WORKSPACE/fused.ply, trimmed and cropped → WORKSPACE/mesh.ply."""
    from .. import mesh as mesh_stage
    from ..log import console
    from ..workspace import Workspace

    conf = build_config(preset, config, set_, {"depth": depth, "density_quantile": density_quantile,
                                                "crop_to_sparse": crop}, section="mesh")
    path = mesh_stage.main(conf.mesh, workspace, overwrite=overwrite)
    info = Workspace(workspace).read_summary().get("mesh", {})
    console.print(f"{info.get('vertices', '?')} vertices, {info.get('triangles', '?')} triangles → {path}")
