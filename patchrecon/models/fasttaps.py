"""The per-sample arithmetic of the plane sweep as ``torch.compile``d CPU kernels (optional).

Building the bilinear taps of a cost volume is ~25 element-wise passes in eager PyTorch; Inductor
fuses them into one loop, 3–4× faster on the CPU (measured at 1600×1200). Likewise the bilinear
sampling of the V − 1 sources and the variance of the V views (sum, sum of squares, mean, cast)
become one loop that reads each source's four taps and writes the variance, instead of an
``embedding_bag`` per source whose sampled volume is written and read back, then ~2V + 3 passes
(a 1600×1200 view, 5 views, fp32: 18.3–20.3 → 14.3–15.0 s). Used only where it pays:
large sweeps, no autograd, a working compiler. The first call compiles (seconds; Inductor caches
on disk), shapes are dynamic; any failure falls back to eager for good.

Training's table gradient (the splat of the sample gradients onto the source feature table,
``costvolume.splat_rows``) is an accumulating scatter that torch runs on one thread at ~4 ns an
element. Compiled with ``cpp.threads = 1`` Inductor writes it as one serial loop of vector
read-add-writes, no atomics: the same additions in the same order (bit-identical, tested), 4–5×
faster on the 2-core AVX2 EPYC (640×512 sweeps, C 8–32: 0.40–0.56 s → 0.11–0.16 s a source).
"""

from __future__ import annotations

import torch

from ..log import logger

MIN_SAMPLES = 1 << 21
"""Sweeps with fewer samples (D·H·W) stay eager (no compile for tests and small images)."""
SPLAT_MIN_ELEMENTS = 1 << 21
"""Table gradients of fewer elements (samples × channels) stay eager (tests, tiny crops). Compiling the
splat adds 3–5 s to a process's first step with Inductor's disk cache warm (13 s cold) and saves
~0.3 s a step already on 160×128 crops (2.0 → 1.7 s, 2 threads): it pays back after ~15 steps, and
an adaptation in `run` runs at least ``selfsup.min_steps`` = 40."""

_STATE: dict = {"enabled": False, "failed": False, "fn": None, "svar": None, "splat": None}
"""``enabled``: the sweeps' kernels, off until a stage decides (``depth.use_compiled_kernels``: the depth
stage, and the pseudo-label pass, the adaptation's loss and checks with the depth stage's choice);
building a model does not switch them. ``failed``: a compile failed in this process, so every kernel,
the training splat included, stays eager."""


def set_enabled(enabled: bool) -> None:
    """Switch the sweeps' compiled path on / off for this process (a stage's choice from
    ``ModelConfig.compile_taps`` and its maps' size)."""
    _STATE["enabled"] = bool(enabled) and not _STATE["failed"]


def taps_math(a: torch.Tensor, b: torch.Tensor, d: torch.Tensor, Hs: int, Ws: int, eps: float):
    """Eager reference of the fused kernel: a (B, 3, N), b (B, 3, 1) with proj(d) = a·d + b in the
    zero-bordered map's coordinates, d (B, D, N) → idx (B, D, N, 4) int64, wts (B, D, N, 4) float32."""
    p0 = a[:, 0:1] * d + b[:, 0:1]
    p1 = a[:, 1:2] * d + b[:, 1:2]
    z = a[:, 2:3] * d + b[:, 2:3]
    behind = z <= eps
    inv_z = 1.0 / torch.clamp(z, min=eps)
    u = torch.where(behind, 0.0, torch.clamp(p0 * inv_z, 0.0, Ws + 1.0))
    v = torch.where(behind, 0.0, torch.clamp(p1 * inv_z, 0.0, Hs + 1.0))
    u0, v0 = torch.floor(u), torch.floor(v)
    fu, fv = u - u0, v - v0
    row = Ws + 3
    base = (v0 * row + u0).long()
    idx = torch.stack([base, base + 1, base + row, base + row + 1], -1)
    wts = torch.stack([(1 - fv) * (1 - fu), (1 - fv) * fu, fv * (1 - fu), fv * fu], -1)
    return idx, wts


def fast_taps(a, b, d, Hs: int, Ws: int, eps: float):
    """The compiled kernel's result, or None where it does not apply (caller goes eager)."""
    if not _STATE["enabled"] or d.numel() < MIN_SAMPLES or d.device.type != "cpu" or d.requires_grad:
        return None
    return _compiled("fn", taps_math, "taps", a, b, d, Hs, Ws, eps)


