"""Variance cost volumes built in place, band by band, with a memory-light custom backward.

Forward: per band of reference rows, sum and sum of squares over the views accumulate in float32
(no stack of all warped volumes); the variance E[x²] − E[x]² is written into the (channels-last)
result. Backward: the warped source samples are not stored — each source is re-sampled from its
feature table and ∂var/∂x_i = 2(x_i − mean)/N is splatted back onto the table, so a training
step keeps only the mean and the bilinear taps per band. The splat accumulates with
``index_put_(accumulate=True)``: the same additions in the same order as ``warping.splat_taps``'s
``index_add_`` (bit-identical, tested), which torch 2.13 runs as a sorting scatter_add, 10–25 %
slower at training sizes (C 8–16; about even at C 32).
"""

from __future__ import annotations

import math

import torch

from .fasttaps import fast_sampled_variance, fast_splat
from .warping import sample_taps, splat_taps

FAST_SPLAT = [True]
"""Table gradients with ``splat_rows`` (True) or the reference ``warping.splat_taps`` (benchmarks, tests)."""


def variance_volume(
    ref_feat: torch.Tensor, tables: list[torch.Tensor], taps, hyps: torch.Tensor, chunk_rows: int = 0,
    out_dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Variance over the views of the reference features and the plane-swept source features.

    Args:
        ref_feat: (B, C, H, W) reference features.
        tables: per source, its ``warping.feature_table`` (float32).
        taps: ``taps(i, hyps_rows, row0) -> (idx, wts)`` of source i for the reference rows
            [row0, row0 + h) (``warping.homography_taps``; the caller shifts K's principal point).
        hyps: (B, D, H, W) per-pixel hypotheses (not differentiated).
        chunk_rows: rows per band (0: all at once).
        out_dtype: dtype of the result (float32 accumulation regardless).
    Returns:
        (B, C, D, H, W) variance, a channels-last-3d view of a (B, D, H, W, C) buffer.
    """
    B, C, H, W = ref_feat.shape
    ref = ref_feat.float().permute(0, 2, 3, 1).contiguous()  # (B, H, W, C)
    rows = H if chunk_rows <= 0 else min(chunk_rows, H)
    out_dtype = out_dtype or torch.float32
    bands = []
    for r0 in range(0, H, rows):
        r1 = min(r0 + rows, H)
        band_taps = [taps(i, hyps[:, :, r0:r1], r0) for i in range(len(tables))]
        bands.append(_Variance.apply(ref[:, r0:r1], band_taps, out_dtype, *tables))
        del band_taps
    out = bands[0] if len(bands) == 1 else torch.cat(bands, dim=2)
    return out.permute(0, 4, 1, 2, 3)


class _Variance(torch.autograd.Function):
    """One band: ref (B, h, W, C) float32, taps per source, tables → (B, D, h, W, C) variance."""

    @staticmethod
    def forward(ctx, ref, taps, out_dtype, *tables):
        B, h, W, C = ref.shape
        D = taps[0][0].shape[0] // (B * h * W)
        shape = (B, D, h, W, C)
        r = ref.unsqueeze(1)
        if not any(ctx.needs_input_grad):  # inference: the compiled loop where it applies
            var = fast_sampled_variance(r, tables, taps, D, out_dtype)
            if var is not None:
                return var
        x = sample_taps(tables[0], *taps[0]).view(shape)
        total = x + r
        total_sq = torch.addcmul(r * r, x, x)
        del x
        for table, (idx, wts) in zip(tables[1:], taps[1:], strict=True):
            x = sample_taps(table, idx, wts).view(shape)
            total.add_(x)
            total_sq.addcmul_(x, x)
            del x
        n = 1 + len(tables)
        mean = total.div_(n)
        var = total_sq.div_(n).addcmul_(mean, mean, value=-1.0)  # ≈ −1e-7 where all views agree
        if any(ctx.needs_input_grad):
            ctx.save_for_backward(ref, mean, *tables)
            ctx.taps, ctx.n = taps, n
        return var.to(out_dtype)

    @staticmethod
    def backward(ctx, g):
        ref, mean, *tables = ctx.saved_tensors
        shape = mean.shape
        g2 = g.float().mul(2.0 / ctx.n)
        g_ref = (g2 * (ref.unsqueeze(1) - mean)).sum(1) if ctx.needs_input_grad[0] else None
        g_tables = []
        for k, (table, (idx, wts)) in enumerate(zip(tables, ctx.taps, strict=True)):
            if not ctx.needs_input_grad[3 + k]:
                g_tables.append(None)
                continue
            x = sample_taps(table, idx, wts).view(shape)
            g_x = x.sub_(mean).mul_(g2)
            splat = splat_rows if FAST_SPLAT[0] else splat_taps
            g_tables.append(splat(g_x.view(-1, shape[-1]), idx, wts, table.shape[0]))
        return (g_ref, None, None, *g_tables)


def splat_rows(g: torch.Tensor, idx: torch.Tensor, wts: torch.Tensor, rows: int) -> torch.Tensor:
    """``warping.splat_taps`` (the (rows, C) float32 table gradient of sample gradients g (N, C) at
    taps idx, wts (N, 4)), accumulated by ``index_put_``: bit-identical, faster on the CPU.

    torch's CPU ``index_put_(accumulate=True)`` runs one thread and pays per element, so an even C
    is accumulated as C/2 complex64 elements: a complex sum adds the real and the imaginary float32
    lanes apart, the same additions in the same order (bit-identical, tested), at half the elements
    (640×512 training sweeps: 1.4–2.1× faster, C 8–32). Large sweeps take the compiled serial loop
    of ``fasttaps.fast_splat`` instead (bit-identical too, 4–5× faster than the float32 elements)."""
    fast = fast_splat(g, idx, wts, rows)
    if fast is not None:
        return fast
    C = g.shape[1]
    out = torch.zeros(rows, C, dtype=torch.float32, device=g.device)
    g = g.float()
    buf = torch.empty(g.shape, dtype=torch.float32, device=g.device)  # one product buffer for the 4 taps
    paired = C % 2 == 0 and g.device.type == "cpu"  # the CPU kernel's cost is per element
    acc, vals = (out.view(torch.complex64), buf.view(torch.complex64)) if paired else (out, buf)
    for k in range(4):
        torch.mul(g, wts[:, k : k + 1], out=buf)
        acc.index_put_((idx[:, k],), vals, accumulate=True)
    return out


def rows_for_budget(C: int, D: int, W: int, budget_mb: float, sources: int = 0) -> int:
    """Rows per band so that one band's buffers fit ``budget_mb``: ~16·C + 96 bytes a sample, plus
    4·C per source where inference holds every source's samples for the fused variance."""
    per_row = D * W * (16 * C + 96 + 4 * C * sources) / 2**20
    return max(1, int(math.floor(budget_mb / max(per_row, 1e-9))))
