"""Backbone registry, ``build_model`` and the checkpoint format.

Checkpoint (INTERFACES.md): ``torch.save({"model": state_dict, "model_conf": to_dict(ModelConfig),
"step": int, "config": to_dict(PipelineConfig) | None, "kind": "patchrecon-checkpoint", ...extra})``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from ..config import ModelConfig, from_dict, to_dict
from ..errors import PatchreconError
from ..workspace import atomic_path
from .casmvsnet import CascadeMVSNet
from .modules import to_channels_last
from .mvsnet import MVSNet

BACKBONES: dict[str, type[nn.Module]] = {"casmvsnet": CascadeMVSNet, "mvsnet": MVSNet}
CHECKPOINT_KIND = "patchrecon-checkpoint"


def build_model(conf: ModelConfig) -> nn.Module:
    """The backbone named by ``conf.backbone``, randomly initialised (train mode)."""
    if conf.backbone not in BACKBONES:
        raise PatchreconError(f"unknown backbone '{conf.backbone}' (choose from {', '.join(BACKBONES)})")
    return BACKBONES[conf.backbone](conf)


def save_checkpoint(path: Path, model: nn.Module, model_conf: ModelConfig, step: int, config: Any = None,
                    **extra: Any) -> Path:
    """Write a checkpoint atomically (temp file + rename); ``config`` a PipelineConfig or None."""
    ckpt = {
        "model": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
        "model_conf": to_dict(model_conf),
        "step": int(step),
        "config": to_dict(config) if config is not None else None,
        "kind": CHECKPOINT_KIND,
        **extra,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)
    return path


def read_checkpoint(path: Path) -> dict:
    """The checkpoint dict, or PatchreconError naming the file when missing / corrupt / foreign."""
    path = Path(path)
    if not path.is_file():
        raise PatchreconError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a damaged zip or pickle fails in many ways (KeyError, struct.error, ...)
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise PatchreconError(f"checkpoint {path} is corrupt or not a torch file: {first}") from e
    if not isinstance(ckpt, dict) or ckpt.get("kind") != CHECKPOINT_KIND \
            or not _state_dict(ckpt.get("model")) or not isinstance(ckpt.get("model_conf"), dict):
        raise PatchreconError(f"{path} is not a patchrecon checkpoint")
    return ckpt


def _check_fits(conf: ModelConfig, state: dict, path: Path) -> None:
    """The network ``conf`` describes, built on the meta device (no memory), has exactly the tensor
    shapes of ``state``: a damaged model_conf asking for huge widths never allocates them."""
    try:
        with torch.device("meta"):
            want = {k: tuple(v.shape) for k, v in build_model(conf).state_dict().items()}
    except (RuntimeError, ValueError, TypeError, OverflowError) as e:
        raise PatchreconError(f"checkpoint {path}: its model_conf builds no network ({str(e)[:120]})") from e
    got = {k: tuple(v.shape) for k, v in state.items()}
    if got != want:
        diff = sorted(set(got) ^ set(want)) or [k for k in sorted(want) if got[k] != want[k]]
        raise PatchreconError(f"checkpoint {path} does not fit the configured {conf.backbone} "
                              f"(widths / stages differ): first mismatch {diff[0]}")


def _state_dict(obj: Any) -> bool:
    return isinstance(obj, dict) and all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                         for k, v in obj.items())


def load_checkpoint(path: Path, conf: ModelConfig | None = None) -> tuple[nn.Module, dict]:
    """Build the checkpoint's model and load its weights (eval mode).

    Args:
        conf: the ModelConfig the caller expects, or None to use the checkpoint's own. A different
            backbone or architecture (weights that do not fit) raises PatchreconError naming the file.
    Returns:
        (model, checkpoint dict).
    """
    ckpt = read_checkpoint(path)
    saved = from_dict(ModelConfig, ckpt["model_conf"])
    conf = conf or saved
    if conf.backbone != saved.backbone:
        raise PatchreconError(f"checkpoint {path} holds a '{saved.backbone}' network, "
                              f"the config asks for '{conf.backbone}'")
    _check_fits(conf, ckpt["model"], path)
    model = build_model(conf)
    try:
        model.load_state_dict(ckpt["model"], strict=True)
    except (RuntimeError, ValueError, TypeError) as e:
        first = str(e).splitlines()[0] if str(e) else "shape mismatch"
        raise PatchreconError(f"checkpoint {path} does not fit the configured {conf.backbone} "
                              f"(widths / stages differ): {first}") from e
    if conf.channels_last:
        to_channels_last(model)
    return model.eval(), ckpt
