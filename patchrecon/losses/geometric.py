"""Robust cross-view geometric consistency with the best source (PatchMVSNet Eq. 8).

I_ref is rendered into the best source with the *best source's* depth (Î_ref→src), that rendering
is re-projected back into the reference with the *reference* depth (bilinear), and the result
Î_ref⇄src is compared with I_ref: |I_ref − Î_ref⇄src| averaged over the pixels valid in both warps.
When the two depth maps agree the round trip returns I_ref (up to two bilinear interpolations).
Both depths receive gradients.
"""

from __future__ import annotations

import torch

from ..models.warping import inverse_warp, relative_pose
from .common import masked_mean


def round_trip(ref_img: torch.Tensor, depth_ref: torch.Tensor, depth_best: torch.Tensor, K_ref: torch.Tensor,
               K_best: torch.Tensor, E_ref: torch.Tensor,
               E_best: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Î_ref⇄src and its validity.

    ref_img (B, C, H, W), depth_ref (B, H, W) with K_ref (B, 3, 3) at (H, W); depth_best (B, Hb, Wb)
    with K_best at (Hb, Wb); E_ref, E_best (B, 4, 4) cam_from_world.
    Returns back (B, C, H, W) and valid (B, 1, H, W).
    """
    img_valid = torch.cat([ref_img, torch.ones_like(ref_img[:, :1])], dim=1)
    # The appended ones channel becomes the validity of the first warp (inverse_warp zeroes invalid pixels).
    in_best, _ = inverse_warp(img_valid, depth_best, K_best, K_ref, relative_pose(E_best, E_ref))
    back, valid2 = inverse_warp(in_best, depth_ref, K_ref, K_best, relative_pose(E_ref, E_best))
    valid = valid2 * (back[:, -1:] > 0.99).to(valid2.dtype)
    return back[:, :-1], valid


def geometric_loss(ref_img, depth_ref, depth_best, K_ref, K_best, E_ref, E_best) -> torch.Tensor:
    """Scalar masked |I_ref − Î_ref⇄src| (shapes as ``round_trip``)."""
    back, valid = round_trip(ref_img, depth_ref, depth_best, K_ref, K_best, E_ref, E_best)
    return masked_mean((ref_img - back).abs().mean(dim=1, keepdim=True), valid)
