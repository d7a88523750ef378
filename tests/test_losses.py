"""Unsupervised loss terms on analytic textured-plane views (exact depths): values, masks, gradients."""

from __future__ import annotations

import pytest
import torch

from patchrecon.config import LossConfig, ModelConfig
from patchrecon.losses import LOSSES
from patchrecon.losses.common import erode, normalize_images, unfold_patches
from patchrecon.losses.feature import FeatureLoss
from patchrecon.losses.geometric import geometric_loss
from patchrecon.losses.photometric import combine_sources, patch_loss, pixel_loss
from patchrecon.losses.smooth import smooth_first, smooth_loss, smooth_second
from patchrecon.losses.ssim import ssim, ssim_loss
from patchrecon.losses.sweep import plane_views
from patchrecon.losses.total import UnsupervisedLoss
from patchrecon.losses.vgg import VGG16Features

torch.set_num_threads(2)


def _views(surface="slanted", amplitude=0.1, noise=0.0, wavelengths=(10.0, 30.0), W=64, H=48):
    v = plane_views(surface, amplitude, noise, width=W, height=H, focal=80.0, wavelengths_px=wavelengths)
    return v.torch()


@pytest.fixture(scope="module")
def views():
    return _views()


def _photo_args(v, depth):
    I, K, E = v["images"], v["K"], v["cam_from_world"]
    return I[:, 0], I[:, 1:], depth, K[:, 0], K[:, 1:], E[:, 0], E[:, 1:]


def _geo(v, d_ref, d_best):
    I, K, E = v["images"], v["K"], v["cam_from_world"]
    return geometric_loss(I[:, 0], d_ref, d_best, K[:, 0], K[:, 1], E[:, 0], E[:, 1])


def test_registry_names_every_term():
    assert set(LOSSES) == {"pixel", "patch", "ssim", "geometric", "smooth", "feature", "pseudo",
                            "pseudo_volume"}


def test_unfold_layout_and_mask_erosion():
    x = torch.arange(5 * 6, dtype=torch.float32).reshape(1, 1, 5, 6)
    p = unfold_patches(x, 3)
    assert p.shape == (1, 9, 5, 6)
    for i in range(3):
        for j in range(3):  # channel i·3 + j holds pixel (row + i − 1, col + j − 1)
            assert p[0, i * 3 + j, 2, 3].item() == x[0, 0, 2 + i - 1, 3 + j - 1].item()
    assert torch.equal(unfold_patches(x, 1), x)
    mask = torch.ones(1, 1, 7, 8)
    mask[0, 0, 3, 4] = 0
    e = erode(mask, 3)
    assert e[0, 0, 2:5, 3:6].sum().item() == 0  # the 3×3 block around the hole
    assert e[0, 0, 0].sum().item() == 0 and e[0, 0, :, -1].sum().item() == 0  # border: patch leaves the image
    assert e.sum().item() == (7 - 2) * (8 - 2) - 9
    assert torch.equal(erode(mask, 1), mask)


@pytest.mark.parametrize("best_k", [0, 2])
def test_patch_loss_with_m1_equals_pixel_loss(views, best_k):
    for f in (1.0, 1.04):
        args = _photo_args(views, views["depth"][:, 0] * f)
        px = pixel_loss(*args, best_k=best_k)
        assert patch_loss(*args, m=1, best_k=best_k).item() == pytest.approx(px.item(), rel=1e-6)
        assert px.item() > 0


def test_photometric_minimum_at_true_depth(views):
    gt = views["depth"][:, 0]
    for m in (1, 3):
        losses = [patch_loss(*_photo_args(views, gt * f), m=m).item() for f in (0.95, 0.98, 1.0, 1.02, 1.05)]
        assert losses[2] == min(losses)
        assert losses[2] < 0.4 * losses[0] and losses[2] < 0.4 * losses[-1]


def test_best_k_is_a_per_pixel_choice():
    cost = torch.zeros(1, 2, 4, 6)
    cost[0, 0, :, :3] = 1.0  # source 0 bad on the left, source 1 bad on the right
    cost[0, 1, :, 3:] = 1.0
    valid = torch.ones_like(cost)
    mean, _ = combine_sources(cost, valid, 0)
    best, w = combine_sources(cost, valid, 1)
    assert mean.mean().item() == pytest.approx(0.5) and best.abs().max().item() == 0.0 and w.min().item() == 1
    valid[0, 1] = 0  # a source that is never valid is never chosen
    best, _ = combine_sources(cost, valid, 1)
    assert best[0, :, :3].min().item() == 1.0 and best[0, :, 3:].max().item() == 0.0


