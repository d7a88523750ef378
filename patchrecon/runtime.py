"""Where a network runs and what it starts from: devices, bf16 autocast, weights specs.

Shared by ``train``, ``selfsupervise`` and ``depth``. Weights specs: ``'default'`` (the checkpoint
shipped in ``patchrecon/weights/``), ``'adapted'`` (a workspace's ``checkpoints/adapted.pt``, else
default), ``'none'`` (random init) or a checkpoint path.
"""

from __future__ import annotations

import contextlib
import hashlib
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import nn

from .config import ModelConfig, from_dict
from .errors import PatchreconError
from .log import logger

# ---------------------------------------------------------------------------------------------
# Devices and precision


def setup_device(device: str, num_threads: int = 0) -> torch.device:
    """The torch device for 'cpu' / 'cuda' (clear error when CUDA is asked for and absent)."""
    if num_threads > 0:
        torch.set_num_threads(num_threads)
    if device == "cuda" and not torch.cuda.is_available():
        raise PatchreconError("--device cuda: no CUDA device is available (use --device cpu)")
    if device not in ("cpu", "cuda"):
        raise PatchreconError(f"unknown device '{device}' (choose cpu or cuda)")
    return torch.device(device)


def bf16_supported(device: torch.device) -> bool:
    """bf16 autocast pays off: CUDA with bf16, or a CPU with AVX-512-bf16 / AMX (oneDNN)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def autocast(device: torch.device, enabled: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast on ``device`` when ``enabled`` (and supported), else a no-op context."""
    if enabled and bf16_supported(device):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# ---------------------------------------------------------------------------------------------
# Weights: 'default' (shipped), 'adapted' (the workspace's), 'none' (random) or a checkpoint path

DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "default.pt"
"""The checkpoint shipped in the package (trained by pipelines/pretrain.py)."""

RUNTIME_FIELDS = ("cost_chunk_mb", "channels_last", "compile_taps", "depth_spacing", "inverse_depth_ratio")
"""ModelConfig fields that the configuration sets even for a checkpoint's network (no weight depends
on them): a user's ``--set model.depth_spacing=linear`` applies to the shipped weights too."""


@dataclass
class Weights:
    """A network ready to use, what it was built from, and a note when something fell back."""

    model: nn.Module
    model_conf: ModelConfig
    source: str
    """The checkpoint path, or 'random init'."""
    note: str = ""
    digest: str = ""
    """The checkpoint file's content (``file_digest``; empty for random init): which weights, where
    ``source`` only says where (the shipped ``default.pt`` is one path for every generation)."""


def file_digest(path: Path) -> str:
    """The first 16 hex digits of the sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def load_weights(spec: str, model_conf: ModelConfig, ws_checkpoints: Path | None = None) -> Weights:
    """Resolve a weights spec. A checkpoint's own ModelConfig wins (it fixes the architecture), but its
    backbone must be the configured one, and the fields of ``RUNTIME_FIELDS`` (how it runs here: memory,
    layouts, where the hypotheses lie) come from ``model_conf``; a corrupt or foreign file raises
    PatchreconError naming it.

    ``'adapted'`` uses ``ws_checkpoints/adapted.pt`` when present, else ``'default'``; ``'default'`` the
    shipped checkpoint, else random init with a note (and one warning).
    """
    from .models.registry import build_model, load_checkpoint, read_checkpoint

    spec = (spec or "none").strip()
    if spec == "adapted":
        path = Path(ws_checkpoints or ".") / "adapted.pt"
        spec = str(path) if ws_checkpoints is not None and path.exists() else "default"
    if spec == "default":
        if not DEFAULT_WEIGHTS.exists():
            note = "no shipped checkpoint (patchrecon/weights/default.pt): random initialisation"
            logger.warning(note)
            return Weights(build_model(model_conf), model_conf, "random init", note)
        spec = str(DEFAULT_WEIGHTS)
    if spec.lower() == "none":
        return Weights(build_model(model_conf), model_conf, "random init")
    saved = from_dict(ModelConfig, read_checkpoint(Path(spec))["model_conf"])
    if saved.backbone != model_conf.backbone:
        raise PatchreconError(f"checkpoint {spec} holds a '{saved.backbone}' network, the config asks for "
                              f"'{model_conf.backbone}' (set model.backbone or pick other weights)")
    conf = replace(saved, **{f: getattr(model_conf, f) for f in RUNTIME_FIELDS})
    model, _ = load_checkpoint(Path(spec), conf)
    return Weights(model, conf, spec, digest=file_digest(Path(spec)))
