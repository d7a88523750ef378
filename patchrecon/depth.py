"""`patchrecon depth WORKSPACE`: depth and confidence for every view, one view at a time.

Each reference is run with its N1 − 1 best sources (``DepthConfig.num_views`` = N1, the reference
included; fewer when a view has fewer usable sources), at the workspace image size or the longest side
``max_image_size``. Images are padded bottom / right to a multiple of 32 (K unchanged) and the outputs
cropped back. Per view it writes (all atomically, the view is done when all five exist)::

    depth/<stem>.depth.pfm   float32, 0 = invalid        depth/<stem>.conf.pfm   float32 in [0, 1]
    depth/<stem>.depth.png   preview: 2–98th percentile, TURBO colours, invalid black
    stereo/depth_maps/<image name>.geometric.bin, stereo/normal_maps/<image name>.geometric.bin  (COLMAP)

Views without a depth range use the scene's (warning); views without a usable source are skipped
(warning); a rerun skips finished views unless ``overwrite``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from . import planes
from .config import DepthConfig, ExecutorConfig, FusionConfig, ModelConfig
from .data import read_image, resize_scale
from .errors import PatchreconError
from .executor import Executor, open_executor
from .io.colmap_dense import dense_map_name, write_colmap_array
from .io.pfm import write_pfm
from .log import console, logger
from .models import fasttaps
from .models.mvsnet import FeatureCache
from .normals import normals_from_depth
from .runtime import autocast, bf16_supported, load_weights, setup_device
from .scene import Scene, View
from .utils import release_free_memory, timed
from .views.geometry import ground_depths
from .workspace import Workspace, atomic_path


class UnusableView(Exception):
    """A view that cannot get a depth map (no usable source); skipped with a warning."""


@dataclass
class ViewInputs:
    """Network inputs of one reference and its sources at the depth-map size."""

    images: torch.Tensor
    """(1, V, 3, Hp, Wp) in [0, 1], padded to a multiple of 32."""
    K: torch.Tensor
    """(1, V, 3, 3) at (h, w) (= at the padded size: padding is bottom / right)."""
    cam_from_world: torch.Tensor
    """(1, V, 4, 4)."""
    depth_range: tuple[float, float]
    size: tuple[int, int]
    """(h, w) of the depth map."""
    K_ref: np.ndarray
    """(3, 3) float64 intrinsics of the depth map."""
    pixel_range: tuple[np.ndarray, np.ndarray] | None = None
    """Per-pixel (near, far), each (h, w) float32 (``DepthConfig.ground_prior``), or None."""
    views: tuple[int, ...] = ()
    """The scene's index of each of the V views (the network's feature cache names them so)."""

    @property
    def bounds(self) -> tuple:
        """What a depth must lie in: (near, far) per pixel when set, else the view's range."""
        return self.pixel_range if self.pixel_range is not None else self.depth_range


