"""Helpers shared by the loss terms: image normalisation, resizing with intrinsics, patches, masks.

Pixel convention: OpenCV centres, so resizing by (sx, sy) maps u → (u + 0.5)·sx − 0.5, which is
what ``F.interpolate(..., align_corners=False)`` does and what ``models.warping.scale_intrinsics``
applies to intrinsics.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..models.warping import inverse_warp, relative_pose

IMAGE_NORMS = ("unit", "standardize")


def normalize_images(images: torch.Tensor, mode: str) -> torch.Tensor:
    """Loss images from [0, 1] images ``(..., C, H, W)``: 'unit' (unchanged) or 'standardize'.

    'standardize' is (x − mean) / std over each image's pixels and channels (the peer-code variant).
    """
    if mode == "unit":
        return images
    if mode != "standardize":
        raise ValueError(f"image_norm must be one of {IMAGE_NORMS}, not {mode!r}")
    mean = images.mean(dim=(-3, -2, -1), keepdim=True)
    std = images.std(dim=(-3, -2, -1), keepdim=True)
    return (images - mean) / (std + 1e-3)


def resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of ``(..., C, H, W)`` to ``size`` (antialiased when shrinking)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    lead = x.shape[:-3]
    flat = x.reshape(-1, *x.shape[-3:])
    shrink = size[0] < x.shape[-2] or size[1] < x.shape[-1]
    out = F.interpolate(flat, size=size, mode="bilinear", align_corners=False, antialias=shrink)
    return out.reshape(*lead, *out.shape[-3:])


def resize_depth(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of a depth map ``(B, H, W)`` → ``(B, h, w)`` (differentiable)."""
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth
    return F.interpolate(depth[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]


def unfold_patches(x: torch.Tensor, m: int) -> torch.Tensor:
    """m×m patch image: ``(B, C, H, W)`` → ``(B, C·m², H, W)`` (replicate padding at the border).

    Channel ``c·m² + i·m + j`` holds pixel (row + i − m//2, col + j − m//2) of channel c.
    """
    B, C, H, W = x.shape
    r = m // 2
    padded = F.pad(x, (r, r, r, r), mode="replicate")
    return F.unfold(padded, kernel_size=m).reshape(B, C * m * m, H, W)


def erode(mask: torch.Tensor, size: int) -> torch.Tensor:
    """Mask ``(B, 1, H, W)`` (1 valid) eroded by a size×size window; outside the image is invalid.

    Equal to unfolding the mask like the images (zero padding) and taking the minimum.
    """
    r = size // 2
    invalid = F.pad(1.0 - mask, (r, r, r, r), value=1.0)
    return 1.0 - F.max_pool2d(invalid, kernel_size=size, stride=1)


def warp_sources(src: torch.Tensor, depth: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor,
                 E_ref: torch.Tensor, E_src: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Render every source into the reference with the reference depth.

    src (B, N, C, Hs, Ws), depth (B, H, W), K_ref (B, 3, 3) at depth's size, K_src (B, N, 3, 3) at
    src's size, E_ref (B, 4, 4), E_src (B, N, 4, 4) cam_from_world.
    Returns warped (B, N, C, H, W) and valid (B, N, 1, H, W) float.
    """
    B, N = src.shape[:2]
    rep = lambda t: t[:, None].expand(B, N, *t.shape[1:]).reshape(B * N, *t.shape[1:])  # noqa: E731
    src_from_ref = relative_pose(rep(E_ref), E_src.reshape(B * N, 4, 4))
    warped, valid = inverse_warp(src.reshape(B * N, *src.shape[2:]), rep(depth), rep(K_ref),
                                 K_src.reshape(B * N, 3, 3), src_from_ref)
    return warped.reshape(B, N, *warped.shape[1:]), valid.reshape(B, N, *valid.shape[1:])


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over the pixels where ``mask`` (broadcastable, 0/1) is set; 0 if none is."""
    mask = mask.expand_as(x)
    return (x * mask).sum() / mask.sum().clamp_min(1.0)
