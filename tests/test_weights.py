"""The shipped default checkpoint (patchrecon/weights/default.pt): it loads, has its provenance,
gives finite depths inside the depth range on a small synthetic scene, and those depths follow the
scene (far more of them near the GT than a random-init network's)."""

import numpy as np
import pytest
import torch

from patchrecon.config import ModelConfig
from patchrecon.runtime import DEFAULT_WEIGHTS, load_weights


def _sample(tmp_path, views=3, width=160, height=128, index=0):
    from patchrecon.data import build_dataset
    from patchrecon.synthetic import generate

    scene = generate("rich", tmp_path / "syn", seed=3, num_views=6, width=width, height=height)
    ds = build_dataset([scene], views - 1, height, width, max(width, height), seed=0, random=False)
    return ds[index]


def _predict(model, s) -> tuple[np.ndarray, np.ndarray]:
    """(depth, confidence) of the sample's reference view, each (H, W)."""
    with torch.inference_mode():
        out = model.eval()(s["images"][None], s["K"][None], s["cam_from_world"][None],
                           s["depth_min"].reshape(1), s["depth_max"].reshape(1))
    return out["depth"][0].numpy(), out["confidence"][0].numpy()


def test_default_checkpoint_is_shipped_with_provenance():
    assert DEFAULT_WEIGHTS.exists(), "patchrecon/weights/default.pt missing: run pipelines/pretrain.py"
    assert DEFAULT_WEIGHTS.stat().st_size < 20e6
    ckpt = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=False)
    assert ckpt["step"] > 0 and "provenance" in ckpt
    assert (DEFAULT_WEIGHTS.parent / "MODEL_CARD.md").exists()


def test_default_checkpoint_gives_finite_depths_inside_the_range(tmp_path):
    if not DEFAULT_WEIGHTS.exists():
        pytest.fail("patchrecon/weights/default.pt missing")
    torch.set_num_threads(1)
    w = load_weights("default", ModelConfig())
    assert w.source == str(DEFAULT_WEIGHTS)
    s = _sample(tmp_path)
    dmin, dmax = float(s["depth_min"]), float(s["depth_max"])
    depth, conf = _predict(w.model, s)
    assert depth.shape == (128, 160) and np.isfinite(depth).all()
    margin = 0.1 * (dmax - dmin)  # the fine stages sample around the coarse depth, a little beyond
    assert depth.min() >= dmin - margin and depth.max() <= dmax + margin
    assert depth.std() > 0.01 * (dmax - dmin)  # not a constant map
    assert 0.0 <= conf.min() and conf.max() <= 1.0


def test_default_checkpoint_follows_the_scene_unlike_random_init(tmp_path):
    from patchrecon.io.pfm import read_pfm
    from patchrecon.models.registry import build_model

    torch.set_num_threads(1)
    torch.manual_seed(0)
    s = _sample(tmp_path, views=5, width=320, height=256, index=2)
    gt = read_pfm(tmp_path / "syn" / "gt_depth" / f"{int(s['ref_index']):03d}.pfm")
    valid = gt > 0

    def within_2pct(depth):
        return float((np.abs(depth[valid] - gt[valid]) < 0.02 * gt[valid]).mean())

    trained = within_2pct(_predict(load_weights("default", ModelConfig()).model, s)[0])
    random = within_2pct(_predict(build_model(ModelConfig()), s)[0])
    assert trained >= 0.3 and trained >= 3 * random, (trained, random)


def test_stage_confidence_separates_right_from_wrong_depths(tmp_path):
    """The product of the stages' confidences (what `depth` writes) keeps a larger share of right
    depths above fusion's 0.5 than the last stage's alone, which passes nearly every pixel."""
    from patchrecon.depth import stage_confidence
    from patchrecon.io.pfm import read_pfm

    torch.set_num_threads(1)
    s = _sample(tmp_path, views=5, width=320, height=256, index=2)
    gt = read_pfm(tmp_path / "syn" / "gt_depth" / f"{int(s['ref_index']):03d}.pfm")
    model = load_weights("default", ModelConfig()).model.eval()
    with torch.inference_mode():
        out = model(s["images"][None], s["K"][None], s["cam_from_world"][None],
                    s["depth_min"].reshape(1), s["depth_max"].reshape(1))
    valid = gt > 0
    right = np.abs(out["depth"][0].numpy() - gt) < 0.01 * gt
    final = out["confidence"][0].numpy()
    stages = stage_confidence(out, gt.shape).numpy()
    assert stages.shape == gt.shape and (stages <= final + 1e-6).all()  # a product of values ≤ 1

    def precision(c):
        keep = valid & (c > 0.5)
        return float(right[keep].mean()), float(keep.sum() / valid.sum())

    (p_final, kept_final), (p_stages, kept_stages) = precision(final), precision(stages)
    assert kept_final > 0.9 and kept_stages < kept_final - 0.05, (kept_final, kept_stages)
    assert p_stages > p_final + 0.02, (p_final, p_stages)


