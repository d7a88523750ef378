"""Self-supervision: the pseudo-label term, pseudo-labels against GT, labels cropped like the images,
and `selfsupervise` doing real work (lower loss, changed weights; a no-op trainer fails)."""

from __future__ import annotations

import ast
import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from patchrecon import pseudo, selfsup, selfsup_sizing
from patchrecon.config import LossConfig, PipelineConfig
from patchrecon.data import MVSDataset, read_workspace
from patchrecon.errors import PatchreconError
from patchrecon.io.pfm import read_pfm
from patchrecon.losses.pseudo import pseudo_loss, pseudo_volume_loss, two_hot
from patchrecon.losses.total import UnsupervisedLoss
from patchrecon.scene import Scene
from patchrecon.workspace import Workspace
from tests.test_data import make_plane_scene, plane_depth
from tests.test_train import tiny_conf

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]


# -- the loss term ------------------------------------------------------------------------------


def test_pseudo_term_is_zero_at_the_label_and_grows_with_the_error() -> None:
    label = torch.full((1, 16, 16), 5.0)
    weight = torch.ones_like(label)
    values = [float(pseudo_loss(label * (1 + e), label, weight)) for e in (0.0, 0.003, 0.01, 0.03, 0.1, 0.3)]
    assert values[0] == 0.0
    assert all(b > a for a, b in zip(values, values[1:], strict=False)), values
    assert values[4] == pytest.approx(np.log(1.1) - 0.005, rel=1e-4)  # linear part: |log ratio| − β/2
    # robust: a 10× error costs ~log(10), not its square
    assert float(pseudo_loss(label * 10, label, weight)) < 2.5


def test_pseudo_term_is_weighted_masked_and_compares_every_stage_at_the_label_pixels() -> None:
    label = torch.zeros(1, 8, 8)
    label[0, 2, 3], label[0, 5, 6] = 2.0, 4.0  # two sparse labels
    weight = (label > 0).float()
    coarse = torch.full((1, 2, 2), 2.0, requires_grad=True)  # a 1/4 stage: constant 2
    loss = pseudo_loss(coarse, label, weight)
    assert float(loss.detach()) == pytest.approx((0 + (np.log(2) - 0.005)) / 2, rel=1e-4)
    loss.backward()
    assert coarse.grad is not None and coarse.grad.abs().sum() > 0
    weight[0, 5, 6] = 0.0  # the wrong label switched off
    assert float(pseudo_loss(coarse, label, weight).detach()) == 0.0
    empty = pseudo_loss(coarse, label, torch.zeros_like(label))
    assert float(empty.detach()) == 0.0 and empty.requires_grad


def test_unsupervised_loss_adds_the_pseudo_term_only_with_labels_and_weight() -> None:
    from patchrecon.losses.sweep import plane_views

    v = plane_views("slanted", 0.1, 0.0, width=64, height=48, focal=80.0).torch()
    true = v["depth"][:, 0]
    sample = {"images": v["images"], "K": v["K"], "cam_from_world": v["cam_from_world"],
              "depth_min": torch.tensor([1.0]), "depth_max": torch.tensor([10.0])}
    out = {"stages": [{"depth": true}]}
    crit = UnsupervisedLoss(LossConfig(w_feature=0.0, w_geometric=0.0, stage_weights=(1.0,)))
    base, terms = crit(sample, out)
    assert "pseudo" not in terms
    labelled = {**sample, "pseudo_depth": true * 1.05, "pseudo_weight": torch.ones_like(true)}
    total, terms = crit(labelled, out)
    assert float(terms["pseudo"]) == pytest.approx(np.log(1.05) - 0.005, rel=1e-3)
    assert float(total) == pytest.approx(float(base) + float(terms["pseudo"]), rel=1e-5)
    off = UnsupervisedLoss(LossConfig(w_feature=0.0, w_geometric=0.0, stage_weights=(1.0,), w_pseudo=0.0))
    assert "pseudo" not in off(labelled, out)[1]


