"""Pixel-wise and patch-wise photometric consistency (PatchMVSNet Eq. 4 and 7).

The patch loss unfolds every image into m×m patches (3·m² channels), warps the whole source patch
image with the reference depth of the patch centre (the fronto-parallel patch assumption of the
paper) and compares it with the reference patch image. The validity mask (in front of and inside
the source) is eroded by the same m×m window, so a patch counts only when all of its pixels do.

Sources are combined per pixel: the mean over the valid sources, or (``best_k`` > 0) the mean of
the k lowest-cost valid sources *at each pixel* — not a per-view choice from scalar losses, which
degenerates into always picking the same view.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .common import erode, masked_mean, unfold_patches, warp_sources


@dataclass
class Rendered:
    """A reference (patch) image and the sources rendered into the reference."""

    ref: torch.Tensor
    """(B, C, H, W) the reference loss image (C = 3·m² for patches)."""
    warped: torch.Tensor
    """(B, N, C, H, W) each source rendered into the reference with the reference depth."""
    valid: torch.Tensor
    """(B, N, 1, H, W) float: 1 where the pixel (its whole patch) lands in front of and inside the source."""


def render(ref_img: torch.Tensor, src_imgs: torch.Tensor, depth: torch.Tensor, K_ref: torch.Tensor,
           K_src: torch.Tensor, E_ref: torch.Tensor, E_src: torch.Tensor, m: int = 1) -> Rendered:
    """Render the sources into the reference, pixels (m = 1) or m×m patches.

    ref_img (B, 3, H, W), src_imgs (B, N, 3, Hs, Ws), depth (B, H, W), K_ref (B, 3, 3) at (H, W),
    K_src (B, N, 3, 3) at (Hs, Ws), E_ref (B, 4, 4), E_src (B, N, 4, 4) cam_from_world.
    """
    if m < 1 or m % 2 == 0:
        raise ValueError(f"patch size must be odd and positive, not {m}")
    B, N = src_imgs.shape[:2]
    src = unfold_patches(src_imgs.flatten(0, 1), m).reshape(B, N, -1, *src_imgs.shape[-2:])
    return render_unfolded(unfold_patches(ref_img, m), src, depth, K_ref, K_src, E_ref, E_src, m)


def render_unfolded(ref_patches: torch.Tensor, src_patches: torch.Tensor, depth: torch.Tensor,
                    K_ref: torch.Tensor, K_src: torch.Tensor, E_ref: torch.Tensor, E_src: torch.Tensor,
                    m: int) -> Rendered:
    """``render`` for patch images already unfolded: ref (B, C, H, W), src (B, N, C, Hs, Ws)."""
    warped, valid = warp_sources(src_patches, depth, K_ref, K_src, E_ref, E_src)
    valid = erode(valid.flatten(0, 1), m).reshape(valid.shape)
    return Rendered(ref_patches, warped, valid)


def source_costs(r: Rendered) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel cost of each source: mean |ref − warped| over the channels.

    Returns cost (B, N, H, W) and valid (B, N, H, W).
    """
    cost = (r.ref[:, None] - r.warped).abs().mean(dim=2)
    return cost, r.valid[:, :, 0]


def combine_sources(cost: torch.Tensor, valid: torch.Tensor,
                    best_k: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel combination of the source costs ``(B, N, H, W)``.

    best_k = 0: mean over the valid sources; best_k = k: mean of the k lowest valid costs per pixel.
    Returns cost (B, H, W) and weight (B, H, W) (1 where at least one source was valid).
    """
    if best_k <= 0 or best_k >= cost.shape[1]:
        count = valid.sum(dim=1)
        return (cost * valid).sum(dim=1) / count.clamp_min(1.0), (count > 0).to(cost.dtype)
    big = cost.detach().max() + 1.0
    _, idx = torch.topk(cost + (1.0 - valid) * big, best_k, dim=1, largest=False)
    sel_cost, sel_valid = cost.gather(1, idx), valid.gather(1, idx)
    count = sel_valid.sum(dim=1)
    return (sel_cost * sel_valid).sum(dim=1) / count.clamp_min(1.0), (count > 0).to(cost.dtype)


def cost_map(r: Rendered, best_k: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Photometric cost per reference pixel ``(B, H, W)`` and its weight ``(B, H, W)``."""
    cost, valid = source_costs(r)
    return combine_sources(cost, valid, best_k)


def rendered_loss(r: Rendered, best_k: int = 0) -> torch.Tensor:
    """Scalar photometric loss of a rendering: masked mean of the per-pixel cost."""
    if best_k <= 0:
        cost, valid = source_costs(r)
        return masked_mean(cost, valid)
    cost, weight = cost_map(r, best_k)
    return masked_mean(cost, weight)


def pixel_loss(ref_img, src_imgs, depth, K_ref, K_src, E_ref, E_src, best_k: int = 0) -> torch.Tensor:
    """Pixel-wise photometric loss (1/N) Σ_i |I_ref − Î_i| ⊙ M (shapes as ``render``)."""
    return rendered_loss(render(ref_img, src_imgs, depth, K_ref, K_src, E_ref, E_src, 1), best_k)


def patch_loss(ref_img, src_imgs, depth, K_ref, K_src, E_ref, E_src, m: int = 3,
               best_k: int = 0) -> torch.Tensor:
    """Patch-wise photometric loss with m×m patches (shapes as ``render``); m = 1 is ``pixel_loss``."""
    return rendered_loss(render(ref_img, src_imgs, depth, K_ref, K_src, E_ref, E_src, m), best_k)
