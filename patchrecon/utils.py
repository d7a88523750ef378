"""Small shared helpers: peak memory, timing, seeding, listing photos, per-view threads."""

from __future__ import annotations

import ctypes
import os
import random
import resource
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"}


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB (ru_maxrss is KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == "darwin" else rss / 1024


def release_free_memory() -> bool:
    """Hand the free pages the allocator keeps back to the system, where it keeps them: tcmalloc
    (preloaded by ``patchrecon.launch``) holds every freed block for the next ones, so a pass whose
    blocks have other sizes (the planes pass after the network's sweeps) would add its own on top
    (Sceaux's depth stage: 6.8 GB of network sweeps, then 8.3 GB in the planes pass). Called between
    passes; returns False where the allocator has no such call (glibc returns its large blocks itself)."""
    try:
        release = ctypes.CDLL(None).MallocExtension_ReleaseFreeMemory
    except (AttributeError, OSError):
        return False
    release()
    return True


def brightest(rgb: np.ndarray) -> np.ndarray:
    """(..., C) colours → (...) their brightest channel: ``rgb.max(axis=-1)``, the same values, as two
    element-wise maxima for three channels (a reduction over a 3-long axis does not vectorise:
    2000×1504×3 uint8 75 → 7 ms, float32 121 → 16 ms).

    Example:
        >>> brightest(np.array([[1, 5, 2], [9, 0, 3]], np.uint8)).tolist()
        [5, 9]
    """
    if rgb.shape[-1] != 3:
        return rgb.max(axis=-1)
    return np.maximum(np.maximum(rgb[..., 0], rgb[..., 1]), rgb[..., 2])


@contextmanager
def timed() -> Iterator[dict]:
    """Context manager filling ``{"seconds": wall time, "peak_rss_mb": peak RSS}`` on exit."""
    info: dict = {}
    t0 = time.perf_counter()
    try:
        yield info
    finally:
        info["seconds"] = round(time.perf_counter() - t0, 3)
        info["peak_rss_mb"] = round(peak_rss_mb(), 1)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and (if imported) torch."""
    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:
        import torch

        torch.manual_seed(seed)


def list_images(folder: Path) -> list[Path]:
    """Image files directly inside ``folder`` (by extension), sorted by name; other files ignored."""
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)


def per_view(fn: Callable, views: list[int], threads: int | None = None) -> Iterator:
    """``fn(i)`` for each of ``views``, yielded in their order, worked on ``threads`` threads (default:
    one per core; at most ``threads`` + 1 views in flight, so memory stays bounded). For per-view
    numpy / OpenCV work whose result depends only on what it reads: their loops release the GIL,
    and the results are those of the plain loop. An exception in ``fn`` is raised at its view.

    Example:
        >>> list(per_view(lambda i: i * i, [3, 1, 2], threads=2))
        [9, 1, 4]
    """
    threads = threads or min(len(views), os.cpu_count() or 1)
    if threads <= 1:
        yield from map(fn, views)
        return
    with ThreadPoolExecutor(threads) as pool:
        pending = deque()
        for i in views:
            pending.append(pool.submit(fn, i))
            if len(pending) > threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
