"""Synthetic scenes with exact ground truth, rendered on the CPU with Open3D ray casting.

``generate(preset, out)`` writes::

    out/images/<NNN>.png        photos (or .jpg), 8-bit RGB
    out/gt_colmap/              COLMAP text model: PINHOLE camera (COLMAP pixel convention),
                                world→camera poses, GT sparse points with tracks
    out/gt_depth/<NNN>.pfm      exact camera-z depth, float32, 0 = background (no surface)
    out/masks/<NNN>.png         foreground (any surface hit) 255, background 0
    out/weak_masks/<NNN>.png    255 on weakly textured surfaces (texture amplitude < 5 %)
    out/gt_points.ply           points on the surfaces seen by ≥ ``gt_min_views`` views (back-projected
                                GT depth on a ``gt_spacing`` voxel grid), with normals and colours
    out/scene.json              patchrecon Scene: GT cameras (OpenCV K), true per-view depth ranges,
                                meta (preset, seed, bounds, units = mm, ...)

Units are millimetres (DTU-like, so `patchrecon eval`'s DTU defaults --density 0.2 --max-dist 20
apply as they are); world z is up. The background is an environment at infinity (sky gradient
with clouds): depth 0 and mask 0 there. Presets are listed in ``PRESETS`` (`patchrecon synth
--help`). The same arguments give byte-identical files.

Photo textures: the presets in ``PHOTO_PRESETS`` (photo, photo_clutter, photo_clutter_weak,
photo_facade) texture the surfaces with crops of real photos and need ``texture_dir``; for
pretraining, e.g. ``[generate(p, root / f"{p}_{s}", seed=s, texture_dir=photos) for p in PHOTO_PRESETS
for s in seeds]`` (``needs_texture_dir(preset)`` tells which presets require it).
"""

from __future__ import annotations

from typing import Any

from .materials import uses_photos
from .presets import PHOTO_PRESETS, PRESETS, Preset

__all__ = ["generate", "PRESETS", "PHOTO_PRESETS", "Preset", "GENERATOR", "needs_texture_dir"]
GENERATOR = "patchrecon.synthetic"


def needs_texture_dir(preset: str) -> bool:
    """True if ``generate(preset, ...)`` needs ``texture_dir`` (a folder of photos)."""
    return uses_photos(PRESETS[preset].materials)


def __getattr__(name: str) -> Any:
    """``generate`` is imported on first use (it pulls in open3d; listing presets does not)."""
    if name == "generate":
        from .generator import generate

        return generate
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
