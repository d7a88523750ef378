"""The cross-view vote on blank regions' planes: step 2 of the planes pass (``depth.planes.vote``).

Step 1 (``planes.fill_view``) fits each blank region's plane in one view, from the confirmed pixels
on its edge band. There RANSAC can take a wrong plane (through a line of support where two surfaces
meet, or through the network's consistent guesses) or find none (too little or too narrow support):
on held-out seed 931 (weak, the start weights adapted), 7 of the 26 large blank regions of the 8
views had a plane 11–29 % off the truth and 2 had none, while the same floor and wall had planes
within 0.05–0.6 % in the other views. Every view sees the same surfaces, so:

1. every accepted plane of a blank region becomes a world plane (``world_plane``) and, in each view
   that has its view among its sources, a candidate for that view's blank regions;
2. a candidate is scored on a region by **agreement**: of ``SAMPLES`` of the region's pixels put on
   the candidate's plane and projected into the view's sources (the candidate's own view left out,
   which agrees by construction), the share of (pixel, source) pairs that land within
   ``fusion.max_depth_error`` of that source's step-1 depth (``agreement``). A wrong plane agrees with
   no other view (seed 931: 0.01–0.08), the true one with every view whose own plane is right
   (0.4–0.66);
3. a region takes the best candidate when it scores at least ``planes.vote_min`` and beats the
   region's own plane by ``planes.vote_margin`` (a region without a plane: ``vote_min`` alone), and is
   refilled from the network's depth with it as step 1 fills (``planes.fill_region``).

All regions are scored against the step-1 maps, then the chosen planes are applied (the order of
the views changes nothing).
"""

from __future__ import annotations

import numpy as np

from .config import FusionConfig, PlanesConfig
from .scene import Scene, View
from .utils import per_view

SAMPLES = 1500
"""Pixels of a region its candidates are scored on (all of them in a smaller region)."""


def world_plane(view: View, shape: tuple[int, int], abc: np.ndarray) -> np.ndarray | None:
    """A plane of ``planes.fit_plane`` (1/d = a·x + b·y + c at x = u / W, y = v / W in the view's map
    of ``shape`` (H, W)) as (m, e) (4,): the world points X with m·X = e.

    Example:
        >>> from patchrecon.scene import View
        >>> K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
        >>> a = View("a.png", 100, 80, K, np.c_[np.eye(3), [0, 0, 0]])
        >>> b = View("b.png", 100, 80, K, np.c_[np.eye(3), [-1.0, 0, 0]])
        >>> plane = world_plane(a, (80, 100), np.array([0.0, 0.0, 0.25]))  # z = 4 in view a
        >>> np.round(plane_in_view(b, (80, 100), plane), 6).tolist()  # z = 4 in b as well
        [0.0, 0.0, 0.25]
    """
    h, w = shape
    n = view.scaled_K(w, h).T @ np.array([abc[0] / w, abc[1] / w, abc[2]])  # n·X_cam = 1
    return np.r_[view.R.T @ n, 1.0 - n @ view.t]


def plane_in_view(view: View, shape: tuple[int, int], plane: np.ndarray) -> np.ndarray | None:
    """The world plane (m, e) (4,) as (a, b, c) in the view's map of ``shape`` (``world_plane``'s
    inverse); None when the plane passes (nearly) through the camera centre."""
    h, w = shape
    nk = view.R @ plane[:3]
    den = plane[3] + nk @ view.t
    if abs(den) < 1e-12 * max(np.linalg.norm(nk), 1e-300):
        return None
    coeff = np.linalg.inv(view.scaled_K(w, h)).T @ (nk / den)
    return np.array([coeff[0] * w, coeff[1] * w, coeff[2]])


def agreement(scene: Scene, depth_of, i: int, shape: tuple[int, int], idx: np.ndarray, abc: np.ndarray,
              sources: list[int], tol: float) -> float:
    """Share of (pixel, source) pairs where view ``i``'s pixels ``idx`` (flat, of a map of ``shape``)
    on the plane ``abc`` land within ``tol`` (relative) of the source's depth ``depth_of(j)`` (H_j, W_j);
    pairs that fall outside a source or behind it are not counted (0.0 when none is left)."""
    return float(agreements(scene, depth_of, i, shape, idx, np.asarray(abc)[None], sources, tol)[0])


