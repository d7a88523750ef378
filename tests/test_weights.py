"""The shipped default checkpoint (patchrecon/weights/default.pt): it loads, has its provenance, and
gives finite depths inside the depth range on a small synthetic scene."""

import numpy as np
import pytest
import torch

from patchrecon.config import ModelConfig
from patchrecon.runtime import DEFAULT_WEIGHTS, load_weights


def _sample(tmp_path, views=3, width=160, height=128):
    from patchrecon.data import build_dataset
    from patchrecon.synthetic import generate

    scene = generate("rich", tmp_path / "syn", seed=3, num_views=6, width=width, height=height)
    ds = build_dataset([scene], views - 1, height, width, max(width, height), seed=0, random=False)
    return ds[0]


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
    with torch.inference_mode():
        out = w.model.eval()(s["images"][None], s["K"][None], s["cam_from_world"][None],
                             s["depth_min"].reshape(1), s["depth_max"].reshape(1))
    depth, conf = out["depth"][0].numpy(), out["confidence"][0].numpy()
    assert depth.shape == (128, 160) and np.isfinite(depth).all()
    margin = 0.1 * (dmax - dmin)  # the fine stages sample around the coarse depth, a little beyond
    assert depth.min() >= dmin - margin and depth.max() <= dmax + margin
    assert depth.std() > 0.01 * (dmax - dmin)  # not a constant map
    assert 0.0 <= conf.min() and conf.max() <= 1.0
