"""Named synthetic-scene presets (registry ``PRESETS``): texture, lighting, exposure, highlights,
sensor noise and camera layout. ``patchrecon synth --help`` lists them with their descriptions.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from .materials import ROLES, Material

WHITE = (0.82, 0.82, 0.80)


@dataclass(frozen=True)
class Preset:
    description: str
    layout: str = "orbit"
    """Camera layout: 'orbit' (object-centric) or 'facade' (forward-facing)."""
    world: str = ""
    """Geometry (world.WORLDS); empty: the world named like the layout."""
    materials: dict[str, Material] = field(default_factory=dict)
    """Material per role (see world.ROLES)."""
    light_motion: float = 0.0
    """Degrees of azimuth the directional light turns between consecutive views (0: fixed light)."""
    gain_range: tuple[float, float] = (1.0, 1.0)
    """Per-view exposure gain drawn uniformly from this range."""
    specular: float = 0.0
    """Global factor on the materials' Blinn-Phong highlights (0: purely Lambertian)."""
    noise_sigma: float = 1.0
    """Gaussian sensor noise, standard deviation in 8-bit grey levels."""
    shadows: bool = True
    """Cast shadows from the directional light."""
    ambient: float = 0.35
    """Share of the light that is ambient (lights shadowed and back-facing surfaces)."""


RICH = {
    "ground": Material((0.78, 0.62, 0.45), (0.30, 0.18, 0.10), 0.8, "marble", 1 / 90),
    "wall": Material((0.70, 0.74, 0.80), (0.15, 0.20, 0.30), 0.8, "blobs", 1 / 30),
    "box_large": Material((0.85, 0.35, 0.25), (0.25, 0.08, 0.05), 0.85, "fbm", 1 / 35, specular=0.3),
    "box_small": Material((0.90, 0.85, 0.30), (0.10, 0.10, 0.30), 0.9, "blobs", 1 / 18, specular=0.3),
    "sphere": Material((0.35, 0.70, 0.40), (0.05, 0.20, 0.10), 0.8, "fbm", 1 / 25, 0.8, 40.0, True),
    "detail": Material((0.80, 0.78, 0.70), (0.25, 0.15, 0.30), 0.8, "marble", 1 / 30, 0.5, 25.0, True),
}
WEAK = {
    **RICH,
    "ground": Material(WHITE, (0.6, 0.6, 0.6), 0.01, "fbm", 1 / 60),
    "wall": Material(WHITE, (0.6, 0.6, 0.6), 0.01, "fbm", 1 / 60),
    "box_large": Material(WHITE, (0.6, 0.6, 0.6), 0.015, "fbm", 1 / 40, specular=0.3),
    "sphere": Material(WHITE, (0.6, 0.6, 0.6), 0.02, "fbm", 1 / 25, 0.8, 40.0, True),
}
assert set(RICH) == set(ROLES) and set(WEAK) == set(ROLES)

_rich = Preset("rich solid textures everywhere, fixed light, mild noise (DTU-like easy case)", materials=RICH)
_weak = Preset("large near-uniform white ground, wall, box and sphere; two textured objects anchor SfM "
               "(the case PatchMVSNet targets; used by `patchrecon demo`)", materials=WEAK)

PRESETS: dict[str, Preset] = {
    "rich": _rich,
    "weak": _weak,
    "lighting": replace(_rich, description="rich textures; the light turns 25° per view and the exposure "
                        "gain varies 0.6–1.4× per view (photometric-consistency stress)",
                        light_motion=25.0, gain_range=(0.6, 1.4)),
    "specular": replace(_rich, description="rich textures with view-dependent Blinn-Phong highlights on the "
                        "spheres, boxes and the detailed object", specular=1.0),
    "noisy": replace(_rich, description="rich textures with strong sensor noise (σ = 6 grey levels)",
                     noise_sigma=6.0),
    "facade": replace(_rich, description="forward-facing cameras in front of a textured wall with relief "
                      "and objects", layout="facade"),
    "facade_weak": replace(_weak, description="forward-facing cameras, near-uniform white wall and ground",
                           layout="facade"),
    "plane": replace(_rich, description="one richly textured 1 m × 1 m ground plane and nothing else, orbit "
                     "cameras (known-answer metric checks, e.g. with --offset / --crop)", world="plane"),
    "hard": replace(_weak, description="weak texture + moving light + exposure changes + highlights + "
                    "noise (σ = 3) all at once", light_motion=25.0, gain_range=(0.7, 1.3), specular=1.0,
                    noise_sigma=3.0),
}
