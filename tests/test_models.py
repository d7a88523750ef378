"""Backbones: shapes for odd sizes, cascade hypotheses, confidence range, fast paths, checkpoints."""

from __future__ import annotations

import math

import pytest
import torch

from patchrecon.config import ModelConfig
from patchrecon.errors import PatchreconError
from patchrecon.models import (
    BACKBONES,
    build_model,
    load_checkpoint,
    pad_to_multiple,
    save_checkpoint,
    spacing,
)
from patchrecon.models.casmvsnet import base_interval, cascade_hypotheses
from patchrecon.models.costvolume import variance_volume
from patchrecon.models.modules import confidence_sum4
from patchrecon.models.warping import feature_table, homography_taps, homography_warp, relative_pose

TINY = dict(feature_channels=(8, 4, 4), num_depths=(8, 8, 8), reg_channels=4)
"""Small widths so the tests run in seconds (the architecture is the same)."""


def _inputs(B=1, V=2, H=37, W=45, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, V, 3, H, W, generator=g)
    f = 0.9 * W
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]).expand(B, V, 3, 3).clone()
    E = torch.eye(4).expand(B, V, 4, 4).clone()
    for v in range(1, V):
        E[:, v, 0, 3] = 0.1 * v * (-1) ** v
    return images, K, E, torch.full((B,), 2.0), torch.full((B,), 6.0)


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
@pytest.mark.parametrize("V", [2, 5])
def test_forward_shapes_odd_size(backbone, V):
    model = build_model(ModelConfig(backbone=backbone, **TINY)).eval()
    H, W = 37, 45  # not multiples of 32: padded inside, outputs cropped back
    with torch.inference_mode():
        out = model(*_inputs(V=V, H=H, W=W))
    assert out["depth"].shape == (1, H, W) and out["confidence"].shape == (1, H, W)
    scales = [s["scale"] for s in out["stages"]]
    assert scales == ([0.25, 0.5, 1.0] if backbone == "casmvsnet" else [0.25])
    for s in out["stages"]:
        assert s["depth"].shape == (1, math.ceil(H * s["scale"]), math.ceil(W * s["scale"]))
        assert s["confidence"].shape == s["depth"].shape
    d = out["depth"]
    assert torch.isfinite(d).all() and d.min() >= 2.0 * 0.5 and d.max() <= 6.0 * 1.5
    c = out["confidence"]
    assert c.min() >= 0.0 and c.max() <= 1.0


@pytest.mark.parametrize("backbone", sorted(BACKBONES))
def test_training_forward_backward_reaches_all_parameters(backbone):
    model = build_model(ModelConfig(backbone=backbone, **TINY)).train()
    out = model(*_inputs(B=2, V=3, H=32, W=32))
    loss = out["depth"].mean() + sum(s["depth"].mean() + s["confidence"].mean() for s in out["stages"])
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(bool(g.abs().sum() > 0) for g in grads) == len(grads)


def test_eval_fast_path_matches_autograd_path():
    """BatchNorm folding + fused oneDNN conv/ReLU (inference) equal the plain modules (autograd)."""
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY))
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    model.eval()
    args = _inputs(V=3, H=32, W=64)
    plain = model(*args)  # grad enabled: the plain path
    with torch.inference_mode():
        fast = model(*args)
    assert torch.allclose(plain["depth"], fast["depth"], atol=1e-4)
    assert torch.allclose(plain["confidence"], fast["confidence"], atol=1e-5)


