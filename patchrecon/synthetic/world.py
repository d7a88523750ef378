"""The geometry of a synthetic scene: meshes with materials, in millimetres, world z up.

Worlds (registry ``WORLDS``): ``orbit`` (a 1 m table with boxes, spheres, a low wall and a detailed
displaced-sphere object, seen from all around), ``facade`` (a 1.4 m × 0.65 m wall with relief, objects
in front of it, seen from one side), ``plane`` (the bare table) and ``clutter`` (the table with panels at
several orientations, poles, a slat fence, an open crate, a bowl and steps). Object positions jitter
with the seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import open3d as o3d

from .materials import ROLES, Material
from .noise import fbm, lattice_table
from .shapes import make_bowl, make_crate, make_panel, make_pole, make_slats, make_steps, rotation


@dataclass
class Mesh:
    """One triangle mesh in world coordinates (mm) with its role and material."""

    role: str
    vertices: np.ndarray
    """(V, 3) float64."""
    triangles: np.ndarray
    """(T, 3) int32."""
    material: Material = field(default_factory=Material)
    vertex_normals: np.ndarray | None = None
    """(V, 3) float64 unit normals for smooth shading."""
    texture: Any = None
    """``photos.PhotoTexture`` for materials with pattern 'photo' (attached by the generator)."""


@dataclass
class World:
    meshes: list[Mesh]
    texture_table: np.ndarray
    """Lattice of the solid-texture noise (seeded)."""
    texture_log: list[dict] = field(default_factory=list)
    """Where each photo texture came from (``photos.attach_photo_textures``); empty without photos."""

    def raycasting_scene(self) -> o3d.t.geometry.RaycastingScene:
        """Open3D scene whose geometry ids are the indices into ``meshes``."""
        scene = o3d.t.geometry.RaycastingScene()
        for m in self.meshes:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(m.vertices.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(m.triangles.astype(np.int32))
            scene.add_triangles(mesh)
        return scene

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) min / max corner of all geometry."""
        v = np.concatenate([m.vertices for m in self.meshes])
        return np.stack([v.min(0), v.max(0)])


def _legacy_to_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int32)


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def make_quad(x0: float, x1: float, y0: float, y1: float, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A horizontal rectangle at height ``z`` (two triangles, normal +z)."""
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def make_box(size: tuple[float, float, float], center_xy: tuple[float, float], z0: float = 0.0,
             yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A box of ``size`` (x, y, z) standing on height ``z0``, rotated by ``yaw`` degrees about z."""
    v, t = _legacy_to_arrays(o3d.geometry.TriangleMesh.create_box(*size))
    v = (v - [size[0] / 2, size[1] / 2, 0.0]) @ _rot_z(yaw).T + [center_xy[0], center_xy[1], z0]
    return v, t


def make_sphere(radius: float, center: tuple[float, float, float],
                resolution: int = 48) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A UV sphere → (vertices, triangles, unit vertex normals)."""
    v, t = _legacy_to_arrays(o3d.geometry.TriangleMesh.create_sphere(1.0, resolution))
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    return v * radius + center, t, v


def make_blob(radius: float, center: tuple[float, float, float], table: np.ndarray,
              bumpiness: float = 0.22, subdivisions: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The detailed object: an icosphere whose radius is displaced by multi-scale noise."""
    ico = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(subdivisions)
    v, t = _legacy_to_arrays(ico)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    r = radius * (1.0 + bumpiness * (2.0 * fbm(v * 40.0, table, 1.0 / 20.0, 4) - 1.0))
    verts = v * r[:, None] + center
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(t))
    mesh.compute_vertex_normals()
    return verts, t, np.asarray(mesh.vertex_normals, dtype=np.float64)


def _jitter(rng: np.random.Generator, amount: float) -> np.ndarray:
    return rng.uniform(-amount, amount, size=2)


def orbit_world(materials: dict[str, Material], seed: int) -> World:
    """Table top 1 m × 1 m with two boxes, two spheres, a low wall and the displaced blob."""
    rng = np.random.default_rng([seed, 1])
    table = lattice_table(seed)
    meshes = [Mesh("ground", *make_quad(-500, 500, -500, 500), materials["ground"])]
    meshes.append(Mesh("wall", *make_box((640, 30, 150), (0, 335) + _jitter(rng, 10)), materials["wall"]))
    meshes.append(Mesh("box_large", *make_box((210, 150, 120), (-160, -40) + _jitter(rng, 15),
                                              yaw=15 + rng.uniform(-10, 10)), materials["box_large"]))
    meshes.append(Mesh("box_small", *make_box((70, 70, 170), (175, 150) + _jitter(rng, 15),
                                              yaw=35 + rng.uniform(-10, 10)), materials["box_small"]))
    for (x, y), r in (((170, -150), 60.0), ((-210, 175), 35.0)):
        cx, cy = np.array([x, y]) + _jitter(rng, 15)
        v, t, n = make_sphere(r, (cx, cy, r))
        meshes.append(Mesh("sphere", v, t, materials["sphere"], n))
    cx, cy = np.array([45.0, 85.0]) + _jitter(rng, 15)
    v, t, n = make_blob(85.0, (cx, cy, 100.0), table)
    meshes.append(Mesh("detail", v, t, materials["detail"], n))
    return World(meshes, table)


