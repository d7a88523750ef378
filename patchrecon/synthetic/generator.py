"""`generate()`: render a preset into a scene folder (layout in the package docstring)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from ..errors import PatchreconError
from ..io.pfm import write_pfm
from ..io.ply import write_ply
from ..log import logger
from ..scene import Scene, View
from . import GENERATOR
from .cameras import LAYOUTS, intrinsics
from .export import dedupe, project, sparse_observations, visible_in, write_colmap_text
from .materials import photo_materials, uses_photos
from .photos import attach_photo_textures, list_images
from .presets import PRESETS, Preset
from .render import Rendered, flatten, render_view
from .world import WORLDS


def generate(preset: str, out: Path, seed: int = 0, num_views: int = 20, width: int = 640,
             height: int = 480, image_format: str = "png", gt_spacing: float = 1.0, gt_min_views: int = 2,
             sparse_points: int = 4000, offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
             crop: tuple[float, ...] | None = None, overwrite: bool = False,
             texture_dir: Path | None = None) -> Path:
    """Render the named preset into ``out`` (see the module docstring) and return ``out``.

    ``texture_dir``: a folder of photos (any images, searched recursively; only read) whose crops
    texture the surfaces: required by the presets in ``PHOTO_PRESETS``; with any other preset it turns
    its textured procedural materials into photo crops. The crops follow from the seed and the sorted
    file list; ``scene.json``'s meta lists them (``textures``: mesh, role, image, crop, texel_mm).

    For metric sanity checks: ``offset`` translates the whole scene, cameras included (the photos
    and depth maps stay identical, the GT points move by exactly ``offset``); ``crop``
    (x0, y0, z0, x1, y1, z1) keeps only the GT points inside that box (applied after ``offset``).

    An existing scene made with the same arguments is kept (skipped) unless ``overwrite``; the folder
    appears whole (written beside it, then renamed), so a killed run leaves no half scene.
    """
    spec = _check_args(preset, num_views, width, height, image_format, gt_spacing, texture_dir)
    out = Path(out)
    params = {"preset": preset, "seed": seed, "num_views": num_views, "width": width, "height": height,
              "image_format": image_format, "gt_spacing": gt_spacing, "gt_min_views": gt_min_views,
              "sparse_points": sparse_points, "offset": [float(v) for v in offset],
              "crop": None if crop is None else [float(v) for v in crop]}
    if texture_dir is not None:  # only then: the params (and scene.json) of other scenes stay as they were
        params["texture_dir"] = str(Path(texture_dir).resolve())
    if _existing(out, params, overwrite):
        logger.info(f"{out} already holds this synthetic scene: kept (use overwrite to redo)")
        return out
    t0 = time.perf_counter()
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        meta = _render_all(spec, tmp, params)
        _replace_dir(tmp, out, overwrite)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    logger.info(f"synthetic '{preset}' → {out}: {num_views} views {width}×{height}, {meta['gt_points']} GT "
                f"points, {time.perf_counter() - t0:.1f} s")
    return out


def _check_args(preset: str, num_views: int, width: int, height: int, image_format: str,
                gt_spacing: float, texture_dir: Path | None) -> Preset:
    if preset not in PRESETS:
        raise PatchreconError(f"unknown synthetic preset '{preset}' (choose from {', '.join(PRESETS)})")
    if num_views < 2:
        raise PatchreconError(f"a synthetic scene needs at least 2 views, got {num_views}")
    if width < 16 or height < 16:
        raise PatchreconError(f"image size {width}×{height} is too small (at least 16×16)")
    if image_format not in ("png", "jpg"):
        raise PatchreconError(f"image format must be 'png' or 'jpg', got '{image_format}'")
    if not gt_spacing > 0:
        raise PatchreconError(f"gt_spacing must be positive, got {gt_spacing}")
    if texture_dir is None and uses_photos(PRESETS[preset].materials):
        raise PatchreconError(f"preset '{preset}' textures its surfaces with crops of real photos: pass "
                              f"texture_dir (--textures DIR), a folder of images")
    if texture_dir is not None:
        list_images(Path(texture_dir))  # raises now, before anything is rendered, if it holds none
    return PRESETS[preset]


def _existing(out: Path, params: dict, overwrite: bool) -> bool:
    """True if ``out`` already holds this scene; raises if it holds something we must not replace."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return False
    meta = _synthetic_meta(out)
    if meta is None:
        raise PatchreconError(f"{out} exists and is not a synthetic scene: choose a new or empty folder")
    if meta.get("synthetic") == params and not overwrite:
        return True
    if not overwrite:
        raise PatchreconError(f"{out} holds a different synthetic scene ({meta.get('preset')}, seed "
                              f"{meta.get('seed')}): pass overwrite (--overwrite) to replace it")
    return False


def _synthetic_meta(out: Path) -> dict | None:
    try:
        meta = Scene.from_json(out / "scene.json").meta
    except PatchreconError:
        return None
    return meta if meta.get("generator") == GENERATOR else None


def _replace_dir(tmp: Path, out: Path, overwrite: bool) -> None:
    if out.exists() and any(out.iterdir()):
        shutil.rmtree(out)  # only reached with overwrite on a folder that _existing() identified
    elif out.exists():
        out.rmdir()
    out.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, out)


