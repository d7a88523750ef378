"""Metrics against ground truth: point clouds (DTU accuracy/completeness, P/R/F), depth maps,
foreground masks (visual hull) and, in ``poses``, SfM cameras (imported on first use).
"""

from __future__ import annotations

import importlib
from typing import Any

from .depth import evaluate_depth, evaluate_depth_dirs
from .masks import visual_hull_share
from .pointcloud import (
    ObsMask,
    evaluate_cloud,
    load_obs_mask,
    load_plane,
    read_points,
    reduce_points,
)

__all__ = ["evaluate_cloud", "evaluate_depth", "evaluate_depth_dirs", "visual_hull_share", "ObsMask",
           "load_obs_mask", "load_plane", "read_points", "reduce_points"]


def __getattr__(name: str) -> Any:
    """Lazy access to ``patchrecon.evaluation.poses`` (another module, optional)."""
    if name == "poses":
        return importlib.import_module(f"{__name__}.poses")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
