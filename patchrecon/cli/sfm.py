"""`patchrecon sfm IMAGES OUT`: photos → undistorted COLMAP workspace (poses, intrinsics, sparse points)."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import ConfigOpt, OverwriteOpt, PresetOpt, SetOpt, app, build_config


@app.command()
def sfm(
    images: Path = typer.Argument(..., help="Folder of photos (only read; other files are ignored)."),
    out: Path = typer.Argument(..., help="Output workspace (a COLMAP dense workspace: images/, sparse/)."),
    cameras: Path = typer.Option(None, "--cameras",
                                 help="Known cameras (COLMAP model, text or binary): triangulate only."),
    sparse: Path = typer.Option(None, "--sparse", help="Reuse an existing SfM model of these photos."),
    max_image_size: int = typer.Option(None, "--max-image-size",
                                       help="Longest side for features and the undistorted images."),
    camera_model: str = typer.Option(None, "--camera-model",
                                     help="COLMAP camera model: SIMPLE_RADIAL, PINHOLE, OPENCV, ..."),
    single_camera: bool = typer.Option(None, "--single-camera/--camera-per-image",
                                       help="All photos share one camera."),
    matcher: str = typer.Option(None, "--matcher", help="auto, exhaustive, sequential or spatial."),
    mapper: str = typer.Option(None, "--mapper", help="incremental or global."),
    preset: str = PresetOpt,
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Structure from motion with pycolmap (CPU), undistorted to PINHOLE into OUT."""
    from .. import sfm as sfm_stage
    from ..config import dump_yaml
    from ..log import console
    from ..workspace import Workspace

    conf = build_config(preset, config, set_, {
        "max_image_size": max_image_size, "camera_model": camera_model, "single_camera": single_camera,
        "matcher": matcher, "mapper": mapper}, section="sfm")
    ws = Workspace(out)
    out.mkdir(parents=True, exist_ok=True)
    dump_yaml(conf, ws.config_yaml)
    sfm_stage.main(conf.sfm, images, out, cameras=cameras, sparse=sparse, overwrite=overwrite)
    console.print(f"workspace: {ws.root} (images/, sparse/; next: patchrecon views {ws.root})",
                  highlight=False)