def facade_world(materials: dict[str, Material], seed: int) -> World:
    """A 1.4 m wall with three relief panels, a forecourt, boxes, a sphere and the blob in front."""
    rng = np.random.default_rng([seed, 2])
    table = lattice_table(seed)
    meshes = [Mesh("ground", *make_quad(-900, 900, -1300, 400), materials["ground"])]
    meshes.append(Mesh("wall", *make_box((1400, 40, 650), (0, 340)), materials["wall"]))
    for x in (-450.0, 0.0, 450.0):
        v, t = make_box((220, 25, 160), (x + rng.uniform(-20, 20), 308), z0=380 + rng.uniform(-20, 20))
        meshes.append(Mesh("wall_relief", v, t, materials["box_small"]))
    meshes.append(Mesh("box_large", *make_box((320, 200, 180), (-330, 60) + _jitter(rng, 20),
                                              yaw=rng.uniform(-15, 15)), materials["box_large"]))
    meshes.append(Mesh("box_small", *make_box((100, 100, 260), (280, -40) + _jitter(rng, 20),
                                              yaw=20 + rng.uniform(-10, 10)), materials["box_small"]))
    cx, cy = np.array([40.0, -170.0]) + _jitter(rng, 20)
    v, t, n = make_sphere(80.0, (cx, cy, 80.0))
    meshes.append(Mesh("sphere", v, t, materials["sphere"], n))
    cx, cy = np.array([520.0, 140.0]) + _jitter(rng, 20)
    v, t, n = make_blob(100.0, (cx, cy, 115.0), table)
    meshes.append(Mesh("detail", v, t, materials["detail"], n))
    return World(meshes, table)


def plane_world(materials: dict[str, Material], seed: int) -> World:
    """Only the 1 m × 1 m ground plane z = 0 (textured like the orbit table)."""
    return World([Mesh("ground", *make_quad(-500, 500, -500, 500), materials["ground"])], lattice_table(seed))


def clutter_world(materials: dict[str, Material], seed: int) -> World:
    """The 1 m table with tilted panels, poles, a slat fence, a crate open towards the front (-y) and
    the top, a bowl, steps, a sphere in the crate and the blob: planes at many orientations, thin
    structures with the ground showing between them, and concavities. Materials by role: panels
    'wall', poles and slats 'box_small', crate and steps 'box_large', bowl 'sphere'."""
    rng = np.random.default_rng([seed, 3])
    table, j = lattice_table(seed), lambda xy, a: tuple(np.asarray(xy, dtype=float) + _jitter(rng, a))
    m, crate_xy, crate_yaw = materials, j((-190, -10), 15), rng.uniform(-20, 20)
    meshes = [Mesh("ground", *make_quad(-500, 500, -500, 500), m["ground"]),
              Mesh("slats", *make_slats(9, 24, 10, 150 + rng.uniform(-20, 40), 16, j((0, 330), 15),
                                        rng.uniform(-10, 10)), m["box_small"]),
              Mesh("crate", *make_crate((210, 170, 130), crate_xy, crate_yaw),
                   m["box_large"]),
              Mesh("steps", *make_steps(4, 160, 55, 40, j((215, 150), 15), rng.uniform(-25, 25)),
                   m["box_large"])]
    panels = (((330, -80), (170, 120), 115, 60, 35), ((-360, 170), (190, 110), 95, -35, 70),
              ((-20, -300), (160, 90), 70, 10, 80))  # (x, y), (width, height), z, yaw, tilt
    for xy, size, z, yaw, tilt in panels:
        cx, cy = j(xy, 15)
        meshes.append(Mesh("panel", *make_panel(*size, (cx, cy, z), yaw + rng.uniform(-15, 15),
                                                tilt + rng.uniform(-10, 10)), m["wall"]))
    for xy in ((70, -90), (-80, 200), (330, 260), (-330, -230), (400, 60)):
        v, t, n = make_pole(rng.uniform(4, 9), rng.uniform(140, 260), j(xy, 25))
        meshes.append(Mesh("pole", v, t, m["box_small"], n))
    cx, cy = j((170, -190), 15)
    v, t, n = make_bowl(75.0, (cx, cy, 75.0))
    meshes.append(Mesh("bowl", v, t, m["sphere"], n))
    ball = np.asarray([*crate_xy, 46.0]) + rotation(crate_yaw) @ [25.0, 20.0, 0.0]  # inside, at the back
    v, t, n = make_sphere(38.0, tuple(ball))
    meshes.append(Mesh("sphere", v, t, m["sphere"], n))
    cx, cy = j((20, 110), 15)
    v, t, n = make_blob(70.0, (cx, cy, 85.0), table)
    meshes.append(Mesh("detail", v, t, m["detail"], n))
    return World(meshes, table)


WORLDS: dict[str, Callable[[dict[str, Material], int], World]] = {
    "orbit": orbit_world,
    "facade": facade_world,
    "plane": plane_world,
    "clutter": clutter_world,
}

__all__ = ["WORLDS", "World", "Mesh", "Material", "ROLES"]