def test_best_k_ignores_an_occluded_source(views):
    v = {k: t.clone() for k, t in views.items()}
    v["images"][0, 1, :, :, :32] = torch.rand(3, 48, 32, generator=torch.Generator().manual_seed(0))
    args = _photo_args(v, v["depth"][:, 0])
    assert pixel_loss(*args, best_k=2).item() < 0.25 * pixel_loss(*args).item()


def test_geometric_loss_near_zero_for_true_depths_and_grows(views):
    gt_ref, gt_best = views["depth"][:, 0], views["depth"][:, 1]
    zero = _geo(views, gt_ref, gt_best).item()
    assert zero < 0.006  # two bilinear interpolations of a texture with std 0.1
    off = [_geo(views, gt_ref * f, gt_best).item() for f in (1.02, 1.05, 1.1)]
    assert zero < off[0] < off[1] < off[2] and off[1] > 3 * zero
    assert _geo(views, gt_ref, gt_best * 1.05).item() > 3 * zero


def test_smoothness_zero_for_constant_and_second_order_zero_for_planar():
    img = torch.rand(1, 3, 12, 16, generator=torch.Generator().manual_seed(1))
    assert smooth_loss(torch.full((1, 12, 16), 3.0), img).item() == 0.0
    v, u = torch.meshgrid(torch.arange(12.0), torch.arange(16.0), indexing="ij")
    plane = (2.0 + 0.3 * u - 0.2 * v)[None]
    assert smooth_second(plane, img).item() == pytest.approx(0.0, abs=1e-5)
    assert smooth_first(plane, img).item() > 0.2  # at least e^{-1}·(0.3 + 0.2)
    bumpy = plane + 0.5 * torch.sin(u)[None]
    assert smooth_second(bumpy, img).item() > 0.1
    flat_img = torch.zeros_like(img)
    assert smooth_first(plane, flat_img).item() == pytest.approx(0.3 + 0.2, rel=1e-5)  # e^0 = 1


def test_ssim_of_identical_images_is_one():
    x = torch.rand(2, 27, 10, 12, generator=torch.Generator().manual_seed(2))
    assert ssim(x, x).min().item() == pytest.approx(1.0, abs=1e-5)
    y = torch.rand(2, 27, 10, 12, generator=torch.Generator().manual_seed(3))
    assert ssim(x, y).mean().item() < 0.5
    valid = torch.ones(2, 1, 1, 10, 12)
    assert ssim_loss(x, x[:, None], valid).item() == pytest.approx(0.0, abs=1e-5)
    assert 0.25 < ssim_loss(x, y[:, None], valid).item() <= 1.0


def test_ssim_window_means_equal_average_pooling_and_its_gradient():
    """The separable 3×3 window sums give avg_pool2d's means (reflection padded) and gradients."""
    import torch.nn.functional as F

    from patchrecon.losses.ssim import _pool

    x = torch.rand(2, 3, 9, 13, generator=torch.Generator().manual_seed(4), requires_grad=True)
    ref = F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), kernel_size=3, stride=1)
    out = _pool(x)
    assert out.shape == x.shape
    assert (out - ref).abs().max().item() < 1e-6
    # a corner mean reads the reflected row/column: (x00 + 2·x01 + 2·x10 + 4·x11) / 9
    c = x[0, 0].detach()
    corner = (c[0, 0] + 2 * c[0, 1] + 2 * c[1, 0] + 4 * c[1, 1]) / 9
    assert out[0, 0, 0, 0].item() == pytest.approx(corner.item(), abs=1e-6)
    w = torch.rand(x.shape, generator=torch.Generator().manual_seed(5))
    g_ref, = torch.autograd.grad((ref * w).sum(), x)
    g, = torch.autograd.grad((out * w).sum(), x)
    assert (g - g_ref).abs().max().item() < 1e-6 and g.abs().sum() > 0


def test_image_norms():
    x = torch.rand(2, 3, 3, 8, 8)
    assert torch.equal(normalize_images(x, "unit"), x)
    s = normalize_images(x, "standardize")
    assert s.mean(dim=(-3, -2, -1)).abs().max().item() < 1e-5
    assert s.std(dim=(-3, -2, -1)).sub(1).abs().max().item() < 0.01
    with pytest.raises(ValueError):
        normalize_images(x, "imagenet")