def _compiled(key: str, fn, what: str, *args, options: dict | None = None):
    """``fn`` compiled once (cached under ``_STATE[key]``, Inductor ``options``) applied to ``args``; on
    any failure (no compiler, unsupported platform…) one warning, None, and eager for good."""
    try:
        if _STATE[key] is None:
            _STATE[key] = torch.compile(fn, dynamic=True, options=options)
        return _STATE[key](*args)
    except Exception as e:
        logger.warning(f"compiled cost-volume {what} unavailable, eager instead: {type(e).__name__}: {e}")
        _STATE["enabled"], _STATE["failed"] = False, True
        return None


def variance_math(ref: torch.Tensor, xs: list[torch.Tensor], out_dtype: torch.dtype) -> torch.Tensor:
    """Eager reference of the fused variance: ref (B, 1, h, W, C), xs V−1 × (B, D, h, W, C) float32
    → E[x²] − E[x]² over the V views, (B, D, h, W, C) in ``out_dtype``."""
    total = ref + xs[0]
    sq = ref * ref + xs[0] * xs[0]
    for x in xs[1:]:
        total = total + x
        sq = sq + x * x
    n = len(xs) + 1
    mean = total / n
    return (sq / n - mean * mean).to(out_dtype)


def variance_applies(elements: int, device: torch.device) -> bool:
    """Whether ``fast_sampled_variance`` will run for a band of ``elements`` (B·D·h·W·C) on ``device``."""
    return _STATE["enabled"] and elements >= MIN_SAMPLES and device.type == "cpu"


def sampled_variance_math(ref: torch.Tensor, tables: list[torch.Tensor], idxs: list[torch.Tensor],
                          wtss: list[torch.Tensor], depths: int, out_dtype: torch.dtype) -> torch.Tensor:
    """Eager reference of the fused sampling + variance: ref (B, 1, h, W, C), per source its table
    (rows, C), taps idx (N, 4) int64 and wts (N, 4), N = B·depths·h·W → ``variance_math`` of the
    bilinear samples Σ_k wts[:, k]·table[idx[:, k]], which are never stored."""
    B, _, h, W, C = ref.shape
    xs = []
    for table, idx, wts in zip(tables, idxs, wtss, strict=True):
        x = table[idx[:, 0]] * wts[:, 0:1]
        for k in range(1, 4):
            x = x + table[idx[:, k]] * wts[:, k : k + 1]
        xs.append(x.view(B, depths, h, W, C))
    return variance_math(ref, xs, out_dtype)


def fast_sampled_variance(ref: torch.Tensor, tables: list[torch.Tensor], taps: list, depths: int,
                          out_dtype: torch.dtype) -> torch.Tensor | None:
    """The compiled ``sampled_variance_math`` (inference), or None where it does not apply. One loop
    reads the four taps of every source and writes the variance: the V − 1 sampled volumes are
    neither written nor read back (640×480, 4 sources: stage 3, C 8, 0.166 → 0.076 s; stage 2,
    C 16, 0.168 → 0.128 s; stage 1, C 32, even)."""
    elements = taps[0][0].shape[0] * ref.shape[-1]
    if not variance_applies(elements, ref.device) or torch.is_grad_enabled() and ref.requires_grad:
        return None
    return _compiled("svar", sampled_variance_math, "sampled variance", ref, list(tables),
                     [i for i, _ in taps], [w.to(tables[0].dtype) for _, w in taps], depths, out_dtype)


def splat_math(g: torch.Tensor, idx: torch.Tensor, wts: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """Eager reference of the compiled splat: out (rows, C) float32 += Σ_k wts[:, k]·g at rows idx[:, k],
    tap after tap (g (N, C) float32, idx (N, 4) int64, wts (N, 4) float32); returns out."""
    for k in range(4):
        out.index_put_((idx[:, k],), g * wts[:, k : k + 1], accumulate=True)
    return out


def fast_splat(g: torch.Tensor, idx: torch.Tensor, wts: torch.Tensor, rows: int) -> torch.Tensor | None:
    """The compiled ``splat_math`` into a fresh (rows, C) float32 table, or None where it does not
    apply (a compile failed, small, not the CPU, autograd recording: the caller goes eager). Independent of
    ``set_enabled``, which the depth stage sets for its sweeps (a pseudo-label pass between trainings)."""
    small = g.numel() < SPLAT_MIN_ELEMENTS
    if _STATE["failed"] or small or g.device.type != "cpu" or torch.is_grad_enabled():
        return None
    out = torch.zeros(rows, g.shape[1], dtype=torch.float32, device=g.device)
    serial = {"cpp.threads": 1}  # no OpenMP loop, hence no atomics: a plain read-add-write per vector
    return _compiled("splat", splat_math, "splat", g.float(), idx, wts.float(), out, options=serial)
