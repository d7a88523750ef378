"""`patchrecon demo OUT`: the built-in scene through the whole pipeline, then its metrics."""

from __future__ import annotations

from pathlib import Path

import typer

from .app import OverwriteOpt, SetOpt, app


@app.command()
def demo(
    out: Path = typer.Argument(Path("demo_out"), help="Output folder (scene/, recon/, metrics.json)."),
    weights: str = typer.Option(None, "--weights", help="Start checkpoint: path, 'default' or 'none'."),
    adapt: bool = typer.Option(True, "--adapt/--no-adapt", help="Self-supervise on the scene first."),
    set_: list[str] = SetOpt,
    overwrite: bool = OverwriteOpt,
) -> None:
    """Generate a weakly textured synthetic scene, reconstruct it, evaluate against exact GT."""
    from ..config import replace_path
    from ..demo import demo as run_demo
    from ..demo import demo_config
    from .app import parse_sets

    conf = demo_config()
    parse_sets(conf, set_)
    if weights is not None:
        replace_path(conf, "selfsup.weights", weights)
        replace_path(conf, "depth.weights", "adapted" if adapt else weights)
    run_demo(out, conf, overwrite=overwrite, adapt=adapt)
