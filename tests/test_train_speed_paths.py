"""The training-speed paths give the reference path's numbers: the index_put_ splat of the cost
volume's backward (bit-identical), the bf16 3D convolutions with float32 weight gradients (within
bf16 rounding), and bf16 training steps that run and lower the loss."""

from __future__ import annotations

import pytest
import torch

from patchrecon import train as tr
from patchrecon.models import build_model, costvolume
from patchrecon.models.cpu_conv import conv3d_bf16
from patchrecon.models.warping import splat_taps
from patchrecon.runtime import bf16_supported
from tests.test_data import make_plane_scene
from tests.test_train import tiny_conf

torch.set_num_threads(1)


def _taps(B=2, D=3, h=5, w=7, Hs=6, Ws=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    row, per_image = Ws + 3, (Hs + 3) * (Ws + 3)
    u = torch.randint(0, Ws + 2, (B, D * h * w), generator=g)
    v = torch.randint(0, Hs + 2, (B, D * h * w), generator=g)
    base = (v * row + u + torch.arange(B)[:, None] * per_image).reshape(-1)
    idx = base[:, None] + torch.tensor([0, 1, row, row + 1])
    wts = torch.rand(idx.shape, generator=g)
    return idx, wts, B * per_image


@pytest.mark.parametrize("channels", [5, 8, 16])
def test_splat_rows_is_bit_identical_to_splat_taps(channels: int) -> None:
    """Odd C accumulates float32 elements, even C complex64 pairs: both equal index_add_ bit for bit."""
    idx, wts, rows = _taps()
    g = torch.randn(idx.shape[0], channels, generator=torch.Generator().manual_seed(1))
    fast = costvolume.splat_rows(g, idx, wts, rows)
    assert fast.dtype == torch.float32 and fast.shape == (rows, channels)
    assert fast.abs().sum() > 0
    assert torch.equal(fast, splat_taps(g, idx, wts, rows))
    assert torch.equal(costvolume.splat_rows(g.t().contiguous().t(), idx, wts, rows), fast)  # strided g


def _batch(tmp_path):
    from patchrecon.data import build_dataset

    scene = make_plane_scene(tmp_path / "plane", n_views=4)
    return torch.utils.data.default_collate([build_dataset([scene], 2, 64, 64, 0)[0]])


def _loss_and_grads(conf, batch, state) -> tuple[float, dict]:
    torch.manual_seed(0)
    model = build_model(conf.model)
    model.load_state_dict(state)
    t = tr.make_trainer(conf, model, 1e-3)
    t.model.train()
    loss, _ = t.loss(batch)
    loss.backward()
    grads = {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}
    return float(loss.detach()), grads


def test_fast_splat_training_gradients_equal_reference(tmp_path) -> None:
    conf, batch = tiny_conf(), _batch(tmp_path)
    state = build_model(conf.model).state_dict()
    try:
        costvolume.FAST_SPLAT[0] = False
        ref_loss, ref = _loss_and_grads(conf, batch, state)
    finally:
        costvolume.FAST_SPLAT[0] = True
    loss, grads = _loss_and_grads(conf, batch, state)
    assert loss == ref_loss and grads.keys() == ref.keys()
    assert all(torch.equal(grads[k], ref[k]) for k in ref)  # same additions, same order


@pytest.mark.parametrize("transposed", [False, True])
def test_conv3d_bf16_matches_fp32(transposed: bool) -> None:
    """Forward and both gradients within bf16 rounding (relative max error < 3e-2) of float32;
    the weight gradient is float32. (1, 16, 2, 120, 160) is a shape whose bf16 weight gradient
    segfaults in oneDNN with torch 2.13; here it is computed in float32."""
    torch.manual_seed(0)
    shape = (1, 16, 2, 60, 80) if transposed else (1, 16, 2, 120, 160)
    conv = (torch.nn.ConvTranspose3d(16, 8, 3, 2, 1, output_padding=1, bias=False) if transposed
            else torch.nn.Conv3d(16, 8, 3, 1, 1, bias=False))
    x = torch.randn(shape).contiguous(memory_format=torch.channels_last_3d)
    x32 = x.bfloat16().float().requires_grad_()  # the bf16 input, exactly, in float32
    y32 = conv(x32)
    g = torch.randn_like(y32).bfloat16().float()
    gx32, gw32 = torch.autograd.grad(y32, [x32, conv.weight], g)
    xb = x.clone().requires_grad_()
    yb = conv3d_bf16(conv, xb, torch.bfloat16)
    gxb, gwb = torch.autograd.grad(yb, [xb, conv.weight], g.bfloat16())
    assert gwb.dtype == torch.float32 and torch.isfinite(gwb).all()

    def rel(a, b):
        return float((a.detach().float() - b).abs().max() / b.abs().max())

    assert rel(yb, y32) < 3e-2 and rel(gxb, gx32) < 3e-2 and rel(gwb, gw32) < 3e-2


@pytest.mark.skipif(not bf16_supported(torch.device("cpu")), reason="no bf16 on this CPU")
def test_bf16_training_steps_run_and_lower_the_loss(tmp_path) -> None:
    conf = tiny_conf(bf16=True)
    batch = _batch(tmp_path)
    torch.manual_seed(0)
    t = tr.make_trainer(conf, build_model(conf.model), 1e-3)
    losses = [t.step(batch)["total"] for _ in range(8)]
    assert all(torch.isfinite(torch.tensor(losses))) and t.skipped == 0
    assert min(losses[-3:]) < losses[0], losses