def ground_range(view: View, size: tuple[int, int], K: np.ndarray, plane: list[float],
                 rng: tuple[float, float], margin: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-pixel (near, far) (h, w) of a view whose pixels see the ground ``plane`` (n, h0): where a
    ray meets it at depth g, near = min(lo, g·(1 − margin)) and far = min(hi, g·(1 + margin)); elsewhere
    the view's (lo, hi). None when no ray of the view meets the ground."""
    h, w = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    g = ground_depths(K, view.cam_from_world, np.asarray(plane, dtype=np.float64), u, v)
    hit = np.isfinite(g)
    if not hit.any():
        return None
    lo = np.where(hit, np.minimum(rng[0], g * (1.0 - margin)), rng[0]).astype(np.float32)
    hi = np.where(hit, np.minimum(rng[1], g * (1.0 + margin)), rng[1]).astype(np.float32)
    return lo, hi


def output_paths(ws: Workspace, view: View) -> dict[str, Path]:
    """Every file the depth stage writes for ``view``."""
    name = dense_map_name(view.name)
    return {"depth": ws.depth_path(view.stem), "conf": ws.conf_path(view.stem),
            "preview": ws.preview_path(view.stem), "colmap_depth": ws.depth_maps / name,
            "colmap_normal": ws.normal_maps / name}


def depth_size(view: View, max_image_size: int) -> tuple[int, int]:
    """(h, w) of the depth map of ``view``.

    Example:
        >>> depth_size(View("a", 1600, 1200, np.eye(3), np.zeros((3, 4))), 640)
        (480, 640)
    """
    s = resize_scale(view.width, view.height, max_image_size)
    return max(1, round(view.height * s)), max(1, round(view.width * s))


def scene_range(scene: Scene) -> tuple[float, float] | None:
    """(min of the views' depth_min, max of their depth_max), or None when no view has a range."""
    ranges = [(v.depth_min, v.depth_max) for v in scene.views if _valid(v.depth_min, v.depth_max)]
    return (min(r[0] for r in ranges), max(r[1] for r in ranges)) if ranges else None


def fill_sources(scene: Scene, num: int) -> None:
    """Views without any source (e.g. a synthetic scene.json) get geometric ones (one warning)."""
    from .data import geometric_sources

    empty = [i for i, v in enumerate(scene.views) if not v.sources]
    if not empty or len(scene) < 2:
        return
    logger.warning(f"{len(empty)} views have no sources in scene.json: choosing them geometrically "
                   "(run `patchrecon views` for co-visibility sources)")
    geo = geometric_sources(scene.views, max(num, 1))
    for i in empty:
        scene.views[i].sources, scene.views[i].source_kind = geo[i], "geometric"


def _valid(lo, hi) -> bool:
    return lo is not None and hi is not None and bool(np.isfinite([lo, hi]).all()) and 0 < lo < hi


def _load(ws: Workspace, view: View, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    """(image (h, w, 3) resized to ``size``, K at ``size``), or None when the file is unreadable."""
    try:
        img = read_image(ws.images / view.name)
    except PatchreconError:
        return None
    h, w = size
    interp = cv2.INTER_AREA if w < img.shape[1] else cv2.INTER_LINEAR
    if img.shape[:2] != (h, w):
        img = cv2.resize(img, (w, h), interpolation=interp)
    return img, view.scaled_K(w, h)


def view_inputs(ws: Workspace, scene: Scene, i: int, conf: DepthConfig,
                fallback: tuple[float, float] | None) -> ViewInputs:
    """Inputs of reference ``i`` with up to N1 − 1 readable sources (UnusableView when none)."""
    from .models.modules import pad_to_multiple

    view = scene.views[i]
    size = depth_size(view, conf.max_image_size)
    ref = _load(ws, view, size)
    if ref is None:
        raise UnusableView(f"{view.name}: image unreadable")
    group, views = [(ref, view)], [i]
    for j in view.sources:
        if len(group) >= max(2, conf.num_views):
            break
        src = _load(ws, scene.views[j], size) if 0 <= j < len(scene.views) and j != i else None
        if src is not None:
            group.append((src, scene.views[j]))
            views.append(j)
    if len(group) < 2:
        raise UnusableView(f"{view.name}: no usable source view")
    rng = (view.depth_min, view.depth_max)
    if not _valid(*rng):
        if fallback is None:
            raise UnusableView(f"{view.name}: no depth range, and no view of the scene has one")
        logger.warning(f"{view.name}: no depth range of its own; using the scene's {fallback[0]:.4g}–"
                       f"{fallback[1]:.4g}")
        rng = fallback
    images = torch.from_numpy(np.stack([g[0][0] for g in group])).permute(0, 3, 1, 2)[None]
    images, _ = pad_to_multiple(images.contiguous(), 32)
    K = torch.from_numpy(np.stack([g[0][1] for g in group])).float()[None]
    E = torch.from_numpy(np.stack([g[1].extrinsic for g in group])).float()[None]
    rng = (float(rng[0]), float(rng[1]))
    plane = scene.meta.get("ground") if conf.ground_prior else None
    pixel = ground_range(view, size, group[0][0][1], plane, rng, conf.ground_margin) if plane else None
    return ViewInputs(images, K, E, rng, size, group[0][0][1], pixel, tuple(views))


@torch.inference_mode()
def predict(model: torch.nn.Module, inp: ViewInputs, device: torch.device, bf16: bool,
            confidence: str = "final") -> tuple[np.ndarray, np.ndarray]:
    """(depth (h, w), confidence (h, w)) float32 numpy; non-finite values become 0.

    ``confidence``: 'final' (the last stage's probability mass around its depth) or 'stages' (the
    product of every stage's, up-sampled; see DepthConfig.confidence)."""
    from .models.modules import pad_to_multiple

    if inp.pixel_range is None:
        lo, hi = (torch.tensor([x], device=device) for x in inp.depth_range)
    else:  # padded like the images (view_inputs), to the same (Hp, Wp)
        lo, hi = (pad_to_multiple(torch.from_numpy(r)[None], 32)[0].to(device) for r in inp.pixel_range)
    cached = getattr(model, "feature_cache", None) is not None and inp.views
    # a view's image is loaded at its reference's size (the views of a scene may differ by a few
    # pixels, and pad to the same shape): the size is part of its key
    keys = tuple((j, inp.size) for j in inp.views)
    with autocast(device, bf16):
        out = model(inp.images.to(device), inp.K.to(device), inp.cam_from_world.to(device), lo, hi,
                    **({"view_keys": keys} if cached else {}))
    h, w = inp.size
    depth = out["depth"][0, :h, :w].float().cpu().numpy()
    conf = stage_confidence(out, (h, w)) if confidence == "stages" else out["confidence"][0, :h, :w]
    conf = conf.float().cpu().numpy()
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    conf = np.clip(np.nan_to_num(conf, nan=0.0, posinf=0.0, neginf=0.0), 0, 1).astype(np.float32)
    return depth, conf


def stage_confidence(out: dict, size: tuple[int, int]) -> torch.Tensor:
    """(h, w) product of the stages' confidences (each (1, h_k, w_k), bilinearly up-sampled to size);
    the final confidence when the network has no stages."""
    stages = out.get("stages") or [{"confidence": out["confidence"]}]
    conf = torch.ones(size, dtype=torch.float32, device=out["confidence"].device)
    for st in stages:
        c = st["confidence"][:1].float()[:, None]
        conf = conf * F.interpolate(c, size=size, mode="bilinear", align_corners=False)[0, 0]
    return conf


def colorize(depth: np.ndarray) -> np.ndarray:
    """(h, w) depth → (h, w, 3) BGR uint8: TURBO over the 2–98th percentile of valid depths, 0 black."""
    valid = depth > 0
    out = np.zeros((*depth.shape, 3), np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(depth[valid], [2, 98])
    t = np.clip((depth - lo) / max(hi - lo, 1e-12), 0, 1)
    colour = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = colour[valid]
    return out


def write_view(paths: dict[str, Path], depth: np.ndarray, conf: np.ndarray, K: np.ndarray) -> None:
    """The five outputs of one view (COLMAP maps last: their presence marks the view done)."""
    write_pfm(paths["depth"], depth)
    write_pfm(paths["conf"], conf)
    with atomic_path(paths["preview"]) as tmp:
        if not cv2.imwrite(str(tmp), colorize(depth)):
            raise PatchreconError(f"cannot write {paths['preview']}")
    write_colmap_array(paths["colmap_depth"], depth)
    write_colmap_array(paths["colmap_normal"], normals_from_depth(depth, K))


@dataclass
class DepthJob:
    """What every view's task needs; sent to the workers once (``patchrecon.executor``)."""

    ws: Workspace
    scene: Scene
    conf: DepthConfig
    model: torch.nn.Module
    device: torch.device
    bf16: bool
    fallback: tuple[float, float] | None
    """The scene's depth range, for views without their own."""
    compiled: bool = False
    """The sweeps use the compiled sampling kernels (``use_compiled_kernels``); set in each worker."""


def depth_view(job: DepthJob, i: int) -> dict:
    """Depth of view ``i`` written into the workspace (atomically; the view is done when its five files
    exist) → {'dropped': out-of-range pixels}, or {'skipped': why} for an unusable view."""
    try:
        inp = view_inputs(job.ws, job.scene, i, job.conf, job.fallback)
    except UnusableView as e:
        return {"skipped": str(e)}
    fasttaps.set_enabled(job.compiled)
    depth, confidence = predict(job.model, inp, job.device, job.bf16, job.conf.confidence)
    dropped = drop_out_of_range(depth, confidence, inp.bounds, job.conf.keep_out_of_range)
    planes.forget_network_maps(job.ws, job.scene.views[i].stem)
    write_view(output_paths(job.ws, job.scene.views[i]), depth, confidence, inp.K_ref)
    return {"dropped": dropped}


def main(conf: DepthConfig, model_conf: ModelConfig, ws: Path, overwrite: bool = False,
         executor: ExecutorConfig | Executor | None = None, fusion: FusionConfig | None = None) -> Path:
    """Depth maps of every view of the workspace, then the planes pass (``patchrecon.planes``, with
    ``fusion``'s rule; default FusionConfig()); returns the ``depth/`` folder.

    ``executor``: where the views run (default local); views whose worker died are reported lost
    (PatchreconError after the others are written): a rerun computes only what is missing."""
    planes.check_textured_support(conf.planes.textured_support)  # before the maps, not after
    ws = Workspace(ws)
    scene = Scene.from_json(ws.scene_json)
    fill_sources(scene, conf.num_views - 1)
    paths = [output_paths(ws, v) for v in scene.views]
    todo = [i for i, p in enumerate(paths) if overwrite or not all(x.exists() for x in p.values())]
    if not todo:
        logger.info(f"depth maps of all {len(scene)} views exist (--overwrite to redo them)")
    else:
        with timed() as info, open_executor(executor) as ex:
            result = _run(conf, model_conf, ws, scene, todo, ex)
        ws.update_summary("depth", {**info, **result})
        if result["lost"]:
            raise PatchreconError(f"depth: {len(result['lost'])} of {len(todo)} views lost ("
                                  f"{result['lost_reason']}): {', '.join(result['lost'][:10])}; the others "
                                  "are written: rerun the same command to compute the rest")
    release_free_memory()  # the sweeps' freed blocks, before the planes pass allocates its own
    planes.main(conf.planes, ws, fusion, overwrite=overwrite, refine=conf.refine)
    return ws.depth


def _run(conf: DepthConfig, model_conf: ModelConfig, ws: Workspace, scene: Scene, todo: list[int],
         ex: Executor) -> dict:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    device = setup_device(conf.device)
    w = load_weights(conf.weights, model_conf, ws.checkpoints)
    bf16 = conf.bf16 and bf16_supported(device)
    sizes = [depth_size(scene.views[i], conf.max_image_size) for i in todo]
    compiled = use_compiled_kernels(model_conf, conf, sizes)
    model = w.model.to(device).eval()
    if hasattr(model, "feature_cache"):  # the backbones (models.mvsnet.MVSBase)
        model.feature_cache = FeatureCache(conf.feature_cache_mb) if conf.feature_cache_mb > 0 else None
    job = DepthJob(ws, scene, conf, model, device, bf16, scene_range(scene), compiled)
    skipped, lost, reason, dropped = [], [], "", 0
    logger.info(f"depth for {len(todo)} of {len(scene)} views, N1 = {conf.num_views}, weights {w.source}, "
                f"bf16 {'on' if bf16 else 'off'}, executor {ex.name}")
    columns = (TextColumn("[bold]depth"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.fields[name]}"))
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("depth", total=len(todo), name="")
        for out in ex.map(depth_view, todo, shared=job):
            name = scene.views[out.item].name
            bar.update(task, name=name, advance=1)
            if out.lost:
                logger.warning(f"{name}: lost ({out.lost})")
                lost.append(name)
                reason = reason or out.lost
            elif "skipped" in out.result:
                logger.warning(f"skipping {out.result['skipped']}")
                skipped.append(name)
            else:
                dropped += out.result["dropped"]
    return {"views": len(scene), "computed": len(todo) - len(skipped) - len(lost), "skipped": skipped,
            "lost": lost, "lost_reason": reason, "executor": ex.name, "weights": w.source,
            "num_views": conf.num_views, "out_of_range_pixels": dropped,
            "notes": [w.note] if w.note else []}


def use_compiled_kernels(model_conf: ModelConfig, conf: DepthConfig, sizes: list[tuple[int, int]]) -> bool:
    """Whether depth maps of ``sizes`` ((h, w) each) are swept with the compiled sampling kernels:
    ``model_conf.compile_taps`` and at least ``conf.compile_min_pixels`` in all (below, compiling costs
    more than it saves); the choice is applied in this process (``fasttaps.set_enabled``).

    Example:
        >>> use_compiled_kernels(ModelConfig(), DepthConfig(), [(360, 480)] * 12)
        False
    """
    on = bool(model_conf.compile_taps) and sum(h * w for h, w in sizes) >= conf.compile_min_pixels
    fasttaps.set_enabled(on)
    return on


def scene_uses_compiled_kernels(model_conf: ModelConfig, conf: DepthConfig, views: list) -> bool:
    """``use_compiled_kernels`` for the maps of every view of a scene at ``conf.max_image_size``: the
    choice the depth stage makes for the whole scene, which its other inference passes (pseudo-labels,
    the adaptation's loss and checks) take too, so none compiles what the stage would not."""
    return use_compiled_kernels(model_conf, conf, [depth_size(v, conf.max_image_size) for v in views])


def drop_out_of_range(depth: np.ndarray, conf: np.ndarray, rng: tuple,
                      keep: bool = False) -> int:
    """Zero (in place) depths (and their confidences) outside the view's range ``rng`` (near, far):
    floats, or (h, w) arrays per pixel (``ViewInputs.bounds``); returns how many. The depth stage's
    rule, also applied by the pseudo-label pass and the adaptation's validation."""
    tol = 1e-5 * rng[1]  # float32 soft-argmax rounding
    bad = (depth > 0) & ((depth < rng[0] - tol) | (depth > rng[1] + tol))
    if keep:
        return 0
    depth[bad] = 0
    conf[bad] = 0
    return int(bad.sum())
