"""Differentiable warping between views: plane-sweep homographies, inverse warping, re-projection.

Conventions (see INTERFACES.md): OpenCV pixel centres — pixel (col u, row v) is centred at (u, v);
``grid_sample`` with ``align_corners=True`` so that x_norm = 2u/(W−1) − 1. Extrinsics are 4x4
world→camera matrices; ``src_from_ref`` maps reference-camera points into the source camera.
K is given at the resolution of the tensor it describes (K_ref at the reference depth / output size,
K_src at the size of the source tensor being sampled). Geometry always runs in float32, also under
bf16 autocast, because pixel coordinates of 1600-pixel images do not fit bf16's 8-bit mantissa.
Everything is differentiable with respect to depth (and the sampled tensors).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .fasttaps import fast_taps

EPS_Z = 1e-6
"""Points with camera z below this (in front-of-camera sense) are invalid."""


def relative_pose(E_ref: torch.Tensor, E_src: torch.Tensor) -> torch.Tensor:
    """src_from_ref = E_src · E_ref⁻¹ for world→camera extrinsics.

    Args:
        E_ref, E_src: (B, 4, 4) world→camera (rigid: [R|t] over [0 0 0 1]).
    Returns:
        (B, 4, 4) reference-camera → source-camera transform.

    Example:
        >>> E = torch.eye(4)[None].clone(); E[0, 0, 3] = 1.0
        >>> relative_pose(E, E)[0].allclose(torch.eye(4))
        True
    """
    dtype = _geom_dtype(E_ref, E_src)
    with torch.autocast(E_ref.device.type, enabled=False):  # autocast would run these products in bf16
        E_ref = E_ref.to(dtype)
        R, t = E_ref[:, :3, :3], E_ref[:, :3, 3:]
        inv = torch.zeros_like(E_ref)
        inv[:, :3, :3] = R.transpose(1, 2)
        inv[:, :3, 3:] = -R.transpose(1, 2) @ t
        inv[:, 3, 3] = 1.0
        return E_src.to(dtype) @ inv


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float | None = None) -> torch.Tensor:
    """Intrinsics of an image resized by (sx, sy), pixel-centre aware (same as ``scene.scale_K``).

    Args:
        K: (..., 3, 3).
    Returns:
        (..., 3, 3) with fx·sx, fy·sy, c' = (c + 0.5)·s − 0.5.

    Example:
        >>> scale_intrinsics(torch.tensor([[100., 0, 49.5], [0, 100, 49.5], [0, 0, 1]]), 0.5)[0, 2].item()
        24.5
    """
    sy = sx if sy is None else sy
    K = K.clone().to(_geom_dtype(K))
    K[..., 0, :] *= sx
    K[..., 1, :] *= sy
    K[..., 0, 2] += 0.5 * sx - 0.5
    K[..., 1, 2] += 0.5 * sy - 0.5
    return K


def pixel_grid(H: int, W: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(3, H·W) homogeneous pixel centres [u, v, 1], row-major (v outer, u inner).

    Example:
        >>> pixel_grid(2, 3)[:, 4].tolist()
        [1.0, 1.0, 1.0]
    """
    v, u = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device),
        torch.arange(W, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(H * W, dtype=dtype, device=device)])


def _geom_dtype(*xs: torch.Tensor) -> torch.dtype:
    """float64 if any input is float64 (tests, gradcheck), else float32."""
    return torch.float64 if any(x.dtype == torch.float64 for x in xs) else torch.float32


def _ref_rays_in_src(K_ref, K_src, src_from_ref, H, W, dtype=torch.float32):
    """a = K_src·R·K_ref⁻¹·[u, v, 1] (B, 3, H·W) and b = K_src·t (B, 3, 1): proj(d) = a·d + b."""
    K_ref, K_src, T = K_ref.to(dtype), K_src.to(dtype), src_from_ref.to(dtype)
    P = K_src @ T[:, :3, :3] @ torch.linalg.inv(K_ref)
    a = P @ pixel_grid(H, W, K_ref.device, dtype)
    b = K_src @ T[:, :3, 3:]
    return a, b


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points of a depth map: X = d·K⁻¹·[u, v, 1].

    Args:
        depth: (B, H, W); K: (B, 3, 3) at (H, W).
    Returns:
        (B, 3, H, W) points in the camera frame (same float dtype as ``depth``, at least float32).
    """
    B, H, W = depth.shape
    dtype = _geom_dtype(depth, K)
    with torch.autocast(depth.device.type, enabled=False):
        rays = torch.linalg.inv(K.to(dtype)) @ pixel_grid(H, W, depth.device, dtype)
        return (rays * depth.to(dtype).reshape(B, 1, H * W)).reshape(B, 3, H, W)


def _to_grid(uvz: torch.Tensor, Hs: int, Ws: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Projected homogeneous points (B, 3, ...) → (grid (B, ..., 2) normalised, uv pixels, z)."""
    z = uvz[:, 2]
    uv = uvz[:, :2] / z.clamp(min=EPS_Z).unsqueeze(1)
    scale = torch.tensor([2.0 / max(Ws - 1, 1), 2.0 / max(Hs - 1, 1)], device=uv.device, dtype=uv.dtype)
    shape = [1, 2] + [1] * (uv.dim() - 2)
    grid = uv * scale.view(shape) - 1.0
    # Points behind the camera go far outside so that zero padding samples 0 there.
    grid = torch.where((z > EPS_Z).unsqueeze(1), grid, torch.full_like(grid, -4.0))
    return grid.movedim(1, -1), uv.movedim(1, -1), z