def test_volume_target_is_the_labels_two_neighbours_and_its_minimum_puts_the_mass_there() -> None:
    hyps = torch.tensor([[1.0, 2.0, 3.0, 4.0]]).repeat(3, 1)
    t = two_hot(hyps, torch.tensor([2.25, 0.5, 9.0]))  # between 2 and 3; below and beyond the window
    assert torch.allclose(t, torch.tensor([[0, 0.75, 0.25, 0], [1.0, 0, 0, 0], [0, 0, 0, 1.0]]))
    # a stage at 1/2 of an 8×8 label grid, 4 hypotheses 1..4 everywhere; one label of 2.25 at (5, 6)
    h = torch.arange(1.0, 5.0)[None, :, None, None].expand(1, 4, 4, 4)
    label = torch.zeros(1, 8, 8)
    label[0, 5, 6] = 2.25
    weight = (label > 0).float()
    logits = torch.zeros(1, 4, 4, 4, requires_grad=True)
    opt = torch.optim.SGD([logits], lr=5.0)
    first = None
    for _ in range(200):
        loss = pseudo_volume_loss(torch.softmax(logits, 1), h, label, weight)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    p = torch.softmax(logits, 1).detach()
    assert first == pytest.approx(np.log(4), rel=1e-5)  # uniform P: cross-entropy log D
    assert torch.allclose(p[0, :, 2, 3], torch.tensor([0, 0.75, 0.25, 0]), atol=0.02)  # nearest stage pixel
    assert float(loss) == pytest.approx(-(0.75 * np.log(0.75) + 0.25 * np.log(0.25)), abs=0.01)
    assert torch.allclose(p[0, :, 0, 0], torch.full((4,), 0.25))  # no label, no gradient
    empty = pseudo_volume_loss(torch.softmax(logits, 1), h, label, torch.zeros_like(label))
    assert float(empty.detach()) == 0.0 and empty.requires_grad


def test_pseudo_target_picks_the_regression_the_volume_or_both() -> None:
    from patchrecon.losses.sweep import plane_views

    v = plane_views("slanted", 0.1, 0.0, width=64, height=48, focal=80.0).torch()
    true = v["depth"][:, 0]
    sample = {"images": v["images"], "K": v["K"], "cam_from_world": v["cam_from_world"],
              "depth_min": torch.tensor([1.0]), "depth_max": torch.tensor([10.0]),
              "pseudo_depth": true * 1.05, "pseudo_weight": torch.ones_like(true)}
    hyps = torch.stack([true * f for f in (0.9, 1.0, 1.1, 1.2)], 1)
    prob = torch.softmax(torch.zeros_like(hyps), 1)
    out = {"stages": [{"depth": true, "prob": prob, "hyps": hyps}]}
    terms = {}
    for target in ("depth", "volume", "both"):
        conf = LossConfig(w_feature=0.0, w_geometric=0.0, stage_weights=(1.0,), pseudo_target=target)
        terms[target] = float(UnsupervisedLoss(conf)(sample, out)[1]["pseudo"])
    assert terms["depth"] == pytest.approx(np.log(1.05) - 0.005, rel=1e-3)
    assert terms["volume"] == pytest.approx(np.log(4), rel=1e-4)  # uniform over 4 hypotheses
    assert terms["both"] == pytest.approx(terms["depth"] + terms["volume"], rel=1e-5)
    with pytest.raises(ValueError, match="probability volumes"):
        conf = LossConfig(w_feature=0.0, w_geometric=0.0, stage_weights=(1.0,), pseudo_target="volume")
        UnsupervisedLoss(conf)(sample, {"stages": [{"depth": true}]})
    with pytest.raises(ValueError, match="pseudo_target"):
        UnsupervisedLoss(LossConfig(pseudo_target="mass"))


def test_stages_carry_their_volumes_only_while_training() -> None:
    from patchrecon.models.registry import build_model

    model = build_model(tiny_conf().model)
    B, V, H, W = 1, 3, 64, 64
    images = torch.rand(B, V, 3, H, W)
    K = torch.tensor([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]]).expand(B, V, 3, 3).clone()
    E = torch.eye(4).expand(B, V, 4, 4).clone()
    E[:, 1:, 0, 3] = torch.tensor([0.1, -0.1])
    args = (images, K, E, torch.tensor([2.0]), torch.tensor([6.0]))
    out = model(*args)
    for s in out["stages"]:
        assert s["prob"].shape == s["hyps"].shape and s["prob"].shape[-2:] == s["depth"].shape[-2:]
        assert torch.allclose(s["prob"].sum(1), torch.ones_like(s["depth"]), atol=1e-4)
        assert bool((s["hyps"].diff(dim=1) > 0).all())
    with torch.no_grad():
        assert all("prob" not in s for s in model(*args)["stages"])


