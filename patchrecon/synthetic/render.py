"""Render one view of a ``World``: Open3D ray casting (CPU) for visibility, exact float64 depth from the
hit triangle's plane, numpy shading (solid texture or photo crop × Lambert + ambient, optional
shadows and Blinn-Phong highlights), an environment at infinity for rays that hit nothing, per-view
exposure gain and white balance, gamma 2.2 and Gaussian sensor noise.

The background is a sky/floor gradient with soft clouds that depends only on the ray direction, i.e.
it lies at infinity: it has no depth (GT depth 0, mask 0) and it is photo-consistent only for
infinitely distant hypotheses, like a real sky. It gives photometric losses ordinary image content
(not a black void) without pretending to be geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .cameras import light_direction
from .materials import WEAK_AMPLITUDE
from .noise import PATTERNS, fbm
from .photos import WEAK_STD, sample_texture
from .presets import Preset
from .world import World

GAMMA = 2.2
SHADOW_OFFSET = 0.05
"""mm: shadow rays start this far off the surface along its normal."""


@dataclass
class Geometry:
    """All triangles of a world flattened, for per-hit lookups."""

    corners: np.ndarray
    """(T, 3, 3) float64 triangle corners."""
    normals: np.ndarray
    """(T, 3, 3) float64 per-corner shading normals (face normal for flat meshes)."""
    planes: np.ndarray
    """(T, 4) float64 unit face normal n and offset n·v0 of every triangle's plane."""
    offsets: np.ndarray
    """(G,) int64 index of each mesh's first triangle."""


def flatten(world: World) -> Geometry:
    corners, normals, offsets, n = [], [], [], 0
    for m in world.meshes:
        c = m.vertices[m.triangles]
        if m.material.smooth and m.vertex_normals is not None:
            nrm = m.vertex_normals[m.triangles]
        else:
            face = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
            face /= np.linalg.norm(face, axis=1, keepdims=True)
            nrm = np.repeat(face[:, None], 3, axis=1)
        corners.append(c)
        normals.append(nrm)
        offsets.append(n)
        n += len(c)
    corners = np.concatenate(corners)
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    planes = np.c_[n, np.einsum("ij,ij->i", n, corners[:, 0])]
    return Geometry(corners, np.concatenate(normals), planes, np.array(offsets, dtype=np.int64))


@dataclass
class Hits:
    """What the rays of one view hit. Per-pixel arrays are flat (H·W,); per-hit arrays (N, ...)."""

    depth: np.ndarray
    """(H·W,) float64 camera z, 0 where the ray hits nothing."""
    index: np.ndarray
    """(N,) flat pixel index of every hit."""
    geometry: np.ndarray
    """(N,) mesh index."""
    points: np.ndarray
    """(N, 3) world points."""
    normals: np.ndarray
    """(N, 3) unit shading normals facing the camera."""
    dirs: np.ndarray
    """(H·W, 3) unit ray directions (world)."""
    face_normals: np.ndarray | None = None
    """(N, 3) unit geometric normal of the hit triangle (either orientation)."""


def pixel_rays(K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int) -> tuple[np.ndarray, ...]:
    """Camera centre (3,) and per-pixel world directions (H·W, 3) scaled so that camera z = 1.

    Pixel (u, v) is sampled at its centre (u, v) (OpenCV convention), row-major.
    """
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    # (M @ X.T).T: a 3x3 times (3, N) product is far faster than (N, 3) @ (3, 3) in BLAS.
    return -R.T @ t, np.ascontiguousarray((R.T @ np.linalg.inv(K) @ pix.T).T)


