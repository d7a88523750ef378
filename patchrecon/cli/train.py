"""`patchrecon train DATA... OUT` and `patchrecon selfsupervise WORKSPACE`."""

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

DeviceOpt = typer.Option(None, "--device", help="cpu or cuda.")
Bf16Opt = typer.Option(None, "--bf16/--no-bf16", help="bf16 autocast (where the hardware supports it).")
SeedOpt = typer.Option(None, "--seed", help="Random seed (runs on the CPU are bit-reproducible).")
ThreadsOpt = typer.Option(None, "--threads", help="torch threads (0: torch's default).")


@app.command()
def train(
    paths: list[Path] = typer.Argument(..., metavar="DATA... OUT",
                                       help="Training scenes (workspaces, synthetic scenes, MVSNet/DTU "
                                            "datasets or folders of them), then the output folder."),
    epochs: int = typer.Option(None, "--epochs", help="Passes over the samples (paper: 6)."),
    batch_size: int = typer.Option(None, "--batch-size", help="Samples per step."),
    lr: float = typer.Option(None, "--lr", help="Adam learning rate (halved every --lr-halve-every epochs)."),
    lr_halve_every: int = typer.Option(None, "--lr-halve-every", help="Epochs between lr halvings."),
    height: int = typer.Option(None, "--height", help="Crop height (multiple of 32)."),
    width: int = typer.Option(None, "--width", help="Crop width (multiple of 32)."),
    max_image_size: int = typer.Option(None, "--max-image-size", help="Longest side before cropping."),
    sources: int = typer.Option(None, "--sources", "--views", help="Source views per sample (paper: 4)."),
    max_steps: int = typer.Option(None, "--max-steps", help="Stop at this step (0: no limit)."),
    max_minutes: float = typer.Option(None, "--max-minutes", help="Stop after this many minutes."),
    checkpoint_every: int = typer.Option(None, "--checkpoint-every", help="Steps between checkpoints."),
    init_weights: str = typer.Option(None, "--weights", help="Start from this checkpoint (default: random)."),
    cam_format: str = typer.Option(None, "--cam-format",
                                   help="MVSNet depth lines: auto, mvsnet, patchmatchnet."),
    workers: int = typer.Option(None, "--workers", help="DataLoader worker processes."),
    device: str = DeviceOpt,
    bf16: bool = Bf16Opt,
    seed: int = SeedOpt,
    threads: int = ThreadsOpt,
    resume: bool = typer.Option(False, "--resume", help="Continue the run in OUT exactly where it stopped."),
    preset: str = PresetOpt,
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
) -> None:
    """Unsupervised training (PatchMVSNet losses, no ground truth) → OUT/checkpoints/last.pt."""
    from ..errors import PatchreconError
    from ..train import train as run_train

    if len(paths) < 2:
        raise PatchreconError("usage: patchrecon train DATA... OUT (at least one data folder, then OUT)")
    conf = build_config(preset, config, set_, {
        "epochs": epochs, "batch_size": batch_size, "lr": lr, "lr_halve_every": lr_halve_every,
        "height": height, "width": width, "max_image_size": max_image_size, "num_sources": sources,
        "max_steps": max_steps, "max_minutes": max_minutes, "checkpoint_every": checkpoint_every,
        "init_weights": init_weights, "cam_format": cam_format, "num_workers": workers, "device": device,
        "bf16": bf16, "seed": seed, "num_threads": threads}, section="train")
    path = run_train(conf, paths[:-1], paths[-1], resume=resume)
    typer.echo(f"checkpoint: {path}")


@app.command()
def selfsupervise(
    workspace: Path = typer.Argument(..., help="Workspace with scene.json (after `patchrecon views`)."),
    weights: str = typer.Option(None, "--weights", help="Start: 'default' (shipped), 'none' or a path."),
    steps: int = typer.Option(None, "--steps", help="Adaptation steps."),
    max_minutes: float = typer.Option(None, "--max-minutes", help="Time budget (minutes)."),
    lr: float = typer.Option(None, "--lr", help="Adam learning rate."),
    height: int = typer.Option(None, "--height", help="Crop height (multiple of 32)."),
    width: int = typer.Option(None, "--width", help="Crop width (multiple of 32)."),
    max_image_size: int = typer.Option(None, "--max-image-size", help="Longest side before cropping."),
    sources: int = typer.Option(None, "--sources", "--views", help="Source views per sample."),
    pseudo_rounds: int = typer.Option(None, "--pseudo-rounds",
                                      help="Pseudo-label self-training rounds (0: photometric only)."),
    device: str = DeviceOpt,
    bf16: bool = Bf16Opt,
    seed: int = SeedOpt,
    threads: int = ThreadsOpt,
    preset: str = PresetOpt,
    config: Path = ConfigOpt,
    set_: list[str] = SetOpt,
    overwrite: bool = OverwriteOpt,
    executor: str = ExecutorOpt,
    ray_address: str = RayAddressOpt,
) -> None:
    """Adapt the network on the scene's own views → WORKSPACE/checkpoints/adapted.pt
    (--executor ray: data-parallel on Ray Train's CPU workers)."""
    from ..selfsup import main as run_selfsup
    from ..workspace import Workspace

    conf = build_config(preset, config, set_, {
        "selfsup.weights": weights, "selfsup.steps": steps, "selfsup.max_minutes": max_minutes,
        "selfsup.lr": lr, "selfsup.height": height, "selfsup.width": width,
        "selfsup.max_image_size": max_image_size, "selfsup.pseudo_rounds": pseudo_rounds,
        "train.num_sources": sources, "train.device": device,
        "train.bf16": bf16, "train.seed": seed, "train.num_threads": threads})
    apply_options(conf, executor_options(executor, ray_address))
    path = run_selfsup(conf, workspace, overwrite=overwrite, executor=conf.executor)
    info = Workspace(workspace).read_summary().get("selfsupervise", {})
    if "loss_before" in info:
        typer.echo(f"loss {info['loss_before']:.4f} → {info['loss_after']:.4f} after {info['steps']} steps")
    typer.echo(f"checkpoint: {path}")