def test_bf16_autocast_close_to_fp32():
    torch.manual_seed(1)
    model = build_model(ModelConfig(**TINY)).eval()
    args = _inputs(V=3, H=32, W=64)
    with torch.inference_mode():
        ref = model(*args)["depth"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(*args)["depth"]
    assert low.dtype == torch.float32
    assert (low - ref).abs().median() < 0.01 * 4.0  # 1 % of the depth range


def test_cascade_hypotheses_positive_and_centred():
    prev = torch.tensor([[[1.0, 3.0], [5.0, 0.05]]])
    gamma, floor = torch.tensor([0.2]).view(1, 1, 1), torch.tensor([0.5]).view(1, 1, 1)
    h = cascade_hypotheses(prev, 8, gamma, floor)
    assert h.shape == (1, 8, 2, 2)
    assert (h > 0).all() and (h >= 0.5 - 1e-6).all()
    assert torch.all(h[:, 1:] > h[:, :-1])
    span = h[:, -1] - h[:, 0]
    assert torch.allclose(span, torch.full_like(span, 8 * 0.2))
    centred = prev >= 0.5 + 8 * 0.2 / 2
    assert torch.allclose(h.mean(1)[centred], prev[centred], atol=1e-5)
    assert torch.allclose(h[0, 0, 1, 1], torch.tensor(0.5))  # shifted up, not shrunk


def test_base_interval_covers_range_like_dtu():
    # DTU: 425–905 mm, 48 hypotheses × ratio 4 → 2.5 mm base interval
    assert base_interval(torch.tensor([425.0]), torch.tensor([905.0]), 48, 4.0).item() == pytest.approx(2.5)


def _spy_stages(model) -> list:
    """Replace ``model.stage`` by a wrapper recording (hyps, depth) of every stage it runs."""
    seen = []
    orig = model.stage

    def spy(feats, K_ref, K_src, T, hyps, reg, inverse):
        out = orig(feats, K_ref, K_src, T, hyps, reg, inverse)
        seen.append((hyps, out["depth"]))
        return out

    model.stage = spy
    return seen


def test_network_stage_hypotheses_follow_previous_depth():
    model = build_model(ModelConfig(**TINY)).eval()
    seen = _spy_stages(model)
    with torch.inference_mode():
        model(*_inputs(V=3, H=64, W=64))
    (h1, d1), (h2, d2), (h3, _) = seen
    assert h1.shape[1] == 8 and torch.allclose(h1[0, :, 0, 0], torch.linspace(2.0, 6.0, 8))
    up = torch.nn.functional.interpolate(d1[:, None], size=h2.shape[-2:], mode="bilinear")[:, 0]
    inner = (up - 8 * 2 * 1.06 * (4.0 / 32) / 2) > 1.0  # windows that were not shifted by the floor
    assert torch.allclose(h2.mean(1)[inner], up[inner], atol=1e-4)
    assert (h2 > 0).all() and (h3 > 0).all()


def test_confidence_sum4():
    p = torch.softmax(torch.randn(2, 16, 5, 7), 1)
    c = confidence_sum4(p)
    assert c.shape == (2, 5, 7) and c.min() >= 0 and c.max() <= 1
    onehot = torch.zeros(1, 8, 1, 1)
    onehot[0, 7] = 1.0
    assert confidence_sum4(onehot).item() == pytest.approx(1.0)
    flat = torch.full((1, 8, 1, 1), 1 / 8)  # expected index 3.5 → window 2..5
    assert confidence_sum4(flat).item() == pytest.approx(0.5)


def test_variance_volume_bands_equal_whole_and_reference_formula():
    g = torch.Generator().manual_seed(3)
    B, C, H, W, D = 1, 4, 12, 16, 5
    feats = [torch.rand(B, C, H, W, generator=g) for _ in range(3)]
    K = torch.tensor([[[15.0, 0, 7.5], [0, 15.0, 5.5], [0, 0, 1]]])
    Es = [torch.eye(4)[None].clone() for _ in range(3)]
    Es[1][0, 0, 3], Es[2][0, 1, 3] = 0.2, -0.1
    T = [relative_pose(Es[0], Es[i]) for i in (1, 2)]
    hyps = torch.linspace(1.0, 4.0, D).view(1, D, 1, 1).expand(B, D, H, W)
    tables = [feature_table(f) for f in feats[1:]]

    def taps(i, h, r0):
        Kr = K.clone()
        Kr[:, 1, 2] -= r0
        return homography_taps((H, W), Kr, K, T[i], h)

    whole = variance_volume(feats[0], tables, taps, hyps, 0)
    bands = variance_volume(feats[0], tables, taps, hyps, 5)
    assert whole.shape == (B, C, D, H, W) and whole.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.allclose(whole, bands, atol=1e-6)
    vols = [feats[0].unsqueeze(2).expand(-1, -1, D, -1, -1)]
    vols += [homography_warp(feats[i], K, K, T[i - 1], hyps) for i in (1, 2)]
    expect = torch.stack(vols).var(0, unbiased=False)
    assert torch.allclose(whole, expect, atol=1e-5)
    # the custom backward (re-sampling, splatting) equals autograd through the explicit formula
    feats = [f.double().float().requires_grad_() for f in feats]
    tables = [feature_table(f) for f in feats[1:]]
    g = torch.rand(B, C, D, H, W, generator=g)
    (variance_volume(feats[0], tables, taps, hyps, 5) * g).sum().backward()
    got = [f.grad.clone() for f in feats]
    for f in feats:
        f.grad = None
    vols = [feats[0].unsqueeze(2).expand(-1, -1, D, -1, -1)]
    vols += [homography_warp(feats[i], K, K, T[i - 1], hyps) for i in (1, 2)]
    (torch.stack(vols).var(0, unbiased=False) * g).sum().backward()
    for a, f in zip(got, feats, strict=True):
        assert torch.allclose(a, f.grad, atol=1e-5)


def test_pad_to_multiple_keeps_content():
    x = torch.rand(2, 3, 33, 50)
    y, (ph, pw) = pad_to_multiple(x, 32)
    assert y.shape == (2, 3, 64, 64) and (ph, pw) == (31, 14)
    assert torch.equal(y[..., :33, :50], x) and torch.equal(y[..., 40, :50], x[..., 32, :])


def test_input_checks():
    model = build_model(ModelConfig(**TINY))
    images, K, E, dmin, dmax = _inputs(V=2)
    with pytest.raises(PatchreconError, match="at least one source"):
        model(images[:, :1], K[:, :1], E[:, :1], dmin, dmax)
    with pytest.raises(PatchreconError, match="do not match"):
        model(images, K[:, :1], E, dmin, dmax)
    with pytest.raises(PatchreconError, match="unknown backbone"):
        build_model(ModelConfig(backbone="nope"))


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    conf = ModelConfig(**TINY)
    model = build_model(conf).eval()
    path = save_checkpoint(tmp_path / "ck" / "m.pt", model, conf, step=7, config=None, note="x")
    loaded, ckpt = load_checkpoint(path)
    assert ckpt["step"] == 7 and ckpt["note"] == "x" and ckpt["kind"] == "patchrecon-checkpoint"
    assert not loaded.training
    args = _inputs(V=2, H=32, W=32)
    with torch.inference_mode():
        assert torch.equal(model(*args)["depth"], loaded(*args)["depth"])
    with pytest.raises(PatchreconError, match="m.pt.*'casmvsnet'.*'mvsnet'"):
        load_checkpoint(path, ModelConfig(backbone="mvsnet", **TINY))
    with pytest.raises(PatchreconError, match="m.pt.*does not fit"):
        load_checkpoint(path, ModelConfig(feature_channels=(16, 4, 4), num_depths=(8, 8, 8), reg_channels=4))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(PatchreconError, match="bad.pt.*corrupt"):
        load_checkpoint(bad)
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(PatchreconError, match="other.pt is not a patchrecon checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(PatchreconError, match="missing.pt does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


@pytest.mark.slow
def test_fused_inference_volume_equals_training_volume_on_a_large_sweep(monkeypatch):
    """Above fasttaps.MIN_SAMPLES elements the inference branch holds the samples and runs the
    compiled variance; the autograd branch keeps running sums: same volume, also in bands."""
    from patchrecon.models import fasttaps

    monkeypatch.setitem(fasttaps._STATE, "enabled", True)  # (a stage's choice; off by default)
    g = torch.Generator().manual_seed(5)
    B, C, H, W, D = 1, 8, 128, 128, 16
    assert B * C * D * H * W >= fasttaps.MIN_SAMPLES
    feats = [torch.rand(B, C, H, W, generator=g) for _ in range(3)]
    K = torch.tensor([[[100.0, 0, 63.5], [0, 100.0, 63.5], [0, 0, 1]]])
    T = [torch.eye(4)[None].clone() for _ in range(2)]
    T[0][0, 0, 3], T[1][0, 1, 3] = 0.2, -0.1
    hyps = torch.linspace(1.0, 4.0, D).view(1, D, 1, 1).expand(B, D, H, W)

    def taps(i, h, r0):
        Kr = K.clone()
        Kr[:, 1, 2] -= r0
        return homography_taps((H, W), Kr, K, T[i], h)

    with torch.inference_mode():
        fused = variance_volume(feats[0], [feature_table(f) for f in feats[1:]], taps, hyps, 0)
    trainable = [feature_table(f.clone().requires_grad_()) for f in feats[1:]]
    plain = variance_volume(feats[0], trainable, taps, hyps, 64)
    assert fasttaps._STATE["enabled"] and torch.allclose(fused, plain.detach(), atol=1e-5)


def test_inverse_sweep_is_even_in_inverse_depth_and_increasing():
    planes = spacing.sweep_planes(torch.full((2, 1, 1), 2.0), torch.full((2, 1, 1), 20.0), 9,
                                  torch.tensor([True, False]))
    inv, lin = planes[:, :, 0, 0]
    assert inv[0].item() == pytest.approx(2.0) and inv[-1].item() == pytest.approx(20.0)
    assert torch.all(inv[1:] > inv[:-1])
    steps = (1.0 / inv[:-1]) - (1.0 / inv[1:])
    assert torch.allclose(steps, torch.full_like(steps, (0.5 - 0.05) / 8), atol=1e-6)
    assert torch.allclose(lin, torch.linspace(2.0, 20.0, 9))
    # a 10x range: the nearest step 0.25 and the farthest 10.6, where linear steps are all 2.25
    assert (inv[1] - inv[0]).item() < 0.26 and (inv[-1] - inv[-2]).item() > 10.0


def test_inverse_regression_is_taken_in_inverse_depth():
    hyps = torch.tensor([2.0, 4.0])
    prob = torch.tensor([0.5, 0.5]).view(1, 2, 1, 1)
    both = torch.cat([prob, prob])
    d = spacing.regress(both, hyps.expand(2, 2), torch.tensor([True, False]))
    assert d[0].item() == pytest.approx(1 / (0.5 / 2 + 0.5 / 4))  # 2.667, the harmonic mean
    assert d[1].item() == pytest.approx(3.0)
    onehot = torch.tensor([0.0, 1.0]).view(1, 2, 1, 1)
    assert spacing.regress(onehot, hyps[None], torch.tensor([True])).item() == pytest.approx(4.0)


def test_auto_spacing_sweeps_wide_ranges_in_inverse_depth_and_leaves_narrow_ones_alone():
    assert ModelConfig().depth_spacing == "linear"
    conf = ModelConfig(**TINY, depth_spacing="auto")
    assert conf.inverse_depth_ratio == 3.0
    images, K, E, _, _ = _inputs(V=3, H=64, W=64)
    model = build_model(conf).eval()
    seen = _spy_stages(model)
    with torch.inference_mode():
        out = model(images, K, E, torch.tensor([2.0]), torch.tensor([20.0]))
    (h1, d1), (h2, _), _ = seen
    assert torch.allclose(1.0 / h1[0, :, 0, 0], torch.linspace(0.5, 0.05, 8), atol=1e-6)
    # stage 1's soft-argmax is taken in inverse depth: between the nearest and farthest planes
    assert (d1 >= 2.0 - 1e-4).all() and (d1 <= 20.0 + 1e-4).all()
    # the finer stages search around it in depth, as after a linear sweep: 8 samples spanning 8 γ,
    # γ = ratio 2 × 1.06 × the base interval 18 / (8 · 4)
    steps = h2[:, 1:] - h2[:, :-1]
    assert torch.allclose(steps, torch.full_like(steps, 8 / 7 * 2 * 1.06 * 18.0 / 32), atol=1e-4)
    assert torch.isfinite(out["depth"]).all() and (out["depth"] >= 1.0).all()
    # a DTU-like range (far / near 2.2) is swept as before: the same output as 'linear'
    linear = build_model(ModelConfig(**TINY, depth_spacing="linear")).eval()
    linear.load_state_dict(model.state_dict())
    with torch.inference_mode():
        a = model(images, K, E, torch.tensor([425.0]), torch.tensor([935.0]))["depth"]
        b = linear(images, K, E, torch.tensor([425.0]), torch.tensor([935.0]))["depth"]
    assert torch.equal(a, b)
    with pytest.raises(PatchreconError, match="depth_spacing"):
        build_model(ModelConfig(**TINY, depth_spacing="log")).eval()(images, K, E, torch.tensor([2.0]),
                                                                      torch.tensor([4.0]))


def test_mvsnet_sweeps_in_inverse_depth_when_asked():
    model = build_model(ModelConfig(backbone="mvsnet", **TINY, depth_spacing="inverse")).eval()
    seen = _spy_stages(model)
    images, K, E, _, _ = _inputs(V=3, H=64, W=64)
    with torch.inference_mode():
        out = model(images, K, E, torch.tensor([2.0]), torch.tensor([20.0]))
    (h1, d1), = seen
    assert torch.allclose(1.0 / h1[0, :, 0, 0], torch.linspace(0.5, 0.05, 8), atol=1e-6)
    assert (d1 >= 2.0 - 1e-4).all() and (d1 <= 20.0 + 1e-4).all() and torch.isfinite(out["depth"]).all()