class TinyDepthNet(torch.nn.Module):
    """A tiny conv net: depth = prior · (1 + 0.05·tanh(conv(reference image)))."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 1, 3, padding=1)

    def forward(self, img, prior):
        return prior * (1 + 0.05 * torch.tanh(self.conv(img)[:, 0]))


def _term_losses(v, depth_ref, depth_best, feature):
    I, K, E = v["images"], v["K"], v["cam_from_world"]
    args = _photo_args(v, depth_ref)
    return {
        "pixel": pixel_loss(*args),
        "patch": patch_loss(*args, m=3),
        "patch_best_k": patch_loss(*args, m=3, best_k=2),
        "ssim": _ssim_term(v, depth_ref),
        "geometric": _geo(v, depth_ref, depth_best),
        "smooth": smooth_loss(depth_ref, I[:, 0]),
        "feature": feature(feature.features(I), depth_ref, K, E, tuple(I.shape[-2:])),
    }


def _ssim_term(v, depth):
    from patchrecon.losses.photometric import render

    r = render(*_photo_args(v, depth), m=3)
    return ssim_loss(r.ref, r.warped, r.valid)


def test_gradients_reach_depth_and_network_parameters(views):
    torch.manual_seed(0)
    feature = FeatureLoss(VGG16Features())  # random frozen weights: the gradient path is what counts
    gt = views["depth"][:, 0]
    depth = (gt * 1.03).requires_grad_(True)
    best = (views["depth"][:, 1] * 0.98).requires_grad_(True)
    for name, loss in _term_losses(views, depth, best, feature).items():
        g_ref, = torch.autograd.grad(loss, depth, retain_graph=True, allow_unused=True)
        assert g_ref is not None and torch.isfinite(g_ref).all() and g_ref.abs().sum() > 0, name
    g_best, = torch.autograd.grad(_geo(views, depth, best), best)
    assert g_best.abs().sum() > 0
    assert not any(p.requires_grad for p in feature.net.parameters())
    net = TinyDepthNet()
    pred = net(views["images"][:, 0], gt)
    for name, loss in _term_losses(views, pred, views["depth"][:, 1], feature).items():
        grads = torch.autograd.grad(loss, list(net.parameters()), retain_graph=True)
        assert all(torch.isfinite(g).all() for g in grads), name
        assert sum(g.abs().sum() for g in grads) > 0, name


def _sample_and_outputs(v, factors=(1.0, 1.0, 1.0), best_factor=1.0):
    """A 3-stage cascade-like output (1/4, 1/2, 1) from the true depths times ``factors``."""
    I, K, E, D = v["images"], v["K"], v["cam_from_world"], v["depth"]
    H, W = I.shape[-2:]

    def stages(depth, fs):
        out = []
        for s, f in zip((4, 2, 1), fs, strict=True):
            d = torch.nn.functional.interpolate(depth[:, None], size=(H // s, W // s), mode="bilinear")[:, 0]
            d = (d * f).requires_grad_(True)
            out.append({"depth": d, "confidence": torch.ones_like(d), "scale": 1 / s})
        return {"depth": out[-1]["depth"], "confidence": out[-1]["confidence"], "stages": out}

    order = [1, 0, 2, 3, 4]  # the best source's sample: itself first, then its own sources
    sample = {"images": I, "K": K, "cam_from_world": E, "depth_min": torch.tensor([3.0]),
              "depth_max": torch.tensor([8.0]), "best_images": I[:, order], "best_K": K[:, order],
              "best_cam_from_world": E[:, order]}
    return sample, stages(D[:, 0], factors), stages(D[:, 1], (best_factor,) * 3)


@pytest.mark.parametrize("image_norm", ["unit", "standardize"])
def test_unsupervised_loss_prefers_the_true_depth(image_norm):
    v = _views(amplitude=0.1, wavelengths=(6.0, 20.0))
    conf = LossConfig(w_feature=0.0, image_norm=image_norm)
    crit = UnsupervisedLoss(conf, ModelConfig())
    sample, out, best = _sample_and_outputs(v)
    loss, terms = crit(sample, out, best)
    for k in range(3):
        assert {f"stage{k}/{n}" for n in ("photo", "ssim", "geometric", "smooth")} <= set(terms)
    names = ("photo", "ssim", "geometric", "smooth")
    manual = sum(mu * sum(crit.weight(n) * terms[f"stage{k}/{n}"] for n in names)
                 for k, mu in enumerate((0.5, 1.0, 2.0)))
    assert loss.item() == pytest.approx(manual.item(), rel=1e-5)
    worse, _ = crit(*_sample_and_outputs(v, factors=(1.05, 1.05, 1.05), best_factor=0.95))
    assert worse.item() > 1.3 * loss.item()
    loss.backward()
    assert all(s["depth"].grad.abs().sum() > 0 for s in out["stages"] + best["stages"])


def test_stage_graphs_stay_separate():
    v = _views()
    sample, out, best = _sample_and_outputs(v, factors=(1.03, 0.98, 1.02))
    full, _ = UnsupervisedLoss(LossConfig(w_feature=0.0), ModelConfig())(sample, out, best)
    full.backward()
    g0 = out["stages"][0]["depth"].grad.clone()
    alone = {"depth": out["stages"][0]["depth"], "stages": out["stages"][:1]}
    best_alone = {"depth": best["stages"][0]["depth"], "stages": best["stages"][:1]}
    out["stages"][0]["depth"].grad = None
    conf = LossConfig(w_feature=0.0, stage_weights=(0.5,))
    part, _ = UnsupervisedLoss(conf, ModelConfig())(sample, alone, best_alone)
    part.backward()
    assert torch.allclose(out["stages"][0]["depth"].grad, g0, atol=1e-9)


def test_zero_weights_skip_terms_and_pixel_variant():
    v = _views()
    sample, out, best = _sample_and_outputs(v, factors=(1.02, 1.02, 1.02))
    conf = LossConfig(photometric="pixel", w_ssim=0.0, w_geometric=0.0, w_smooth=0.0, w_feature=0.0)
    loss, terms = UnsupervisedLoss(conf, ModelConfig())(sample, out, best)
    assert {k for k in terms if "/" in k} == {f"stage{k}/photo" for k in range(3)}
    assert loss.item() == pytest.approx(sum(0.8 * mu * terms[f"stage{k}/photo"].item()
                                            for k, mu in enumerate((0.5, 1.0, 2.0))), rel=1e-5)
    # no best-source output: the geometric term is skipped, the rest stays
    _, terms = UnsupervisedLoss(LossConfig(w_feature=0.0), ModelConfig())(sample, out)
    assert "geometric" not in terms and "photo" in terms


def test_multiscale_merge_changes_only_cascade_patch_terms():
    v = _views()
    sample, out, best = _sample_and_outputs(v, factors=(1.02, 1.02, 1.02))
    merged = UnsupervisedLoss(LossConfig(w_feature=0.0), ModelConfig())
    plain = UnsupervisedLoss(LossConfig(w_feature=0.0, multiscale_merge=False), ModelConfig())
    _, tm = merged(sample, out, best)
    _, tp = plain(sample, out, best)
    assert tm["stage0/photo"].item() == pytest.approx(tp["stage0/photo"].item(), rel=1e-6)  # no coarser stage
    for k in (1, 2):
        assert abs(tm[f"stage{k}/photo"].item() - tp[f"stage{k}/photo"].item()) > 1e-5
        assert tm[f"stage{k}/ssim"].item() == pytest.approx(tp[f"stage{k}/ssim"].item(), rel=1e-6)


def test_single_scale_backbone_uses_its_native_stage():
    v = _views()
    sample, out, best = _sample_and_outputs(v)
    mvs = {"depth": out["depth"], "stages": [out["stages"][0], {"depth": out["depth"], "scale": 1.0}]}
    crit = UnsupervisedLoss(LossConfig(w_feature=0.0), ModelConfig(backbone="mvsnet"))
    loss, terms = crit(sample, mvs)
    assert {k.split("/")[0] for k in terms if "/" in k} == {"stage0"}
    assert loss.item() == pytest.approx(sum(crit.weight(n) * terms[f"stage0/{n}"].item()
                                            for n in ("photo", "ssim", "smooth")), rel=1e-5)


def test_mean_normalised_smoothness_is_unit_free():
    """loss.smooth_norm='mean': the same depth in mm or m (×1000) or seen farther away costs the same;
    'range' depends on the depth range given with the sample."""
    from patchrecon.config import LossConfig
    from patchrecon.losses.smooth import smooth_loss
    from patchrecon.losses.total import UnsupervisedLoss

    torch.manual_seed(0)
    depth = 2.0 + torch.rand(1, 32, 32)
    image = torch.rand(1, 3, 32, 32)
    sample = {"depth_min": torch.tensor([1.0]), "depth_max": torch.tensor([4.0])}
    crit = UnsupervisedLoss(LossConfig(smooth_norm="mean", w_feature=0.0))
    a = smooth_loss(crit.smooth_depth(depth, sample), image)
    b = smooth_loss(crit.smooth_depth(depth * 1000, sample), image)
    assert a > 0.01 and torch.allclose(a, b, rtol=1e-5)
    rng = UnsupervisedLoss(LossConfig(smooth_norm="range", w_feature=0.0))
    assert smooth_loss(rng.smooth_depth(depth * 1000, sample), image) > 100 * a
    with pytest.raises(ValueError, match="smooth_norm"):
        UnsupervisedLoss(LossConfig(smooth_norm="median", w_feature=0.0))