# -- labels in the dataset ----------------------------------------------------------------------


@pytest.mark.parametrize("max_size", [0, 60])
def test_dataset_crops_and_resizes_labels_like_the_images(tmp_path: Path, max_size: int) -> None:
    ws = make_plane_scene(tmp_path / "plane", n_views=3, width=80, height=64, sources=True)
    scene = read_workspace(ws)
    files = {}
    for i, v in enumerate(scene.views):  # labels = the exact plane depth, at the image size
        d = plane_depth(v.K, v.extrinsic, v.height, v.width).astype(np.float32)
        files[(0, i)] = tmp_path / f"{i}.npz"
        np.savez(files[(0, i)], depth=d, weight=np.ones_like(d))
    del files[(0, 2)]
    data = MVSDataset([scene], 2, 32, 32, max_size, seed=4, pseudo=files)
    for k in range(len(data)):
        s = data[k]
        ref = int(s["ref_index"])
        if ref == 2:
            assert s["pseudo_depth"].abs().sum() == 0 and s["pseudo_weight"].abs().sum() == 0
            continue
        E = s["cam_from_world"][0].double().numpy()
        want = plane_depth(s["K"][0].double().numpy(), E, 32, 32)
        got = s["pseudo_depth"].numpy()
        assert got.shape == (32, 32) and (s["pseudo_weight"] == 1).all()
        rel = np.abs(got - want) / want
        if max_size == 0:  # no resize: the crop itself
            assert rel.max() < 1e-5
        else:  # 80 → 60 wide: nearest label pixel, under one source pixel of slope away
            slope = max(np.abs(np.diff(want, axis=a)).max() for a in (0, 1)) / want.min()
            assert rel.max() < 2 * slope and rel.mean() < slope


# -- labels of a synthetic scene against its GT ---------------------------------------------------


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from patchrecon.synthetic import generate

    out = tmp_path_factory.mktemp("syn") / "rich"
    return generate("rich", out, seed=7, num_views=6, width=160, height=128)


@pytest.fixture
def eager(monkeypatch: pytest.MonkeyPatch) -> None:
    """No torch.compile of the cost-volume kernels (its first call costs ~20 s; eager is exact)."""
    from patchrecon.models import fasttaps

    monkeypatch.setitem(fasttaps._STATE, "enabled", False)
    monkeypatch.setattr(fasttaps, "set_enabled", lambda enabled: None)


def _label_conf() -> PipelineConfig:
    conf = PipelineConfig()
    conf.selfsup.max_image_size = 160
    return conf


def test_pseudo_labels_lie_within_1pc_of_gt(synthetic: Path, tmp_path: Path, eager: None) -> None:
    from patchrecon.runtime import load_weights

    ws = tmp_path / "ws"
    shutil.copytree(synthetic / "images", ws / "images")
    shutil.copy(synthetic / "scene.json", ws / "scene.json")
    shutil.copytree(synthetic / "gt_colmap", ws / "sparse")  # GT-camera SfM points with tracks
    conf = _label_conf()
    w = load_weights("default", conf.model)
    files, summary = pseudo.make_labels(conf, Workspace(ws), w.model, torch.device("cpu"), {"round": 1})
    scene = Scene.from_json(ws / "scene.json")
    assert sorted(files) == list(range(len(scene)))
    right = {pseudo.FUSED: [], pseudo.SFM: []}
    for i, path in files.items():
        z = np.load(path)
        gt = read_pfm(synthetic / "gt_depth" / f"{scene.views[i].stem}.pfm")
        assert z["depth"].shape == gt.shape  # 160 px: the labels are at the image size
        for kind, hits in right.items():
            m = (z["kind"] == kind) & (gt > 0)
            assert (z["weight"][m] > 0).all() and (z["depth"][z["weight"] == 0] == 0).all()
            hits.append(np.abs(z["depth"][m] - gt[m]) / gt[m] < 0.01)
    fused, sfm = np.concatenate(right[pseudo.FUSED]), np.concatenate(right[pseudo.SFM])
    # measured: 0.92 of 16 % of the pixels (fused; bf16 labels or N2 2 at 1 % gave 0.78–0.89), and
    # 1.00 of the 16 000 SfM pixels (GT points: within 0.3 % on 0.84, the rest is rounding to pixels)
    assert summary["fused_share"] > 0.1 and fused.mean() >= 0.9, (summary, fused.mean())
    assert len(sfm) > 5000 and sfm.mean() >= 0.99
    again, _ = pseudo.make_labels(conf, Workspace(ws), None, torch.device("cpu"), {"round": 1})
    assert again == files  # a finished pass is reused (no network needed)


