"""`patchrecon synth OUT --preset NAME`: a synthetic scene with exact ground truth."""

from __future__ import annotations

from pathlib import Path

import typer

from ..synthetic import PRESETS
from .app import OverwriteOpt, app

_HELP = (
    "Render a synthetic scene with exact ground truth: photos (images/), GT cameras as a COLMAP text "
    "model (gt_colmap/), GT depth (gt_depth/*.pfm, 0 = background), foreground masks (masks/), "
    "weak-texture masks (weak_masks/), GT points on the visible surfaces (gt_points.ply) and "
    "scene.json. Units: mm, world z up; the background is a sky at infinity (depth 0, mask 0).\n\n"
    "Presets:\n\n" + "\n\n".join(f"[bold]{k}[/]: {v.description}" for k, v in PRESETS.items())
)


@app.command(help=_HELP)
def synth(
    out: Path = typer.Argument(..., help="Output folder (created whole, or kept if it holds this scene)."),
    preset: str = typer.Option("weak", "--preset", help="Scene preset (listed above)."),
    views: int = typer.Option(20, "--views", help="Number of views."),
    width: int = typer.Option(640, "--width", help="Image width in pixels."),
    height: int = typer.Option(480, "--height", help="Image height in pixels."),
    seed: int = typer.Option(0, "--seed", help="Seed: object placement, textures, lighting, noise."),
    jpeg: bool = typer.Option(False, "--jpeg", help="Write JPEG (quality 95) photos instead of PNG."),
    gt_spacing: float = typer.Option(1.0, "--gt-spacing", help="Voxel size (mm) of gt_points.ply."),
    offset: str = typer.Option(None, "--offset", help="DX,DY,DZ: translate the scene, cameras included "
                               "(GT points move by exactly this; for metric checks)."),
    crop: str = typer.Option(None, "--crop", help="X0,Y0,Z0,X1,Y1,Z1: keep only GT points in this box."),
    textures: Path = typer.Option(None, "--textures", help="Folder of photos (searched recursively, only "
                                  "read) whose crops texture the surfaces; needed by the photo* presets."),
    overwrite: bool = OverwriteOpt,
) -> None:
    """Render a synthetic scene (see --help)."""
    from ..log import console
    from ..synthetic import generate

    path = generate(preset, out, seed=seed, num_views=views, width=width, height=height,
                    image_format="jpg" if jpeg else "png", gt_spacing=gt_spacing,
                    offset=_floats(offset, 3, "--offset") or (0.0, 0.0, 0.0), crop=_floats(crop, 6, "--crop"),
                    overwrite=overwrite, texture_dir=textures)
    console.print(f"synthetic scene '{preset}' → {path}  (evaluate with: patchrecon eval CLOUD.ply "
                  f"--gt-points {path / 'gt_points.ply'})", highlight=False)


def _floats(text: str | None, n: int, option: str) -> list[float] | None:
    from ..errors import PatchreconError

    if text is None:
        return None
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n:
        raise PatchreconError(f"{option} expects {n} comma-separated numbers, got '{text}'")
    return values
