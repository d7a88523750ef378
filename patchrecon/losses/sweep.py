"""Plane-sweep diagnostics of the photometric costs, before any training.

``plane_views`` renders a textured plane analytically (numpy, exact depth): a reference camera at the
origin and sources on a ring around it looking at the plane centre; the texture is band-limited
procedural noise of standard deviation ``amplitude`` around grey 0.5, plus Gaussian noise ``noise``
per pixel and channel. ``sweep_accuracy`` evaluates the real loss code's per-pixel cost at each
hypothesis d_gt·(1 + s), s ∈ [−range, +range], and returns the share of pixels whose cheapest
hypothesis is within ``tol`` of the truth (chance ≈ 0.125 for 32 planes, ±15 %, 2 %).
``scene_views`` reads a ``patchrecon.synthetic`` scene instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .common import unfold_patches
from .photometric import cost_map, render_unfolded

SURFACES = {"fronto": 0.0, "slanted": 40.0}
"""Plane tilt about the camera y axis in degrees."""


@dataclass
class PlaneViews:
    images: np.ndarray
    """(V, 3, H, W) float32 in [0, 1]; view 0 is the reference."""
    K: np.ndarray
    """(V, 3, 3) OpenCV pixel centres."""
    E: np.ndarray
    """(V, 4, 4) cam_from_world."""
    depth: np.ndarray
    """(V, H, W) exact camera-z depth of every view."""

    def torch(self) -> dict:
        """Batched tensors: images (1, V, 3, H, W), K (1, V, 3, 3), cam_from_world (1, V, 4, 4),
        depth (1, V, H, W)."""
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()[None]  # noqa: E731
        return {"images": t(self.images), "K": t(self.K), "cam_from_world": t(self.E), "depth": t(self.depth)}


def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world (4, 4) of a camera at ``center`` looking at ``target`` (world −y up)."""
    from ..synthetic.cameras import look_at

    E = np.eye(4)
    E[:3] = look_at(center, target, up=np.array([0.0, -1.0, 0.0]))
    return E