def _fused_hits(files: dict, synthetic: Path, scene: Scene) -> np.ndarray:
    hits = []
    for i, path in files.items():
        z = np.load(path)
        gt = read_pfm(synthetic / "gt_depth" / f"{scene.views[i].stem}.pfm")
        m = (z["kind"] == pseudo.FUSED) & (gt > 0)
        hits.append(np.abs(z["depth"][m] - gt[m]) / gt[m] < 0.01)
    return np.concatenate(hits)


def test_completed_labels_are_righter_than_the_network_s(synthetic: Path, tmp_path: Path,
                                                         eager: None) -> None:
    from patchrecon.runtime import load_weights

    hits = {}
    for complete in (False, True):
        ws = tmp_path / f"ws{int(complete)}"
        shutil.copytree(synthetic / "images", ws / "images")
        shutil.copy(synthetic / "scene.json", ws / "scene.json")
        conf = _label_conf()
        conf.selfsup.pseudo_complete, conf.selfsup.pseudo_sfm = complete, False
        w = load_weights("default", conf.model)
        files, _ = pseudo.make_labels(conf, Workspace(ws), w.model, torch.device("cpu"),
                                      {"round": 1, "settings": pseudo.label_settings(conf)})
        hits[complete] = _fused_hits(files, synthetic, Scene.from_json(ws / "scene.json"))
    plain, done = hits[False], hits[True]
    # measured: 0.922 of 24.9k labels within 1 % from the network's maps, 0.989 of 20.2k after the
    # planes pass and the refinement (training scenes 320×240: rich 0.958 → 0.991 on as many labels)
    assert done.mean() >= plain.mean() + 0.03, (plain.mean(), done.mean())
    assert len(done) >= 0.7 * len(plain), (len(plain), len(done))
    assert pseudo.label_settings(conf) != pseudo.label_settings(_label_conf())  # no reuse across modes


# -- selfsupervise does real work -----------------------------------------------------------------


def _adapt_conf(steps: int, start: Path, lr: float = 1e-2) -> PipelineConfig:
    conf = tiny_conf()
    sc = conf.selfsup
    sc.weights, sc.steps, sc.height, sc.width, sc.max_image_size = str(start), steps, 64, 64, 0
    sc.eval_views, sc.checkpoint_every, sc.lr, sc.pseudo_rounds, sc.validate = 4, 0, lr, 0, False
    return conf


def _start(path: Path, seed: int = 0) -> Path:
    """A random tiny network saved as the adaptation's start checkpoint."""
    from patchrecon.models.registry import build_model, save_checkpoint

    model_conf = tiny_conf().model
    torch.manual_seed(seed)
    return save_checkpoint(path, build_model(model_conf), model_conf, 0)


def _weights_changed(path: Path, start: Path) -> float:
    a, b = (torch.load(p, weights_only=True)["model"] for p in (path, start))
    return max(float((a[k].float() - v.float()).abs().max()) for k, v in b.items() if v.is_floating_point())


