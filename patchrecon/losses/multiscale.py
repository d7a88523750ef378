"""Multi-scale patch merging of neighbouring cascade stages (PatchMVSNet, "multi-scale patch merging").

At stage k the descriptor of a reference pixel is its m×m patch at stage k's resolution merged with
the m×m patch of the *previous (coarser) stage's* images, brought to stage k's pixels by bilinear
interpolation: the same m covers twice the area at the coarser scale (more context), and only two
neighbouring stages are merged so that the shared-depth assumption of a patch still roughly holds.

Choice (the paper is silent): the coarse part consists of the coarser stage's *image* patches, warped
with stage k's own depth — the source patch image is sampled bilinearly at the reprojected points
(K_src at the coarse size) and the reference patch image is bilinearly up-sampled. So the merged
term carries no gradient into the coarser stage's graph, and nothing needs detaching; the
alternative, re-using the coarser stage's rendering (made with the coarser depth), would have to be
detached and would then only add a constant to stage k's loss.
"""

from __future__ import annotations

import torch

from .common import erode, resize, unfold_patches, warp_sources
from .photometric import Rendered


def render_coarse(ref_coarse: torch.Tensor, src_coarse: torch.Tensor, depth: torch.Tensor,
                  K_ref: torch.Tensor, K_src_coarse: torch.Tensor, E_ref: torch.Tensor, E_src: torch.Tensor,
                  m: int) -> Rendered:
    """Coarser-stage patches rendered at the current stage's pixels with the current depth.

    ref_coarse (B, 3, hc, wc), src_coarse (B, N, 3, hc', wc') with K_src_coarse (B, N, 3, 3) at that
    size; depth (B, H, W) with K_ref (B, 3, 3) at (H, W). Returns a Rendered at (H, W).
    """
    B, N = src_coarse.shape[:2]
    H, W = depth.shape[-2:]
    src = unfold_patches(src_coarse.flatten(0, 1), m).reshape(B, N, -1, *src_coarse.shape[-2:])
    warped, valid = warp_sources(src, depth, K_ref, K_src_coarse, E_ref, E_src)
    ratio = max(1, round(H / ref_coarse.shape[-2]))
    footprint = 2 * (m // 2) * ratio + 1  # the coarse m×m window measured in current-stage pixels
    valid = erode(valid.flatten(0, 1), footprint).reshape(valid.shape)
    ref = resize(unfold_patches(ref_coarse, m), (H, W))
    return Rendered(ref, warped, valid)


def merge(fine: Rendered, coarse: Rendered) -> Rendered:
    """Concatenate the patch channels of two renderings of the same pixels; valid where both are."""
    return Rendered(torch.cat([fine.ref, coarse.ref], dim=1), torch.cat([fine.warped, coarse.warped], dim=2),
                    fine.valid * coarse.valid)