def test_default_checkpoint_beats_random_init_in_bf16_and_on_the_compiled_path(tmp_path, monkeypatch):
    """The depth stage's two fast paths keep the shipped network's lead over random init: bf16
    autocast (where the CPU has bf16) and the compiled cost-volume kernels (forced on at this small
    size, and checked to have run), each within a few points of fp32 eager."""
    from patchrecon.io.pfm import read_pfm
    from patchrecon.models import fasttaps
    from patchrecon.models.registry import build_model
    from patchrecon.runtime import autocast, bf16_supported

    torch.set_num_threads(1)
    torch.manual_seed(0)
    s = _sample(tmp_path, views=5, width=320, height=256, index=2)
    gt = read_pfm(tmp_path / "syn" / "gt_depth" / f"{int(s['ref_index']):03d}.pfm")
    valid = gt > 0

    def within_2pct(model, bf16=False):
        with autocast(torch.device("cpu"), bf16):
            depth = _predict(model, s)[0].astype(np.float64)
        return float((np.abs(depth[valid] - gt[valid]) < 0.02 * gt[valid]).mean())

    model = load_weights("default", ModelConfig()).model
    random = within_2pct(build_model(ModelConfig()))
    fp32 = within_2pct(model)
    scores = {"fp32": fp32}
    if bf16_supported(torch.device("cpu")):
        scores["bf16"] = within_2pct(model, bf16=True)
    monkeypatch.setattr(fasttaps, "MIN_SAMPLES", 1)
    monkeypatch.setitem(fasttaps._STATE, "fn", None)
    monkeypatch.setitem(fasttaps._STATE, "enabled", True)
    scores["compiled"] = within_2pct(model)
    if fasttaps._STATE["fn"] is None or not fasttaps._STATE["enabled"]:
        pytest.skip("torch.compile unavailable here: the compiled path fell back to eager")
    for name, v in scores.items():
        assert v >= 0.3 and v >= 3 * random, (name, v, random)
        assert abs(v - fp32) < 0.03, (name, v, fp32)


def test_bf16_depth_of_the_shipped_network_is_not_shifted_from_fp32(tmp_path):
    """bf16 autocast changes the network's depth by rounding noise, not by a scale: the median
    relative difference from fp32 is below 0.01 % and nine pixels in ten are within 0.1 % of it (a
    relative pose made in bf16 shifted whole views by 0.1–0.4 %)."""
    from patchrecon.runtime import autocast, bf16_supported

    if not bf16_supported(torch.device("cpu")):
        pytest.skip("no bf16 on this CPU")
    torch.set_num_threads(1)
    s = _sample(tmp_path, views=5, width=320, height=256, index=2)
    model = load_weights("default", ModelConfig()).model
    fp32 = _predict(model, s)[0].astype(np.float64)
    with autocast(torch.device("cpu"), True):
        bf16 = _predict(model, s)[0].astype(np.float64)
    rel = (bf16 - fp32) / fp32
    assert abs(np.median(rel)) < 1e-4, np.median(rel)  # measured 2e-6 (with the bf16 pose: 5.3e-4)
    assert (np.abs(rel) < 0.001).mean() > 0.9, (np.abs(rel) < 0.001).mean()  # 0.98 (0.31)


def test_the_configured_runtime_fields_apply_to_a_checkpoints_network():
    """The checkpoint fixes the architecture; how it runs (here: the hypothesis spacing) is the user's."""
    shipped = load_weights("default", ModelConfig())
    asked = load_weights("default", ModelConfig(depth_spacing="inverse", inverse_depth_ratio=7.0,
                                                num_depths=(8, 8, 8)))
    assert asked.model.conf.depth_spacing == "inverse" and asked.model_conf.inverse_depth_ratio == 7.0
    assert asked.model_conf.num_depths == shipped.model_conf.num_depths != (8, 8, 8)  # the checkpoint's
    sd_a, sd_b = asked.model.state_dict(), shipped.model.state_dict()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_b)