def _texture_fn(amplitude: float, min_wavelength: float, max_wavelength: float, rng: np.random.Generator):
    """t(a, b): sum of 32 random plane waves, unit variance, scaled to ``amplitude``."""
    J = 32
    lam = np.exp(rng.uniform(np.log(min_wavelength), np.log(max_wavelength), J))
    ang, phase = rng.uniform(0, np.pi, J), rng.uniform(0, 2 * np.pi, J)
    k = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / lam)[:, None]

    def tex(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        arg = a[..., None] * k[:, 0] + b[..., None] * k[:, 1] + phase
        return amplitude * np.sqrt(2.0 / J) * np.cos(arg).sum(-1)

    return tex


def plane_views(surface: str = "fronto", amplitude: float = 0.05, noise: float = 0.01, num_sources: int = 4,
                width: int = 160, height: int = 120, focal: float = 200.0, distance: float = 5.0,
                baseline: float = 0.2, wavelengths_px: tuple[float, float] = (3.0, 12.0),
                seed: int = 0) -> PlaneViews:
    """Reference + ``num_sources`` views of one textured plane through (0, 0, distance).

    ``baseline`` is the sources' distance from the reference as a share of ``distance``;
    ``wavelengths_px`` the texture's wavelength range in reference pixels at the plane centre.
    """
    rng = np.random.default_rng(seed)
    tilt = np.deg2rad(SURFACES[surface])
    n = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    X0 = np.array([0.0, 0.0, distance])
    e1 = np.cross([0.0, 1.0, 0.0], n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    px = distance / focal
    tex = _texture_fn(amplitude, wavelengths_px[0] * px, wavelengths_px[1] * px, rng)
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    Es = [np.eye(4)]
    for i in range(num_sources):
        a = 2 * np.pi * i / max(num_sources, 1)
        Es.append(_look_at(baseline * distance * np.array([np.cos(a), np.sin(a), 0.0]), X0))
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # (H, W, 3) camera rays, z = 1
    images, depths = [], []
    for E in Es:
        R, C = E[:3, :3], -E[:3, :3].T @ E[:3, 3]
        dirs = rays @ R  # world directions (rows of R^T applied)
        s = (n @ X0 - n @ C) / (dirs @ n)
        X = C + s[..., None] * dirs
        img = 0.5 + tex((X - X0) @ e1, (X - X0) @ e2)
        img = np.repeat(img[None], 3, 0)
        if noise > 0:
            img = img + rng.normal(0.0, noise, img.shape)
        images.append(np.clip(img, 0.0, 1.0))
        depths.append(s)  # rays have camera z = 1, so the ray parameter is the depth
    return PlaneViews(np.stack(images).astype(np.float32), np.stack([K] * len(Es)), np.stack(Es),
                      np.stack(depths).astype(np.float32))


def sweep_costs(views: dict, m: int, offsets: torch.Tensor, best_k: int = 0,
                chunk: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    """Cost (D, H, W) and weight (D, H, W) of hypotheses d_gt·(1 + offsets) with the loss code.

    Same as ``photometric.render`` + ``cost_map`` per hypothesis; the patches are unfolded once.
    """
    K, E, gt = views["K"][0], views["cam_from_world"][0], views["depth"][0, 0]
    patches = unfold_patches(views["images"][0], m)
    costs, weights = [], []
    for part in offsets.split(chunk):
        rep = lambda t, D=len(part): t[None].expand(D, *t.shape)  # noqa: E731
        depth = gt[None] * (1.0 + part.view(-1, 1, 1))
        r = render_unfolded(rep(patches[0]), rep(patches[1:]), depth, rep(K[0]), rep(K[1:]), rep(E[0]),
                            rep(E[1:]), m)
        c, w = cost_map(r, best_k)
        costs.append(c)
        weights.append(w * (r.valid[:, :, 0].min(dim=1).values))
    return torch.cat(costs), torch.cat(weights)


@torch.no_grad()
def sweep_hits(views: dict, m: int, num_planes: int = 32, rel_range: float = 0.15, tol: float = 0.02,
               best_k: int = 0, margin: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
    """Per reference pixel: hit (H, W) bool — the cheapest hypothesis is within ``tol`` (relative) of
    the truth — and region (H, W) bool — ``margin`` px inside the image, a true depth, and valid in every
    source at every hypothesis (pixels where the costs of all hypotheses are comparable)."""
    offsets = torch.linspace(-rel_range, rel_range, num_planes)
    cost, weight = sweep_costs(views, m, offsets, best_k)
    region = (weight.min(dim=0).values > 0) & (views["depth"][0, 0] > 0)
    region[:margin], region[-margin:], region[:, :margin], region[:, -margin:] = False, False, False, False
    return offsets[cost.argmin(dim=0)].abs() <= tol, region


def sweep_accuracy(views: dict, m: int, **kwargs) -> float:
    """Share of the region pixels whose minimum-cost hypothesis is within ``tol`` (see ``sweep_hits``)."""
    hit, region = sweep_hits(views, m, **kwargs)
    return float(hit[region].float().mean())


def scene_views(root: Path, ref: int = 0, num_sources: int = 4) -> tuple[dict, torch.Tensor]:
    """A ``patchrecon.synthetic`` scene folder as sweep input: view ``ref`` and its ``num_sources``
    nearest cameras (by centre distance). Returns the batched tensors (as ``PlaneViews.torch``) and
    the reference's weak-texture mask (H, W) bool."""
    import cv2

    from ..io.pfm import read_pfm
    from ..scene import Scene

    root = Path(root)
    scene = Scene.from_json(root / "scene.json")
    centers = np.stack([v.center for v in scene.views])
    order = np.argsort(np.linalg.norm(centers - centers[ref], axis=1))[: num_sources + 1]
    imgs, depths = [], []
    for i in order:
        view = scene.views[i]
        bgr = cv2.imread(str(root / "images" / view.name), cv2.IMREAD_COLOR)
        imgs.append(bgr[..., ::-1].transpose(2, 0, 1) / 255.0)
        depths.append(read_pfm(root / "gt_depth" / f"{view.stem}.pfm"))
    E = np.stack([scene.views[i].extrinsic for i in order])
    K = np.stack([scene.views[i].K for i in order])
    weak = cv2.imread(str(root / "weak_masks" / f"{scene.views[ref].stem}.png"), cv2.IMREAD_GRAYSCALE) > 127
    views = PlaneViews(np.stack(imgs).astype(np.float32), K, E, np.stack(depths).astype(np.float32))
    return views.torch(), torch.from_numpy(weak)