def homography_warp(
    src_feat: torch.Tensor,
    K_ref: torch.Tensor,
    K_src: torch.Tensor,
    src_from_ref: torch.Tensor,
    depth_hyps: torch.Tensor,
    size: tuple[int, int] | None = None,
) -> torch.Tensor:
    """Sample source features on the reference frustum at each depth hypothesis (plane sweep).

    Args:
        src_feat: (B, C, Hs, Ws) source feature map (K_src at this size).
        K_ref: (B, 3, 3) at the output size (H, W); K_src: (B, 3, 3).
        src_from_ref: (B, 4, 4).
        depth_hyps: (B, D, H, W) per-pixel hypotheses, or (B, D) fronto-parallel planes (then the
            output size is ``size`` or, by default, the source's (Hs, Ws)).
    Returns:
        (B, C, D, H, W) warped features, 0 where the point is behind the source camera or outside
        its image; float32 (float64 for float64 input; bf16 features are sampled in float32).
    """
    B, C, Hs, Ws = src_feat.shape
    if depth_hyps.dim() == 2:
        H, W = size if size is not None else (Hs, Ws)
        D = depth_hyps.shape[1]
        d = depth_hyps.view(B, 1, D, 1)
    else:
        D, H, W = depth_hyps.shape[1:]
        d = depth_hyps.reshape(B, 1, D, H * W)
    dtype = _geom_dtype(depth_hyps, src_feat)
    with torch.autocast(src_feat.device.type, enabled=False):
        a, b = _ref_rays_in_src(K_ref, K_src, src_from_ref, H, W, dtype)
        d = d.to(dtype)
        proj = a.unsqueeze(2) * d + b.unsqueeze(-1)  # (B, 3, D, H·W)
        grid = _to_grid(proj, Hs, Ws)[0].reshape(B, D * H, W, 2)
        src, grid = _same_precision(src_feat, grid)
        out = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.view(B, C, D, H, W)