def test_selfsupervise_lowers_the_loss_and_changes_the_weights(tmp_path: Path) -> None:
    ws = make_plane_scene(tmp_path / "ws", n_views=4, sources=True)
    start = _start(tmp_path / "start.pt")
    path = selfsup.main(_adapt_conf(16, start), ws)
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    # measured: 0.2743 → 0.2539 (−7.4 %; lr 2e-2 diverges, 5e-3 gives −1 %); a trainer that does not
    # step keeps the loss exactly
    assert s["steps"] == 16 and s["loss_after"] < 0.95 * s["loss_before"], s
    assert _weights_changed(path, start) > 1e-3


def test_a_statistics_adaptation_moves_the_batch_norms_and_no_weight(tmp_path: Path) -> None:
    """``selfsup.update`` 'statistics': forward passes in training mode; every batch norm's running
    mean moves to the scene, every learned weight stays as it was; an unknown mode is one error."""
    ws = make_plane_scene(tmp_path / "ws", n_views=4, sources=True)
    start = _start(tmp_path / "start.pt")
    conf = _adapt_conf(6, start)
    conf.selfsup.update = "statistics"
    path = selfsup.main(conf, ws)
    a, b = (torch.load(p, weights_only=True)["model"] for p in (path, start))
    means = [k for k in b if k.endswith("running_mean")]
    learned = [k for k in b if b[k].is_floating_point() and not k.endswith(("running_mean", "running_var"))]
    assert means and learned
    assert all(float((a[k] - b[k]).abs().max()) > 1e-6 for k in means)  # every batch norm moved
    assert max(float((a[k].float() - b[k].float()).abs().max()) for k in learned) == 0.0
    with open(ws / "logs" / "selfsup_log.csv") as f:
        assert len(f.readlines()) == 1 + 6  # six logged steps with their loss terms
    conf.selfsup.update = "gradients"
    with pytest.raises(PatchreconError, match="selfsup.update must be"):
        selfsup.main(conf, ws, overwrite=True)


def test_the_adaptation_sweeps_with_the_depth_stage_s_choice_of_kernels(tmp_path: Path) -> None:
    """A small scene's depth stage sweeps eagerly (``depth.compile_min_pixels``); its adaptation's
    inference passes (the loss before, the checks) must not compile the kernels either: on a 30-view
    scene the loss before spent 17 s compiling them."""
    from patchrecon.models import fasttaps

    ws = make_plane_scene(tmp_path / "ws", n_views=4, sources=True)
    conf = _adapt_conf(2, _start(tmp_path / "start.pt"))
    assert conf.model.compile_taps
    fasttaps.set_enabled(True)
    selfsup.main(conf, ws)
    assert not fasttaps._STATE["enabled"]


