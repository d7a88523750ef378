"""The network: differentiable warping, the MVSNet / CascadeMVSNet backbones, checkpoints.

``build_model(ModelConfig)`` → nn.Module; ``out = model(images, K, cam_from_world, depth_min,
depth_max)`` (shapes in ``models.mvsnet``); ``load_checkpoint`` / ``save_checkpoint`` in ``registry``.
"""

from .modules import pad_to_multiple
from .registry import BACKBONES, build_model, load_checkpoint, save_checkpoint

__all__ = ["BACKBONES", "build_model", "load_checkpoint", "pad_to_multiple", "save_checkpoint"]