def _render_all(spec: Preset, root: Path, params: dict) -> dict:
    """Render every view into ``root`` and write the GT exports; returns the scene meta."""
    seed, n, w, h = params["seed"], params["num_views"], params["width"], params["height"]
    textures = params.get("texture_dir")
    materials = photo_materials(spec.materials) if textures else spec.materials
    world = WORLDS[spec.world or spec.layout](materials, seed)
    offset = np.asarray(params["offset"], dtype=np.float64)
    K, poses = intrinsics(w, h), LAYOUTS[spec.layout](n)
    if textures:
        attach_photo_textures(world, Path(textures), seed, footprint_mm(K, poses, world.bounds))
    scene, geom = world.raycasting_scene(), flatten(world)
    names = [f"{i:03d}.{params['image_format']}" for i in range(n)]
    depths, parts, views, weak = [], [], [], []
    for i, (name, E) in enumerate(zip(names, poses, strict=True)):
        r = render_view(world, scene, geom, spec, K, E, w, h, i, seed)
        _write_view(root, name, r)
        depths.append(r.depth)
        weak.append(float(r.weak.mean()))
        parts.append(_cloud_part(r))
        valid = r.depth[r.depth > 0]
        lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (None, None)
        views.append(View(name=name, width=w, height=h, K=K, cam_from_world=shift_pose(E, offset),
                          depth_min=lo, depth_max=hi, range_kind="gt"))
    meta = _write_gt(root, spec, params, K, poses, names, depths, parts)
    meta["foreground_share"] = round(float(np.mean([(d > 0).mean() for d in depths])), 4)
    meta["weak_share"] = round(float(np.mean(weak)), 4)
    if world.texture_log:
        meta["textures"] = world.texture_log
    Scene(views=views, meta=meta).to_json(root / "scene.json")
    return meta


def _write_view(root: Path, name: str, r: Rendered) -> None:
    stem = Path(name).stem
    for sub in ("images", "gt_depth", "masks", "weak_masks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    flags = [cv2.IMWRITE_JPEG_QUALITY, 95] if name.endswith(".jpg") else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    if not cv2.imwrite(str(root / "images" / name), r.image[..., ::-1], flags):
        raise PatchreconError(f"cannot write {root / 'images' / name}")
    write_pfm(root / "gt_depth" / f"{stem}.pfm", r.depth)
    cv2.imwrite(str(root / "masks" / f"{stem}.png"), np.where(r.depth > 0, 255, 0).astype(np.uint8))
    cv2.imwrite(str(root / "weak_masks" / f"{stem}.png"), np.where(r.weak, 255, 0).astype(np.uint8))


def footprint_mm(K: np.ndarray, poses: list[np.ndarray], bounds: np.ndarray) -> float:
    """Size (mm) of one pixel at the mean distance of the cameras from the centre of ``bounds`` (2, 3)."""
    centers = np.array([-E[:, :3].T @ E[:, 3] for E in poses])
    return float(np.linalg.norm(centers - bounds.mean(0), axis=1).mean() / K[0, 0])


def shift_pose(cam_from_world: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The pose of the same camera after the world moved by ``offset``: [R | t − R·offset]."""
    E = np.array(cam_from_world, dtype=np.float64)
    E[:, 3] -= E[:, :3] @ offset
    return E


def _cloud_part(r: Rendered) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hit points, normals (float32) and their rendered colours (uint8) of one view."""
    colors = r.image.reshape(-1, 3)[r.hits.index]
    return r.hits.points.astype(np.float32), r.hits.normals.astype(np.float32), colors


def _write_gt(root: Path, spec: Preset, params: dict, K: np.ndarray, poses: list[np.ndarray],
              names: list[str], depths: list[np.ndarray], parts: list[tuple]) -> dict:
    """gt_points.ply (visible in ≥ gt_min_views views) and the COLMAP text model; returns meta."""
    pts, nrm, col = (np.concatenate(a) for a in zip(*parts, strict=True))
    parts.clear()  # the per-view copies are no longer needed
    keep = dedupe(pts, params["gt_spacing"])
    pts, nrm, col = pts[keep].astype(np.float64), nrm[keep], col[keep]
    pts32 = pts.astype(np.float32)  # visibility in float32: half the memory traffic, ~1e-4 px error
    vis = np.stack([visible_in(pts32, K, E, d)[0] for E, d in zip(poses, depths, strict=True)], axis=1)
    del pts32
    seen = vis.sum(1) >= params["gt_min_views"]
    rng = np.random.default_rng([params["seed"], 300])
    cand = np.flatnonzero(seen)
    chosen = np.sort(rng.choice(cand, size=min(params["sparse_points"], len(cand)), replace=False))
    obs = sparse_observations(vis, [project(pts[chosen], K, E)[0] for E in poses], chosen)
    offset = np.asarray(params["offset"], dtype=np.float64)
    pts = pts + offset
    write_colmap_text(root / "gt_colmap", names, K, params["width"], params["height"],
                      [shift_pose(E, offset) for E in poses], pts[chosen], col[chosen], obs)
    if params["crop"] is not None:
        lo, hi = np.asarray(params["crop"], dtype=np.float64).reshape(2, 3)
        seen &= np.all((pts >= lo) & (pts <= hi), axis=1)
    write_ply(root / "gt_points.ply", pts[seen], nrm[seen], col[seen])
    bounds = [pts[seen].min(0).tolist(), pts[seen].max(0).tolist()] if seen.any() else None
    return {"generator": GENERATOR, "synthetic": params, "preset": params["preset"], "seed": params["seed"],
            "description": spec.description, "layout": spec.layout, "world": spec.world or spec.layout,
            "units": "mm", "bounds": bounds,
            "points": int(len(chosen)), "gt_points": int(seen.sum()),
            "background": "environment at infinity: depth 0, mask 0"}