def test_a_noop_trainer_fails_that_check(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from patchrecon.train import Trainer

    ws = make_plane_scene(tmp_path / "ws", n_views=4, sources=True)
    start = _start(tmp_path / "start.pt")
    monkeypatch.setattr(Trainer, "step", lambda self, batch: {"total": 0.0})
    path = selfsup.main(_adapt_conf(3, start), ws)
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    assert not s["loss_after"] < 0.95 * s["loss_before"] and _weights_changed(path, start) == 0.0


def test_two_pseudo_label_rounds_relabel_with_the_student(synthetic: Path, tmp_path: Path,
                                                          eager: None) -> None:
    ws = tmp_path / "ws"
    shutil.copytree(synthetic / "images", ws / "images")
    shutil.copy(synthetic / "scene.json", ws / "scene.json")
    conf = _label_conf()
    conf.loss.w_feature = 0.0
    sc = conf.selfsup
    sc.steps, sc.pseudo_rounds, sc.height, sc.width, sc.eval_views, sc.lr = 2, 2, 64, 96, 1, 1e-3
    sc.max_image_size, sc.validate = 128, False  # (the check could keep the start weights)
    conf.train.num_sources, conf.train.bf16, conf.depth.num_views = 2, False, 3
    path = selfsup.main(conf, ws)
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    assert [r["round"] for r in s["pseudo_rounds"]] == [1, 2] and s["steps"] == 2
    assert all(r["fused_share"] > 0.05 for r in s["pseudo_rounds"]), s["pseudo_rounds"]  # measured 0.08
    meta = json.loads((ws / "pseudo" / "labels.json").read_text())
    assert meta["round"] == 2 and meta["step"] == 1  # round 2 labelled by the student of step 0
    with open(ws / "logs" / "selfsup_log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [0, 1] and all(float(r["pseudo"]) > 0 for r in rows)
    from patchrecon.runtime import DEFAULT_WEIGHTS

    assert _weights_changed(path, DEFAULT_WEIGHTS) > 1e-5


def test_train_does_not_import_selfsup() -> None:
    tree = ast.parse((REPO / "patchrecon" / "train.py").read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert not [n for n in names if "selfsup" in n or "pseudo" in n], names


def _adapt_in_rounds(ws: Path, start: Path, steps: int, rounds: int) -> None:
    """``selfsupervise`` from ``start`` with ``rounds`` pseudo-label rounds over ``steps`` steps."""
    conf = _adapt_conf(steps, start)
    conf.selfsup.pseudo_rounds, conf.selfsup.eval_views = rounds, 1
    selfsup.main(conf, ws)


def test_an_interrupted_self_training_continues_with_the_next_round(tmp_path: Path) -> None:
    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    start = _start(tmp_path / "start.pt")
    _adapt_in_rounds(ws, start, 2, 1)
    assert json.loads((ws / "pseudo" / "labels.json").read_text())["round"] == 1
    # as if killed at the end of round 1 of 2: the finished file becomes the progress file
    (ws / "checkpoints" / "adapted.pt").rename(ws / "checkpoints" / "adapting.pt")
    _adapt_in_rounds(ws, start, 4, 2)
    meta = json.loads((ws / "pseudo" / "labels.json").read_text())
    assert (meta["round"], meta["step"]) == (2, 2)  # round 2 labelled by the resumed network
    assert torch.load(ws / "checkpoints" / "adapted.pt", weights_only=True)["step"] == 4
    with open(ws / "logs" / "selfsup_log.csv", newline="") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [0, 1, 2, 3]
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    assert [r["round"] for r in s["pseudo_rounds"]] == [2]


def test_other_weights_at_the_same_path_relabel_and_start_the_adaptation_over(tmp_path: Path) -> None:
    from patchrecon.runtime import file_digest

    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    start = _start(tmp_path / "start.pt")
    _adapt_in_rounds(ws, start, 2, 1)
    first = json.loads((ws / "pseudo" / "labels.json").read_text())
    files = sorted((ws / "pseudo").rglob("*.npz"))
    before = [f.stat().st_mtime_ns for f in files]
    # as if killed after its last step, then the start file replaced in place (a new shipped default.pt)
    (ws / "checkpoints" / "adapted.pt").rename(ws / "checkpoints" / "adapting.pt")
    _start(start, seed=1)
    _adapt_in_rounds(ws, start, 2, 1)
    second = json.loads((ws / "pseudo" / "labels.json").read_text())
    assert second["start_weights"] == first["start_weights"] == str(start)
    assert first["start_digest"] != second["start_digest"] == file_digest(start)
    assert files == sorted((ws / "pseudo").rglob("*.npz"))
    assert all(f.stat().st_mtime_ns > b for f, b in zip(files, before, strict=True))  # relabelled
    done = torch.load(ws / "checkpoints" / "adapted.pt", weights_only=True)
    assert done["start_digest"] == file_digest(start) and done["step"] == 2


def test_wise_share_moves_the_adapted_weights_that_share_back_to_the_start(tmp_path: Path) -> None:
    start = _start(tmp_path / "start.pt")
    out = {}
    for share in (0.0, 0.25):
        ws = make_plane_scene(tmp_path / f"ws{share}", n_views=3, sources=True)
        conf = _adapt_conf(3, start)
        conf.selfsup.wise_share = share
        out[share] = torch.load(selfsup.main(conf, ws), weights_only=True)["model"]
    begin = torch.load(start, weights_only=True)["model"]
    moved = [k for k, v in begin.items() if v.is_floating_point() and not torch.equal(out[0.0][k], v)]
    assert len(moved) > 10 and _weights_changed(tmp_path / "ws0.0/checkpoints/adapted.pt", start) > 1e-3
    for k in moved:  # the same 3 steps (one seed), then a quarter of the way back
        torch.testing.assert_close(out[0.25][k], 0.25 * begin[k] + 0.75 * out[0.0][k], rtol=1e-5, atol=1e-6)
    conf = _adapt_conf(1, start)
    conf.selfsup.wise_share = 1.5
    with pytest.raises(PatchreconError, match="wise_share"):
        selfsup.main(conf, make_plane_scene(tmp_path / "bad", n_views=3, sources=True))


def test_an_adapted_teacher_labels_after_a_photometric_round_and_each_round_is_checked(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from patchrecon.selfsup_validation import Validation
    from tests.test_selfsup_sizing import _plateau

    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    start = _start(tmp_path / "start.pt")
    conf = _adapt_conf(4, start)
    sc = conf.selfsup
    sc.pseudo_rounds, sc.pseudo_teacher, sc.eval_views, sc.validate = 1, "adapted", 1, True
    monkeypatch.setattr(Validation, "__call__", _plateau([0.2, 0.3, 0.35]))
    selfsup.main(conf, ws)
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    assert [v[0] for v in s["validation"]] == [0, 2, 4] and s["kept_step"] == 4, s  # a check per round
    assert [r["round"] for r in s["pseudo_rounds"]] == [2]
    meta = json.loads((ws / "pseudo" / "labels.json").read_text())
    assert (meta["round"], meta["step"]) == (2, 2)  # labelled by the photometric round's student
    with open(ws / "logs" / "selfsup_log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [0, 1, 2, 3]
    assert [r["pseudo"] != "" for r in rows] == [False, False, True, True]  # the term from round 2 on
    with pytest.raises(PatchreconError, match="pseudo_teacher"):
        selfsup_sizing.adaptation_rounds(4, 1, "teacher")
    sc.pseudo_teacher = "teacher"  # refused before the start weights' evaluation and check
    with pytest.raises(PatchreconError, match="pseudo_teacher"):
        selfsup.main(conf, ws, overwrite=True)


# -- the objective adaptation minimises ---------------------------------------------------------


def test_adaptation_takes_the_objective_its_checkpoint_was_trained_with(tmp_path) -> None:
    """Loss fields left at their defaults take the start checkpoint's recorded values; fields set away
    from the default stay; a random start or a checkpoint without a recorded objective changes nothing."""
    from patchrecon.models.registry import build_model, save_checkpoint

    conf = PipelineConfig()
    conf.loss = LossConfig(w_feature=0.0, w_smooth=0.3, smooth_norm="mean", stage_weights=(1.0, 1.0, 1.0))
    model = build_model(conf.model)
    trained = save_checkpoint(tmp_path / "trained.pt", model, conf.model, 5, conf)
    bare = save_checkpoint(tmp_path / "bare.pt", model, conf.model, 5, None)
    mine = LossConfig(w_ssim=0.5)
    got = selfsup.checkpoint_objective(mine, str(trained))
    assert (got.w_feature, got.w_smooth, got.smooth_norm) == (0.0, 0.3, "mean")
    assert got.stage_weights == (1.0, 1.0, 1.0)
    assert got.w_ssim == 0.5 and got.w_photo == LossConfig().w_photo
    assert selfsup.checkpoint_objective(mine, str(bare)) == mine
    assert selfsup.checkpoint_objective(mine, "random init") == mine


def test_selfsupervise_minimises_its_start_checkpoint_s_objective(tmp_path: Path) -> None:
    """The workspace's config records the objective adaptation used: the checkpoint's smoothness weight
    (the config's own default differs), and the config's own with ``objective='config'``."""
    import yaml

    from patchrecon.models.registry import build_model, save_checkpoint

    ws = make_plane_scene(tmp_path / "ws", n_views=4, sources=True)
    trained = tiny_conf()
    trained.loss.w_smooth = 0.25
    start = save_checkpoint(tmp_path / "start.pt", build_model(trained.model), trained.model, 0, trained)
    for objective, expected in (("checkpoint", 0.25), ("config", LossConfig().w_smooth)):
        conf = _adapt_conf(1, start)
        conf.selfsup.objective = objective
        selfsup.main(conf, ws, overwrite=True)
        assert yaml.safe_load(Workspace(ws).config_yaml.read_text())["loss"]["w_smooth"] == expected
