"""`patchrecon view WORKSPACE`: the live 3D viewer (viser) of a workspace, until Ctrl-C."""

from __future__ import annotations

from pathlib import Path

import typer

from ..report.viewer import ViewerConfig
from .app import app

_D = ViewerConfig()


@app.command()
def view(
    workspace: Path = typer.Argument(..., help="Workspace to show (cameras, cloud, mesh, depth maps)."),
    port: int = typer.Option(_D.port, "--port", help="Port of the web viewer."),
    host: str = typer.Option(_D.host, "--host", help="Interface (0.0.0.0: reachable from other machines)."),
    max_points: int = typer.Option(_D.max_points, "--max-points", help="Points of the cloud sent."),
) -> None:
    """Serve WORKSPACE in the browser: cameras with their photos, the cloud, the mesh, and a slider
    choosing which view's depth map is shown as points. Needs viser (patchrecon[viewer])."""
    from ..report.viewer import main

    main(workspace, ViewerConfig(host=host, port=port, max_points=max_points))