def _same_precision(src: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """float64 stays float64; anything else (bf16, fp16) is sampled in float32 (precise grid)."""
    if src.dtype == torch.float64 or grid.dtype == torch.float64:
        return src.double(), grid.double()
    return src.float(), grid.float()


def reproject(
    depth_ref: torch.Tensor, K_ref: torch.Tensor, K_src: torch.Tensor, src_from_ref: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project every reference pixel, lifted to its depth, into the source camera.

    Args:
        depth_ref: (B, H, W) reference depth (camera z); K_ref (B, 3, 3) at (H, W); K_src (B, 3, 3).
        src_from_ref: (B, 4, 4).
    Returns:
        uv_src (B, H, W, 2) source pixel coordinates (u = column, v = row; divided by max(z, eps)),
        z_src (B, H, W) the point's depth in the source camera.

    Example:
        >>> K = torch.tensor([[[100., 0, 15.5], [0, 100, 11.5], [0, 0, 1]]])
        >>> uv, z = reproject(torch.full((1, 24, 32), 2.0), K, K, torch.eye(4)[None])
        >>> [round(c, 4) for c in uv[0, 3, 5].tolist()], z[0, 3, 5].item()  # CPUs differ in the last bits
        ([5.0, 3.0], 2.0)
    """
    B, H, W = depth_ref.shape
    dtype = _geom_dtype(depth_ref)
    with torch.autocast(depth_ref.device.type, enabled=False):
        a, b = _ref_rays_in_src(K_ref, K_src, src_from_ref, H, W, dtype)
        proj = a * depth_ref.to(dtype).reshape(B, 1, H * W) + b  # (B, 3, H·W)
        z = proj[:, 2]
        uv = proj[:, :2] / z.clamp(min=EPS_Z).unsqueeze(1)
    return uv.movedim(1, -1).reshape(B, H, W, 2), z.reshape(B, H, W)


def uv_to_grid(uv: torch.Tensor, Hs: int, Ws: int) -> torch.Tensor:
    """Pixel coordinates (..., 2) → grid_sample coordinates for align_corners=True (x = 2u/(W−1) − 1)."""
    scale = torch.tensor([2.0 / max(Ws - 1, 1), 2.0 / max(Hs - 1, 1)], device=uv.device, dtype=uv.dtype)
    return uv * scale - 1.0


def valid_mask(uv: torch.Tensor, z: torch.Tensor, Hs: int, Ws: int) -> torch.Tensor:
    """(B, H, W) bool: in front of the source camera (z > eps) and inside [0, Ws−1]×[0, Hs−1]."""
    u, v = uv[..., 0], uv[..., 1]
    return (z > EPS_Z) & (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)


def inverse_warp(
    src: torch.Tensor,
    depth_ref: torch.Tensor,
    K_ref: torch.Tensor,
    K_src: torch.Tensor,
    src_from_ref: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render the source tensor in the reference view using the reference depth (backward warping).

    Args:
        src: (B, C, Hs, Ws) image / unfolded patch image / feature map; K_src at (Hs, Ws).
        depth_ref: (B, H, W); K_ref (B, 3, 3) at (H, W); src_from_ref (B, 4, 4).
    Returns:
        warped (B, C, H, W) (float32, float64 for float64 input; 0 where invalid) and valid (B, 1, H, W) float
        (1 where the point is in front of the source camera and inside its image).
    """
    Hs, Ws = src.shape[-2:]
    uv, z = reproject(depth_ref, K_ref, K_src, src_from_ref)
    valid = valid_mask(uv, z, Hs, Ws).unsqueeze(1)
    grid = uv_to_grid(uv, Hs, Ws)
    with torch.autocast(src.device.type, enabled=False):
        src, grid = _same_precision(src, grid)
        warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    warped = warped * valid.to(warped.dtype)
    return warped, valid.float()


def feature_table(feat: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """(B, C, Hs, Ws) feature map → ((B·(Hs+3)·(Ws+3)), C) row table for ``homography_warp_cl``.

    The map gets a zero border (1 pixel top / left, 2 bottom / right), so bilinear taps never need
    bounds masks: coordinates clamped onto the border sample exactly grid_sample's zero padding.
    """
    B, C, Hs, Ws = feat.shape
    padded = F.pad(feat.to(dtype or feat.dtype), (1, 2, 1, 2))
    return padded.permute(0, 2, 3, 1).reshape(B * (Hs + 3) * (Ws + 3), C).contiguous()


def homography_taps(
    src_size: tuple[int, int],
    K_ref: torch.Tensor,
    K_src: torch.Tensor,
    src_from_ref: torch.Tensor,
    depth_hyps: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear taps of the plane-sweep samples in a ``feature_table``: where and how much to read.

    Args:
        src_size: (Hs, Ws) of the source map (without the table's border); K_ref, K_src, src_from_ref,
            depth_hyps (B, D, H, W): as ``homography_warp``.
    Returns:
        idx (B·D·H·W, 4) int64 table rows and wts (B·D·H·W, 4) float32 bilinear weights.
    """
    Hs, Ws = src_size
    B, D, H, W = depth_hyps.shape
    with torch.autocast(depth_hyps.device.type, enabled=False):
        a, b = _ref_rays_in_src(K_ref, K_src, src_from_ref, H, W, torch.float32)
        # coordinates in the bordered map: u' = u + 1 = (p_0 + p_2) / p_2
        one = a.new_tensor([1.0, 1.0, 0.0]).view(1, 3, 1)
        a, b = a + a[:, 2:3] * one, b + b[:, 2:3] * one
        d = depth_hyps.float().reshape(B, D, H * W)
        fused = fast_taps(a, b, d, Hs, Ws, EPS_Z)
        if fused is None:
            idx, wts = _bilinear_taps(torch.addcmul(b.unsqueeze(-1), a.unsqueeze(2), d.unsqueeze(1)), Hs, Ws)
        else:
            idx, wts = fused
        if B > 1:
            per_image = (Hs + 3) * (Ws + 3)
            idx += (torch.arange(B, device=idx.device, dtype=idx.dtype) * per_image).view(B, 1, 1, 1)
    return idx.view(-1, 4), wts.view(-1, 4)


class _TapSample(torch.autograd.Function):
    """out[n] = Σ_k wts[n, k]·table[idx[n, k]]: embedding_bag forward; index_add backward (the dense
    embedding_bag backward sorts all indices, several times slower on the CPU)."""

    @staticmethod
    def forward(ctx, table, idx, wts):
        ctx.save_for_backward(table, idx, wts)
        return F.embedding_bag(idx, table, per_sample_weights=wts.to(table.dtype), mode="sum")

    @staticmethod
    def backward(ctx, g):
        table, idx, wts = ctx.saved_tensors
        g_table = g_wts = None
        if ctx.needs_input_grad[0]:
            g_table = splat_taps(g, idx, wts, table.shape[0])
        if ctx.needs_input_grad[2]:
            g_wts = torch.stack([(table[idx[:, k]] * g).sum(-1) for k in range(4)], dim=-1).to(wts.dtype)
        return g_table, None, g_wts


def splat_taps(g: torch.Tensor, idx: torch.Tensor, wts: torch.Tensor, rows: int) -> torch.Tensor:
    """Transpose of tap sampling: (rows, C) table gradient of the sample gradients g (N, C), float32."""
    out = torch.zeros(rows, g.shape[1], dtype=torch.float32, device=g.device)
    g = g.float()
    for k in range(4):
        out.index_add_(0, idx[:, k].contiguous(), g * wts[:, k : k + 1])
    return out


def sample_taps(table: torch.Tensor, idx: torch.Tensor, wts: torch.Tensor) -> torch.Tensor:
    """(N, C) samples of a ``feature_table`` at ``homography_taps``; differentiable (table, weights)."""
    return _TapSample.apply(table, idx, wts)


def homography_warp_cl(
    table: torch.Tensor,
    src_size: tuple[int, int],
    K_ref: torch.Tensor,
    K_src: torch.Tensor,
    src_from_ref: torch.Tensor,
    depth_hyps: torch.Tensor,
) -> torch.Tensor:
    """``homography_warp`` with a channels-last result, for building cost volumes fast on the CPU.

    Bilinear sampling with zero padding as a weighted sum of the 4 neighbouring table rows
    (``F.embedding_bag``, one fused gather per source): the result is already in the channels-last
    layout the 3D convolutions want. Equal to ``homography_warp`` up to the table's precision.

    Args:
        table: from ``feature_table`` (zero-bordered rows); src_size: (Hs, Ws) without the border.
        K_ref, K_src, src_from_ref, depth_hyps (B, D, H, W): as ``homography_warp``.
    Returns:
        (B, D, H, W, C) in the table's dtype; permute(0, 4, 1, 2, 3) gives the (B, C, D, H, W) view.
    """
    idx, wts = homography_taps(src_size, K_ref, K_src, src_from_ref, depth_hyps)
    with torch.autocast(table.device.type, enabled=False):
        out = sample_taps(table, idx, wts)
    return out.view(*depth_hyps.shape, -1)


def _bilinear_taps(proj: torch.Tensor, Hs: int, Ws: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Bordered-table row indices (int64) and weights (float32) of the 4 bilinear taps, (B, D, N, 4).

    proj (B, 3, D, N): homogeneous coordinates in the zero-bordered map. Points behind the camera
    and outside the map are moved onto the zero border, which gives grid_sample's zero padding.
    The four taps are written straight into their (…, 4) buffers (without autograd: ``out=``), 2–3×
    faster on the CPU than stacking them (demo's sweeps: 0.14 → 0.05 s per source at 32 × 192 × 240),
    the same numbers bit for bit.
    """
    z = proj[:, 2]
    behind = z <= EPS_Z
    inv_z = z.clamp(min=EPS_Z).reciprocal_()
    u = (proj[:, 0] * inv_z).clamp_(0.0, Ws + 1.0).masked_fill_(behind, 0.0)
    v = (proj[:, 1] * inv_z).clamp_(0.0, Hs + 1.0).masked_fill_(behind, 0.0)
    u0, v0 = u.floor(), v.floor()
    fu, fv = u.sub_(u0), v.sub_(v0)
    row = Ws + 3
    base = (v0.mul_(row).add_(u0)).long()
    if proj.requires_grad:
        idx = base.unsqueeze(-1) + torch.tensor([0, 1, row, row + 1], dtype=torch.int64, device=base.device)
        wy = torch.stack([1.0 - fv, fv], dim=-1)
        wx = torch.stack([1.0 - fu, fu], dim=-1)
        return idx, (wy.unsqueeze(-1) * wx.unsqueeze(-2)).flatten(-2)
    idx = torch.empty(*base.shape, 4, dtype=torch.int64, device=base.device)
    for k, offset in enumerate((0, 1, row, row + 1)):
        torch.add(base, offset, out=idx[..., k])
    wts = torch.empty(*base.shape, 4, dtype=fu.dtype, device=fu.device)
    gu, gv = 1.0 - fu, 1.0 - fv
    for k, (y, x) in enumerate(((gv, gu), (gv, fu), (fv, gu), (fv, fu))):
        torch.mul(y, x, out=wts[..., k])
    return idx, wts
