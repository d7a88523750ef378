"""The Typer app and the shared CLI plumbing (error reporting, config building, options)."""

from __future__ import annotations

from pathlib import Path

import typer

from ..config import PipelineConfig, load_yaml, preset, replace_path

app = typer.Typer(
    name="patchrecon",
    help="Photos → dense point cloud and mesh with unsupervised PatchMVSNet, on the CPU.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)



@app.callback()
def _root() -> None:
    """Photos → dense point cloud and mesh with unsupervised PatchMVSNet, on the CPU.

    Add --verbose to any command for tracebacks and third-party logs.
    """


PresetOpt = typer.Option("default", "--preset", help="Config preset: fast, default or quality.")
ConfigOpt = typer.Option(None, "--config", help="A config.yaml to start from (e.g. an earlier run's).")
SetOpt = typer.Option(None, "--set", help="Override a config field: --set fusion.conf_threshold=0.6")
OverwriteOpt = typer.Option(False, "--overwrite", help="Redo finished outputs instead of skipping them.")
ExecutorOpt = typer.Option(None, "--executor", help="Where the views run: local (default) or ray.")
RayAddressOpt = typer.Option(
    None, "--ray-address", help="Ray cluster: auto or HOST:PORT (default: $RAY_ADDRESS, else a private "
    "instance on this machine).")


def executor_options(name: str | None, address: str | None) -> dict:
    """``--executor`` / ``--ray-address`` as ``apply_options`` keys (an address implies ray)."""
    if address and not name:
        name = "ray"
    return {"executor.name": name, "executor.address": address}


def build_config(preset_name: str = "default", config: Path | None = None,
                 sets: list[str] | None = None, options: dict | None = None,
                 section: str = "") -> PipelineConfig:
    """Preset or YAML file, then ``--set key=value`` overrides (values parsed as YAML scalars), then
    the command's own options: ``{"key": value}`` (under ``section.`` when given), None = not given."""
    conf = load_yaml(config) if config else preset(preset_name)
    parse_sets(conf, sets)
    return apply_options(conf, options, section)


def apply_options(conf: PipelineConfig, options: dict | None, section: str = "") -> PipelineConfig:
    """Set ``conf.<section>.<key> = value`` for every option the user gave (None = not given)."""
    for key, value in (options or {}).items():
        if value is not None:
            replace_path(conf, f"{section}.{key}" if section else key, value)
    return conf


def parse_sets(conf: PipelineConfig, sets: list[str] | None) -> PipelineConfig:
    """Apply ``key=value`` overrides (values parsed as YAML scalars/lists) to ``conf``."""
    import yaml

    for item in sets or []:
        key, sep, raw = item.partition("=")
        if not sep:
            from ..errors import PatchreconError

            raise PatchreconError(f"--set expects key=value, got '{item}'")
        value = yaml.safe_load(raw)
        if isinstance(value, list):
            value = tuple(value)
        replace_path(conf, key.strip(), value)
    return conf
