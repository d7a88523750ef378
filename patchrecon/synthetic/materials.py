"""Surface materials of the synthetic scenes (no heavy imports: the CLI lists presets cheaply)."""

from __future__ import annotations

from dataclasses import dataclass, replace

WEAK_AMPLITUDE = 0.05
"""Surfaces whose texture amplitude is below this are 'weakly textured' (exported as weak_masks)."""


@dataclass
class Material:
    """How a surface looks: base colour blended with a solid-texture pattern."""

    color: tuple[float, float, float] = (0.8, 0.8, 0.8)
    """Linear RGB albedo where the pattern is 0."""
    color2: tuple[float, float, float] = (0.2, 0.2, 0.2)
    """Linear RGB albedo where the pattern is 1."""
    amplitude: float = 0.8
    """Share of the pattern in the albedo (0: uniform ``color``)."""
    pattern: str = "fbm"
    """Pattern name in ``noise.PATTERNS``, or 'photo': a crop of a real photo (``photos``; the albedo
    is ``color`` + amplitude · (photo − ``color``), ``color2`` unused)."""
    frequency: float = 1.0 / 40.0
    """Cycles per mm of the pattern's first octave."""
    specular: float = 0.0
    """Blinn-Phong highlight strength (multiplied by the preset's specular factor)."""
    shininess: float = 30.0
    smooth: bool = False
    """Interpolate vertex normals (curved surfaces) instead of flat triangle normals."""

    @property
    def weak(self) -> bool:
        return self.amplitude < WEAK_AMPLITUDE


ROLES = ("ground", "wall", "box_large", "box_small", "sphere", "detail")
"""Material roles every preset defines."""


def photo_materials(materials: dict[str, Material]) -> dict[str, Material]:
    """The same materials with every textured (not weak) procedural pattern replaced by a photo crop."""
    return {role: m if m.weak or m.pattern == "photo" else replace(m, pattern="photo", amplitude=1.0)
            for role, m in materials.items()}


def uses_photos(materials: dict[str, Material]) -> bool:
    return any(m.pattern == "photo" for m in materials.values())