def agreements(scene: Scene, depth_of, i: int, shape: tuple[int, int], idx: np.ndarray, abcs: np.ndarray,
               sources: list[int], tol: float, left_out: np.ndarray | None = None) -> np.ndarray:
    """``agreement`` of C planes ``abcs`` (C, 3) at once → (C,): each source is read and every
    candidate projected into it in one pass; ``left_out`` (C,) int: a view each candidate is not
    scored against (its own origin; −1: none)."""
    from .fusion.geometry import inside_image, project, relative_pose

    h, w = shape
    c = len(abcs)
    left_out = np.full(c, -1) if left_out is None else np.asarray(left_out)
    u, v = (idx % w).astype(np.float64), (idx // w).astype(np.float64)
    q = abcs[:, :1] * u / w + abcs[:, 1:2] * v / w + abcs[:, 2:3]  # (C, N) inverse depths
    ok = q > 0
    d = np.where(ok, 1.0 / np.where(ok, q, 1.0), 0.0)
    Ki = np.linalg.inv(scene.views[i].scaled_K(w, h))
    rays = Ki @ np.stack([u, v, np.ones_like(u)])  # (3, N)
    X = (rays[:, None, :] * d[None]).reshape(3, -1)  # (3, C·N) camera points of view i
    ok = ok.ravel()
    agree, total = np.zeros(c, np.int64), np.zeros(c, np.int64)
    for j in sources:
        Dj = depth_of(j)
        hj, wj = Dj.shape
        R, t = relative_pose(scene.views[j].cam_from_world, scene.views[i].cam_from_world)
        P = R @ X + t[:, None]
        uj, vj, _ = project(P, scene.views[j].scaled_K(wj, hj))  # NaN behind the source
        inside = ok & inside_image(uj, vj, hj, wj)
        z = P[2, inside]
        dj = Dj[np.rint(vj[inside]).astype(np.int64), np.rint(uj[inside]).astype(np.int64)]
        hits = np.zeros(inside.shape, bool)
        hits[inside] = np.abs(dj - z) < tol * z
        counted = left_out != j
        agree += np.where(counted, hits.reshape(c, -1).sum(1), 0)
        total += np.where(counted, inside.reshape(c, -1).sum(1), 0)
    return np.where(total > 0, agree / np.maximum(total, 1), 0.0)


def choose(scores: dict, own: float | None, conf: PlanesConfig):
    """The key of the best-scoring candidate in ``scores`` (key → agreement) when it scores at least
    ``vote_min`` and, with an own plane scoring ``own``, beats it by ``vote_margin``; else None.

    Example:
        >>> conf = PlanesConfig()
        >>> choose({"a": 0.5, "b": 0.45}, 0.05, conf), choose({"a": 0.5}, 0.47, conf)
        ('a', None)
    """
    if not scores:
        return None
    best = max(scores, key=scores.get)
    if scores[best] < conf.vote_min or (own is not None and scores[best] < own + conf.vote_margin):
        return None
    return best


def vote(fills, scene: Scene, plan: dict[int, list[int]], conf: PlanesConfig,
         fusion: FusionConfig) -> dict[int, dict[int, np.ndarray]]:
    """Step 2 (module docstring) over the step-1 fills ``fills`` (``planes.FillStore``; ``plan``: view →
    its sources) → view → {region: the plane (a, b, c) it takes instead}, nothing applied."""
    tol = conf.vote_tolerance or fusion.max_depth_error
    candidates = {}  # origin view → [world planes of its blank regions]
    for i in plan:
        f = fills.get(i)
        candidates[i] = [p for p in (world_plane(scene.views[i], f.depth.shape, abc)
                                     for r, abc in f.planes.items() if f.blank[r]) if p is not None]
    def view_choices(i: int) -> dict[int, np.ndarray]:
        f, chosen = fills.get(i), {}
        for r in np.unique(f.labels[f.labels > 0]):
            region = f.labels == r
            if not f.blank[r] or (conf.skip_top and region[0].any()):
                continue
            plane = region_choice(scene, fills, i, int(r), region, plan[i], candidates, conf, tol)
            if plane is not None:
                chosen[int(r)] = plane
        return chosen

    views = list(plan)
    return {i: c for i, c in zip(views, per_view(view_choices, views), strict=True) if c}


def region_choice(scene: Scene, fills, i: int, r: int, region: np.ndarray, sources: list[int],
                  candidates: dict[int, list[np.ndarray]], conf: PlanesConfig, tol: float
                  ) -> np.ndarray | None:
    """The plane (a, b, c) region ``r`` (``region`` (H, W) bool) of view ``i`` takes instead of its own
    (``choose``), among the world planes of its sources' blank regions (``candidates``: view → planes);
    None to keep its own."""
    own, shape = fills.get(i).planes.get(r), region.shape
    idx = np.flatnonzero(region.ravel())
    idx = np.sort(np.random.default_rng((i, r)).choice(idx, size=min(len(idx), SAMPLES), replace=False))
    own_score = None if own is None else agreement(scene, fills.depth, i, shape, idx, own, sources, tol)
    keys, planes = [], []
    for o in sources:
        for k, world in enumerate(candidates.get(o, [])):
            abc = plane_in_view(scene.views[i], shape, world)
            if abc is not None:
                keys.append((o, k))
                planes.append(abc)
    if not keys:
        return None
    scored = agreements(scene, fills.depth, i, shape, idx, np.array(planes), sources, tol,
                        np.array([o for o, _ in keys]))
    scores = dict(zip(keys, scored.tolist(), strict=True))
    planes = dict(zip(keys, planes, strict=True))
    best = choose(scores, own_score, conf)
    return None if best is None else planes[best]