def intersect(scene: o3d.t.geometry.RaycastingScene, geom: Geometry, center: np.ndarray,
              dirs: np.ndarray) -> Hits:
    """Cast the rays, then recompute each hit exactly (float64) on its triangle's plane."""
    rays = np.concatenate([np.broadcast_to(center, dirs.shape), dirs], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = ans["t_hit"].numpy()
    index = np.flatnonzero(np.isfinite(t_hit))
    gid = ans["geometry_ids"].numpy()[index].astype(np.int64)
    tri = geom.offsets[gid] + ans["primitive_ids"].numpy()[index].astype(np.int64)
    plane = geom.planes[tri]
    d = dirs[index]
    z = (plane[:, 3] - plane[:, :3] @ center) / np.einsum("ij,ij->i", d, plane[:, :3])
    depth = np.zeros(len(dirs))
    depth[index] = z
    points = center + d * z[:, None]
    bary = ans["primitive_uvs"].numpy()[index].astype(np.float64)
    w = np.stack([1.0 - bary.sum(1), bary[:, 0], bary[:, 1]], axis=1)
    normals = np.einsum("nk,nkc->nc", w, geom.normals[tri])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals *= np.where(np.einsum("ij,ij->i", normals, d) > 0, -1.0, 1.0)[:, None]
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    return Hits(depth, index, gid, points, normals, unit, plane[:, :3])


def surface(world: World, hits: Hits) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) linear albedo and (N,) weak-texture flags from each mesh's material (solid texture or
    photo crop) at the world hit points."""
    out, weak = np.zeros((len(hits.index), 3)), np.zeros(len(hits.index), dtype=bool)
    for g, mesh in enumerate(world.meshes):
        sel = np.flatnonzero(hits.geometry == g)
        if len(sel) == 0:
            continue
        m = mesh.material
        c1 = np.asarray(m.color)
        if m.pattern == "photo":
            tex = sample_texture(mesh.texture, hits.points[sel], hits.face_normals[sel], hits.normals[sel],
                                 m.smooth)
            out[sel] = c1 + m.amplitude * (tex[:, :3] - c1)
            weak[sel] = (m.amplitude * tex[:, 3] < WEAK_STD) | (m.amplitude < WEAK_AMPLITUDE)
            continue
        t = PATTERNS[m.pattern](hits.points[sel], world.texture_table, m.frequency)
        c2 = np.asarray(m.color2)
        out[sel] = c1 + (m.amplitude * t)[:, None] * (c2 - c1)
        weak[sel] = m.weak
    return out, weak


def shade(world: World, scene: o3d.t.geometry.RaycastingScene, hits: Hits, preset: Preset,
          light: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """(N, 3) linear radiance: ``albedo`` (N, 3) × (ambient + diffuse · lit) + highlights · lit."""
    n_dot_l = np.clip(hits.normals @ light, 0.0, None)
    lit = n_dot_l > 0
    if preset.shadows and lit.any():
        sel = np.flatnonzero(lit)
        origins = hits.points[sel] + SHADOW_OFFSET * hits.normals[sel]
        rays = np.concatenate([origins, np.broadcast_to(light, origins.shape)], axis=1).astype(np.float32)
        lit[sel] = ~scene.test_occlusions(o3d.core.Tensor(rays)).numpy()
    diffuse = preset.ambient + (1.0 - preset.ambient) * n_dot_l * lit
    radiance = albedo * diffuse[:, None]
    if preset.specular > 0:
        ks = np.array([m.material.specular for m in world.meshes])[hits.geometry] * preset.specular
        shin = np.array([m.material.shininess for m in world.meshes])[hits.geometry]
        half = light - hits.dirs[hits.index]
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        n_dot_h = np.clip(np.einsum("ij,ij->i", hits.normals, half), 0.0, None)
        radiance += (ks * n_dot_h**shin * lit)[:, None]
    return radiance


def environment(world: World, dirs: np.ndarray) -> np.ndarray:
    """(M, 3) linear radiance of the background at infinity for unit directions ``dirs`` (M, 3)."""
    up = dirs[:, 2:3]
    horizon, zenith = np.array([0.72, 0.74, 0.78]), np.array([0.30, 0.45, 0.72])
    floor = np.array([0.20, 0.19, 0.18])
    sky = horizon + np.clip(up * 2.5, 0.0, 1.0) * (zenith - horizon)
    sky = np.where(up < 0, horizon + np.clip(-up * 6.0, 0.0, 1.0) * (floor - horizon), sky)
    clouds = fbm(dirs * 1000.0, world.texture_table, 1.0 / 300.0, 4)
    return sky * (0.55 + 0.9 * np.clip(0.5 + (clouds - 0.5) * 2.5, 0.0, 1.0))[:, None]


def expose(radiance: np.ndarray, gain: float, noise_sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Linear radiance (..., 3) → 8-bit sRGB-like values with gain, gamma 2.2 and Gaussian noise."""
    encoded = np.clip(radiance * gain, 0.0, 1.0) ** (1.0 / GAMMA) * 255.0
    if noise_sigma > 0:
        encoded = encoded + rng.normal(0.0, noise_sigma, size=encoded.shape)
    return np.clip(np.round(encoded), 0, 255).astype(np.uint8)


def white_balance(seed: int, view: int, amount: float) -> np.ndarray:
    """(3,) per-view RGB gains: red and blue exp(U(−amount, amount)) relative to green.

    Example:
        >>> g = white_balance(0, 3, 0.1)
        >>> bool(g[1] == 1.0 and np.all(np.abs(np.log(g)) <= 0.1))
        True
    """
    r, b = np.exp(np.random.default_rng([seed, 101, view]).uniform(-amount, amount, size=2))
    return np.array([r, 1.0, b])


@dataclass
class Rendered:
    image: np.ndarray
    """(H, W, 3) uint8 RGB."""
    depth: np.ndarray
    """(H, W) float32 GT depth, 0 = background."""
    weak: np.ndarray
    """(H, W) bool: pixel on a weakly textured surface."""
    hits: Hits


def render_view(world: World, scene: o3d.t.geometry.RaycastingScene, geom: Geometry, preset: Preset,
                K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int, view: int,
                seed: int) -> Rendered:
    """One photo with its GT depth and weak-texture mask; deterministic in (seed, view)."""
    center, dirs = pixel_rays(K, cam_from_world, width, height)
    hits = intersect(scene, geom, center, dirs)
    radiance = np.zeros((width * height, 3))
    colors, weak_hits = surface(world, hits)
    light = light_direction(view, preset.light_motion)
    radiance[hits.index] = shade(world, scene, hits, preset, light, colors)
    background = np.flatnonzero(hits.depth == 0)
    radiance[background] = environment(world, hits.dirs[background])
    if preset.white_balance > 0:
        radiance *= white_balance(seed, view, preset.white_balance)
    rng = np.random.default_rng([seed, 100, view])
    lo, hi = preset.gain_range
    gain = rng.uniform(lo, hi) if hi > lo else lo
    image = expose(radiance, gain, preset.noise_sigma, rng)
    weak = np.zeros(width * height, dtype=bool)
    weak[hits.index] = weak_hits
    return Rendered(image.reshape(height, width, 3), hits.depth.reshape(height, width).astype(np.float32),
                    weak.reshape(height, width), hits)
