"""Named synthetic-scene presets (registry ``PRESETS``): texture, lighting, exposure, highlights,
sensor noise and camera layout. ``patchrecon synth --help`` lists them with their descriptions.

The presets in ``PHOTO_PRESETS`` texture their surfaces with crops of real photos and need
``generate(..., texture_dir=FOLDER)`` (``patchrecon synth --textures FOLDER``): any folder of images,
searched recursively. ``texture_dir`` also works with every other preset: its textured (not weak)
procedural materials then become photo crops, its weak ones stay weak.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from .materials import ROLES, Material, photo_materials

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
    white_balance: float = 0.0
    """Per-view white balance: red and blue gains exp(U(−x, x)) relative to green (0: neutral)."""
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
PHOTO = {**photo_materials(RICH),
         "ground": Material(pattern="photo", amplitude=1.0, specular=0.15, shininess=60.0),
         "wall": Material(pattern="photo", amplitude=1.0, specular=0.1)}
"""Photo crops on every role, with highlights on the ground, walls/panels, boxes, spheres and the blob."""
PHOTO_WEAK = {**PHOTO, "ground": WEAK["ground"], "wall": WEAK["wall"]}
"""Photo crops, but the ground and the walls/panels near-uniform white (weak texture)."""
assert all(set(m) == set(ROLES) for m in (RICH, WEAK, PHOTO, PHOTO_WEAK))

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

_photo = Preset("the orbit table textured with crops of real photos (needs texture_dir), fixed light, mild "
                "highlights, exposure 0.85–1.15× and white balance ±5 % per view", materials=PHOTO,
                gain_range=(0.85, 1.15), white_balance=0.05, specular=0.6, noise_sigma=1.5)
_clutter = replace(_photo, description="photo textures (needs texture_dir) on panels at several "
                   "orientations, thin poles and slats, an open crate, a bowl and steps; the light turns 15° "
                   "per view, highlights, exposure 0.7–1.3× and white balance ±10 % per view, noise σ = 2",
                   world="clutter", light_motion=15.0, gain_range=(0.7, 1.3), white_balance=0.1, specular=1.0,
                   noise_sigma=2.0)
PHOTO_PRESETS: dict[str, Preset] = {
    "photo": _photo,
    "photo_clutter": _clutter,
    "photo_clutter_weak": replace(_clutter, description="photo_clutter with a near-uniform white ground and "
                                  "panels (weak texture beside photo texture; needs texture_dir)",
                                  materials=PHOTO_WEAK),
    "photo_facade": replace(_photo, description="forward-facing cameras before the relief wall, photo "
                            "textures (needs texture_dir), exposure 0.7–1.3×, white balance ±10 % per view",
                            layout="facade", gain_range=(0.7, 1.3), white_balance=0.1),
}
"""Presets textured with real photos (all need ``texture_dir``), for unsupervised pretraining."""
PRESETS.update(PHOTO_PRESETS)
