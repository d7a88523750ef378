"""Warping: identity, agreement with explicit back-project/project, round trips, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from patchrecon.models.warping import (
    backproject,
    feature_table,
    homography_warp,
    homography_warp_cl,
    inverse_warp,
    relative_pose,
    reproject,
    scale_intrinsics,
)


def _K(W, H, f=None, dtype=torch.float32):
    f = f or 0.9 * W
    return torch.tensor([[[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]], dtype=dtype)


def _rot(ax, ay, az):
    cx, sx, cy, sy, cz, sz = (math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay), math.cos(az),
                              math.sin(az))
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _E(R, t, dtype=torch.float32):
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, t
    return torch.tensor(E, dtype=dtype)[None]


def _pair(dtype=torch.float32):
    """A reference at the origin and a source 0.3 to the side, turned towards the scene."""
    E_ref = _E(_rot(0.02, -0.03, 0.01), [0.05, -0.02, 0.1], dtype)
    E_src = _E(_rot(0.05, -0.2, 0.03), [-0.3, 0.05, 0.15], dtype)
    return E_ref, E_src


def _texture(H, W, C=3, seed=0, dtype=torch.float32, cell=4):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, C, H // cell + 1, W // cell + 1, generator=g, dtype=dtype)
    return torch.nn.functional.interpolate(x, size=(H, W), mode="bicubic", align_corners=True)


def _bilinear_np(img, u, v):
    """Explicit bilinear sampling with zero padding, pixel centres at integers. img (C, H, W)."""
    C, H, W = img.shape
    out = np.zeros((C,) + u.shape)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    for du in (0, 1):
        for dv in (0, 1):
            uu, vv = u0 + du, v0 + dv
            w = (1 - np.abs(u - uu)) * (1 - np.abs(v - vv))
            ok = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
            out += np.where(ok, img[:, vv.clip(0, H - 1), uu.clip(0, W - 1)] * w, 0.0)
    return out


def test_identity_pose_returns_input():
    H, W = 20, 28
    src = _texture(H, W, C=5)
    K = _K(W, H)
    T = torch.eye(4)[None]
    hyps = torch.tensor([[0.5, 1.0, 7.0]])
    vol = homography_warp(src, K, K, T, hyps)
    assert vol.shape == (1, 5, 3, H, W)
    for d in range(3):
        assert torch.allclose(vol[:, :, d], src, atol=1e-5)
    warped, valid = inverse_warp(src, torch.full((1, H, W), 3.0), K, K, T)
    assert torch.allclose(warped, src, atol=1e-5)
    assert valid.shape == (1, 1, H, W) and valid.min().item() == 1.0


def test_relative_pose_maps_world_points():
    E_ref, E_src = _pair(torch.float64)
    T = relative_pose(E_ref, E_src)
    X = torch.tensor([0.3, -0.2, 4.0, 1.0], dtype=torch.float64)
    assert torch.allclose(T[0] @ (E_ref[0] @ X), E_src[0] @ X, atol=1e-12)


def test_homography_warp_equals_explicit_projection():
    H, W, Hs, Ws = 18, 24, 22, 30
    E_ref, E_src = _pair()
    T = relative_pose(E_ref, E_src)
    K_ref, K_src = _K(W, H), _K(Ws, Hs, f=25.0)
    src = _texture(Hs, Ws, C=2, seed=1)
    g = torch.Generator().manual_seed(2)
    hyps = 2.0 + 3.0 * torch.rand(1, 4, H, W, generator=g)
    vol = homography_warp(src, K_ref, K_src, T, hyps)
    # explicit: X_ref = d·K_ref⁻¹[u,v,1]; X_src = R X + t; [u',v'] = K_src X_src / z
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    rays = np.linalg.inv(K_ref[0].double().numpy()) @ np.stack([u.ravel(), v.ravel(), np.ones(H * W)])
    Tn = T[0].double().numpy()
    for d in range(4):
        X = rays * hyps[0, d].double().numpy().ravel()
        Xs = Tn[:3, :3] @ X + Tn[:3, 3:]
        p = K_src[0].double().numpy() @ Xs
        us, vs = (p[0] / p[2]).reshape(H, W), (p[1] / p[2]).reshape(H, W)
        expect = _bilinear_np(src[0].double().numpy(), us, vs)
        assert np.abs(vol[0, :, d].numpy() - expect).max() < 1e-4
        # the same slice through inverse_warp (away from borders, where the mask zeroes partial taps)
        warped, valid = inverse_warp(src, hyps[:, d], K_ref, K_src, T)
        inside = valid[0, 0].bool()
        assert inside.float().mean() > 0.3
        assert torch.allclose(warped[0][:, inside], vol[0, :, d][:, inside], atol=1e-5)


def test_fronto_parallel_hyps_equal_per_pixel_hyps():
    H, W = 16, 20
    E_ref, E_src = _pair()
    T = relative_pose(E_ref, E_src)
    K = _K(W, H)
    src = _texture(H, W, C=3, seed=3)
    planes = torch.tensor([[1.5, 2.5, 4.0]])
    a = homography_warp(src, K, K, T, planes)
    b = homography_warp(src, K, K, T, planes[:, :, None, None].expand(1, 3, H, W))
    assert torch.allclose(a, b, atol=1e-6)


def _plane_depth_in_src(d0, K_src, E_ref, E_src, Hs, Ws):
    """Depth map of the reference plane z_ref = d0 seen from the source (analytic ray-plane hit)."""
    ref_from_src = relative_pose(E_src, E_ref)[0].double()
    R, t = ref_from_src[:3, :3], ref_from_src[:3, 3]
    v, u = torch.meshgrid(torch.arange(Hs, dtype=torch.float64), torch.arange(Ws, dtype=torch.float64),
                          indexing="ij")
    rays = torch.linalg.inv(K_src[0].double()) @ torch.stack([u.ravel(), v.ravel(), torch.ones(Hs * Ws,
                                                                dtype=torch.float64)])
    s = (d0 - t[2]) / (R @ rays)[2]  # z_ref(s) = t_z + s·(R·ray)_z = d0; rays have z = 1 → depth = s
    return s.reshape(1, Hs, Ws)


def test_reproject_round_trip():
    H, W, Hs, Ws = 24, 32, 26, 30
    E_ref, E_src = _pair(torch.float64)
    K_ref, K_src = _K(W, H, dtype=torch.float64), _K(Ws, Hs, f=28.0, dtype=torch.float64)
    d0 = 3.0
    depth_src = _plane_depth_in_src(d0, K_src, E_ref, E_src, Hs, Ws)
    # source → reference: every source pixel lands on the plane at depth d0 in the reference
    uv_ref, z_ref = reproject(depth_src, K_src, K_ref, relative_pose(E_src, E_ref))
    assert torch.allclose(z_ref, torch.full_like(z_ref, d0), atol=1e-9)
    # reference → source → reference returns to the same pixel
    T = relative_pose(E_ref, E_src)
    uv_src, z_src = reproject(torch.full((1, H, W), d0, dtype=torch.float64), K_ref, K_src, T)
    uv1 = torch.cat([uv_src.reshape(-1, 2).T, torch.ones(1, H * W, dtype=torch.float64)])
    X_src = torch.linalg.inv(K_src[0]) @ uv1 * z_src.reshape(1, -1)
    Tb = relative_pose(E_src, E_ref)[0]
    X_ref = Tb[:3, :3] @ X_src + Tb[:3, 3:]
    p = K_ref[0] @ X_ref
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                          indexing="ij")
    assert torch.allclose(p[0] / p[2], u.ravel(), atol=1e-9)
    assert torch.allclose(p[1] / p[2], v.ravel(), atol=1e-9)
    assert torch.allclose(X_ref[2], torch.full((H * W,), d0, dtype=torch.float64), atol=1e-9)


def test_inverse_warp_of_plane_render_recovers_reference():
    """Render the reference texture into the source (plane), warp back with the GT depth: identity."""
    H, W = 40, 48
    E_ref, E_src = _pair(torch.float64)
    K = _K(W, H, dtype=torch.float64)
    ref = _texture(H, W, seed=4, dtype=torch.float64, cell=8)
    d0 = 3.0
    depth_src = _plane_depth_in_src(d0, K, E_ref, E_src, H, W)
    src, valid_s = inverse_warp(ref, depth_src, K, K, relative_pose(E_src, E_ref))
    back, valid = inverse_warp(src, torch.full((1, H, W), d0, dtype=torch.float64), K, K,
                               relative_pose(E_ref, E_src))
    # pixels whose round trip stayed inside both images (source validity warped back is exactly 1)
    vs_back, _ = inverse_warp(valid_s, torch.full((1, H, W), d0, dtype=torch.float64), K, K,
                              relative_pose(E_ref, E_src))
    m = valid[0, 0].bool() & (vs_back[0, 0] > 1 - 1e-9)
    assert m.float().mean() > 0.5
    err = (back - ref).abs()[0].mean(0)[m]
    # bilinear resampling twice: 0.003 mean / 0.011 max here, shrinking ~5x per halving of frequency
    assert err.mean() < 0.005 and err.max() < 0.02


def test_gradients_reach_depth_through_inverse_warp():
    H, W = 10, 12
    E_ref, E_src = _pair(torch.float64)
    K = _K(W, H, dtype=torch.float64)
    src = _texture(H, W, C=1, seed=5, dtype=torch.float64)
    T = relative_pose(E_ref, E_src)
    depth = torch.full((1, H, W), 3.0, dtype=torch.float64, requires_grad=True)
    warped, valid = inverse_warp(src, depth, K, K, T)
    warped.sum().backward()
    g = depth.grad[0][valid[0, 0].bool()]
    assert torch.isfinite(depth.grad).all() and (g.abs() > 0).float().mean() > 0.9

    def f(d):
        return inverse_warp(src, d, K, K, T)[0]

    d = (3.0 + 0.1 * torch.rand(1, 4, 5, dtype=torch.float64)).requires_grad_()
    K2 = _K(5, 4, f=6.0, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: inverse_warp(src, x, K2, K, T)[0], (d,), atol=1e-6)


def test_gradients_reach_hypotheses_through_homography_warp():
    H, W = 8, 10
    E_ref, E_src = _pair()
    K = _K(W, H)
    src = _texture(H, W, C=2, seed=6)
    hyps = torch.full((1, 3, H, W), 3.0, requires_grad=True)
    homography_warp(src, K, K, relative_pose(E_ref, E_src), hyps).sum().backward()
    assert torch.isfinite(hyps.grad).all() and hyps.grad.abs().sum() > 0


def test_points_behind_camera_are_invalid():
    H, W = 9, 11
    K = _K(W, H)
    T = torch.eye(4)[None]
    T[0, 2, 3] = -5.0  # source 5 units in front of the reference: points at depth 3 are behind it
    warped, valid = inverse_warp(torch.ones(1, 1, H, W), torch.full((1, H, W), 3.0), K, K, T)
    assert valid.sum() == 0 and warped.abs().sum() == 0
    vol = homography_warp(torch.ones(1, 1, H, W), K, K, T, torch.tensor([[3.0, 7.0]]))
    assert vol[:, :, 0].abs().sum() == 0 and vol[0, 0, 1, 4, 5].item() == pytest.approx(1.0)


def test_backproject_and_scale_intrinsics():
    K = _K(8, 6)
    X = backproject(torch.full((1, 6, 8), 2.0), K)
    assert X.shape == (1, 3, 6, 8) and torch.allclose(X[:, 2], torch.full((1, 6, 8), 2.0))
    assert X[0, 0, 0, 0].item() == pytest.approx(-3.5 * 2 / K[0, 0, 0].item())
    Kq = scale_intrinsics(K, 0.25)
    assert Kq[0, 0, 0].item() == pytest.approx(K[0, 0, 0].item() / 4)
    assert Kq[0, 0, 2].item() == pytest.approx((3.5 + 0.5) / 4 - 0.5)


def test_poses_and_rays_stay_float32_under_bf16_autocast():
    """Autocast runs matrix products in bf16 (8-bit mantissa): a relative pose made there is off by up
    to 0.4 %, which shifted the depth of every view by 0.1–0.4 % before the geometry opted out."""
    E_ref, E_src = _pair()
    K = _K(40, 30)
    exact_T, exact_X = relative_pose(E_ref, E_src), backproject(torch.full((1, 30, 40), 2.0), K)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        T, X = relative_pose(E_ref, E_src), backproject(torch.full((1, 30, 40), 2.0), K)
    assert T.dtype == X.dtype == torch.float32
    assert torch.allclose(T, exact_T, atol=1e-6) and torch.allclose(X, exact_X, atol=1e-6)


def test_bf16_features_are_sampled_in_float32():
    H, W = 8, 10
    K = _K(W, H)
    src = _texture(H, W, C=2).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        vol = homography_warp(src, K, K, torch.eye(4)[None], torch.tensor([[2.0]]))
    assert vol.dtype == torch.float32
    assert torch.allclose(vol[:, :, 0], src.float(), atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_channels_last_warp_equals_grid_sample_warp(dtype):
    """The embedding-bag sampler (cost volumes) = grid_sample with zero padding, borders included."""
    H, W, Hs, Ws = 18, 24, 22, 30
    E_ref, E_src = _pair()
    T = relative_pose(E_ref, E_src).repeat(2, 1, 1)
    T[1, 0, 3] += 0.5  # a second batch element with another pose: many samples outside
    K_ref, K_src = _K(W, H).repeat(2, 1, 1), _K(Ws, Hs, f=25.0).repeat(2, 1, 1)
    src = torch.cat([_texture(Hs, Ws, C=5, seed=1), _texture(Hs, Ws, C=5, seed=2)])
    g = torch.Generator().manual_seed(7)
    hyps = 0.5 + 5.0 * torch.rand(2, 6, H, W, generator=g)
    expect = homography_warp(src, K_ref, K_src, T, hyps)
    got = homography_warp_cl(feature_table(src, dtype), (Hs, Ws), K_ref, K_src, T, hyps)
    assert got.shape == (2, 6, H, W, 5) and got.dtype == dtype
    assert 0.1 < (expect == 0).float().mean() < 0.9
    tol = 1e-5 if dtype == torch.float32 else 1e-2
    assert (got.permute(0, 4, 1, 2, 3).float() - expect).abs().max() < tol


def _random_proj(D=3, N=500, seed=8):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(1, 3, N, generator=g) * torch.tensor([40.0, 30.0, 1.0]).view(1, 3, 1)
    a[:, 2] += 0.2
    b = torch.randn(1, 3, 1, generator=g) * torch.tensor([5.0, 5.0, 0.5]).view(1, 3, 1)
    d = 0.1 + 3 * torch.rand(1, D, N, generator=g)
    return a, b, d


def test_fused_tap_math_equals_eager_taps():
    from patchrecon.models.fasttaps import taps_math
    from patchrecon.models.warping import EPS_Z, _bilinear_taps

    a, b, d = _random_proj()
    idx, wts = taps_math(a, b, d, 20, 30, EPS_Z)
    idx2, wts2 = _bilinear_taps(torch.addcmul(b.unsqueeze(-1), a.unsqueeze(2), d.unsqueeze(1)), 20, 30)
    assert torch.equal(idx, idx2) and torch.allclose(wts, wts2, atol=1e-5)  # fp32 rounding of u, v
    assert ((a[:, 2:3] * d + b[:, 2:3]) <= EPS_Z).any()  # some points behind the camera
    assert idx.min() >= 0 and idx.max() < 23 * 33


@pytest.mark.slow
def test_compiled_taps_equal_eager():
    from patchrecon.models import fasttaps
    from patchrecon.models.warping import EPS_Z

    a, b, d = _random_proj(D=8, N=300_000)
    got = fasttaps.fast_taps(a, b, d, 200, 300, EPS_Z)
    assert got is not None
    idx, wts = fasttaps.taps_math(a, b, d, 200, 300, EPS_Z)
    assert torch.equal(got[0], idx) and torch.allclose(got[1], wts, atol=1e-6)


def _views(D=3, h=4, W=5, C=6, S=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    ref = torch.randn(1, 1, h, W, C, generator=g)
    return ref, [torch.randn(1, D, h, W, C, generator=g) for _ in range(S)]


def test_fused_variance_math_equals_the_variance_over_views():
    from patchrecon.models.fasttaps import variance_math

    ref, xs = _views()
    stack = torch.stack([ref.expand_as(xs[0]), *xs])  # (V, 1, D, h, W, C)
    want = stack.var(dim=0, unbiased=False)
    got = variance_math(ref, xs, torch.float32)
    assert torch.allclose(got, want, atol=1e-5)
    assert variance_math(ref, xs, torch.bfloat16).dtype == torch.bfloat16


@pytest.mark.slow
def test_compiled_sampled_variance_equals_eager():
    """The fused compiled sampling + variance equals embedding_bag samples through variance_math."""
    from patchrecon.models import fasttaps
    from patchrecon.models.warping import sample_taps

    gen = torch.Generator().manual_seed(5)
    B, D, h, W, C, S, rows = 1, 8, 100, 400, 8, 4, 50_000
    N = B * D * h * W
    ref = torch.randn(B, 1, h, W, C, generator=gen)
    tables = [torch.randn(rows, C, generator=gen) for _ in range(S)]
    taps = []
    for _ in range(S):
        base = torch.randint(0, rows - 404, (N, 1), generator=gen)
        taps.append((base + torch.tensor([0, 1, 403, 404]), torch.rand(N, 4, generator=gen)))
    got = fasttaps.fast_sampled_variance(ref, tables, taps, D, torch.float32)
    xs = [sample_taps(t, i, w).view(B, D, h, W, C) for t, (i, w) in zip(tables, taps, strict=True)]
    want = fasttaps.variance_math(ref, xs, torch.float32)
    assert got is not None and got.shape == (B, D, h, W, C)
    assert torch.allclose(got, want, atol=1e-4) and want.abs().mean() > 0.5
