"""``patchrecon views OUT``: sources, best source and depth ranges → scene.json + MVSNet export."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import ConfigOpt, OverwriteOpt, PresetOpt, SetOpt, app, build_config


@app.command()
def views(
    out: Path = typer.Argument(..., help="Workspace (from `patchrecon sfm`, or new with --from-mvsnet)."),
    from_mvsnet: Path = typer.Option(None, "--from-mvsnet",
                                     help="Build the scene from an MVSNet dataset (DIR/cams/*_cam.txt, "
                                     "DIR/pair.txt, DIR/images/) instead of OUT/sparse."),
    cam_format: str = typer.Option("auto", "--cam-format",
                                   help="How a 2-value cam.txt depth line reads: auto, mvsnet "
                                   "(MIN INTERVAL) or patchmatchnet (MIN MAX)."),
    num_sources: int = typer.Option(None, "--num-sources", help="Sources stored per view (default 10)."),
    preset: str = PresetOpt,
    config: Path = ConfigOpt,
    sets: list[str] = SetOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Rank source views by co-visibility (geometric fallback for weak texture), set depth ranges,
    write OUT/scene.json, OUT/cams/*_cam.txt (+ image_names.txt) and OUT/pair.txt."""
    from ..config import dump_yaml
    from ..errors import PatchreconError
    from ..log import console
    from ..views import main
    from ..workspace import Workspace

    conf = build_config(preset, config, sets)
    if num_sources is not None:
        conf.views.num_sources = num_sources
    if from_mvsnet is None and not Workspace(out).sparse.is_dir():
        raise PatchreconError(f"{Workspace(out).sparse} not found: run `patchrecon sfm IMAGES {out}` first, "
                              "or pass --from-mvsnet DIR")
    Workspace(out).root.mkdir(parents=True, exist_ok=True)
    dump_yaml(conf, Workspace(out).config_yaml)
    path = main(conf.views, out, overwrite=overwrite, from_mvsnet=from_mvsnet, cam_format=cam_format)
    console.print(f"scene: {path}", highlight=False)
