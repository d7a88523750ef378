"""`patchrecon train` / `selfsupervise`: finite losses, checkpoints, exact resume, logs, budgets."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from patchrecon import selfsup
from patchrecon import train as tr
from patchrecon.config import PipelineConfig
from patchrecon.errors import PatchreconError
from tests.test_data import make_plane_scene

torch.set_num_threads(1)  # (2 threads on a shared 2-core machine: tiny ops wait on each other)


def tiny_conf(**train) -> PipelineConfig:
    """A tiny cascade (3 stages, few channels / hypotheses) on 64x64 crops, fp32, feature term off."""
    conf = PipelineConfig()
    conf.model.feature_channels = (8, 8, 4)
    conf.model.num_depths = (8, 4, 2)
    conf.model.reg_channels = 4
    conf.model.channels_last = False  # (oneDNN warm-up of channels-last kernels costs seconds)
    conf.loss.w_feature = 0.0
    t = conf.train
    t.height, t.width, t.max_image_size, t.num_sources, t.bf16, t.num_threads = 64, 64, 0, 2, False, 1
    t.epochs, t.checkpoint_every = 1, 0
    for k, v in train.items():
        setattr(t, k, v)
    return conf


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_plane_scene(tmp_path_factory.mktemp("train") / "plane", n_views=4)


def _log(out: Path) -> list[dict]:
    with open(out / "train_log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_train_three_steps_then_resume_matches_uninterrupted(scene: Path, tmp_path: Path) -> None:
    full = tr.train(tiny_conf(max_steps=5, epochs=3), [scene], tmp_path / "full")
    rows = _log(tmp_path / "full")
    assert [int(r["step"]) for r in rows] == [0, 1, 2, 3, 4]
    for r in rows:
        for k in ("total", "photo", "ssim", "geometric", "smooth"):
            assert torch.isfinite(torch.tensor(float(r[k]))), (k, r[k])
    ckpt = torch.load(full, weights_only=True)
    assert ckpt["step"] == 5 and ckpt["kind"] == "patchrecon-checkpoint" and ckpt["config"]["train"]
    assert ckpt["model_conf"]["feature_channels"] == [8, 8, 4]

    part = tmp_path / "part"
    tr.train(tiny_conf(max_steps=3, epochs=3), [scene], part)
    assert torch.load(part / "checkpoints" / "last.pt", weights_only=True)["step"] == 3
    with pytest.raises(PatchreconError, match="--resume"):
        tr.train(tiny_conf(max_steps=5, epochs=3), [scene], part)
    tr.train(tiny_conf(max_steps=5, epochs=3), [scene], part, resume=True)
    resumed = _log(part)
    assert [int(r["step"]) for r in resumed] == [0, 1, 2, 3, 4]
    for a, b in zip(rows, resumed, strict=True):
        assert a["total"] == b["total"], (a["step"], a["total"], b["total"])  # bit-identical text
    sa = torch.load(full, weights_only=True)["model"]
    sb = torch.load(part / "checkpoints" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_frozen_features_stay_and_the_rest_trains(scene: Path, tmp_path: Path) -> None:
    start = tr.train(tiny_conf(max_steps=1), [scene], tmp_path / "start")
    conf = tiny_conf(max_steps=3, init_weights=str(start), freeze=("features",))
    end = tr.train(conf, [scene], tmp_path / "ft")
    a, b = (torch.load(p, weights_only=True)["model"] for p in (start, end))
    feats = [k for k in a if k.startswith("features") and a[k].is_floating_point()]
    rest = [k for k in a if not k.startswith("features") and a[k].is_floating_point()]
    assert feats and all(torch.equal(a[k], b[k]) for k in feats)
    assert max(float((a[k] - b[k]).abs().max()) for k in rest) > 1e-4
    with pytest.raises(PatchreconError, match="no parameter"):
        tr.trainable(torch.nn.Linear(2, 2), ("",))


def test_lr_halves_every_two_epochs() -> None:
    conf = tiny_conf(lr=1e-3)
    t = tr.build_trainer(conf, steps_per_epoch=2, lr=conf.train.lr, halve_every_steps=2 * 2)
    lrs = []
    for _ in range(9):
        lrs.append(t.optimizer.param_groups[0]["lr"])
        t.optimizer.step()
        t.scheduler.step()
    assert lrs == pytest.approx([1e-3] * 4 + [5e-4] * 4 + [2.5e-4])


def test_step_batches_cover_each_epoch_once(scene: Path) -> None:
    from patchrecon.data import build_dataset

    steps = tr.StepBatches(build_dataset([scene], 2, 64, 64, 0), batch_size=3, seed=1)
    assert steps.steps_per_epoch == 2
    e0 = steps.indices(0)[1] + steps.indices(1)[1]
    assert sorted(e0) == [0, 1, 2, 3] and steps.indices(2)[0] == 1
    assert steps.indices(2)[1] + steps.indices(3)[1] != e0  # reshuffled per epoch
    assert steps[1]["images"].shape == (1, 3, 3, 64, 64) and steps[1]["step"] == 1


def test_periodic_checkpoints_and_epochs(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep"
    tr.train(tiny_conf(epochs=1, checkpoint_every=2), [scene], out)
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert names == ["last.pt", "step_000002.pt", "step_000004.pt"]  # 4 samples, batch 1, 1 epoch
    assert (out / "config.yaml").exists()


def test_time_budget_stops_early_and_counts_across_resumes(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "budget"
    tr.train(tiny_conf(epochs=50, max_minutes=1e-4), [scene], out)
    assert len(_log(out)) <= 1
    tr.train(tiny_conf(epochs=50, max_steps=1), [scene], tmp_path / "b2")
    spent = torch.load(tmp_path / "b2" / "checkpoints" / "last.pt", weights_only=True)["elapsed_s"]
    assert spent > 0
    half_spent = spent / 120  # minutes
    tr.train(tiny_conf(epochs=50, max_steps=5, max_minutes=half_spent), [scene], tmp_path / "b2", resume=True)
    assert torch.load(tmp_path / "b2" / "checkpoints" / "last.pt", weights_only=True)["step"] == 1


def test_split_outputs() -> None:
    out = {"depth": torch.arange(4.0), "stages": [{"depth": torch.arange(8.0).view(4, 2), "scale": 0.25}]}
    a, b = tr.split_outputs(out, 1)
    assert a["depth"].tolist() == [0.0] and b["depth"].tolist() == [1.0, 2.0, 3.0]
    assert a["stages"][0]["scale"] == 0.25 and b["stages"][0]["depth"].shape == (3, 2)


def test_weights_specs(tmp_path: Path) -> None:
    conf = tiny_conf()
    w = tr.load_weights("none", conf.model)
    assert w.source == "random init"
    if not tr.DEFAULT_WEIGHTS.exists():
        w = tr.load_weights("default", conf.model)
        assert w.source == "random init" and "no shipped checkpoint" in w.note
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(PatchreconError, match="bad.pt"):
        tr.load_weights(str(bad), conf.model)
    from patchrecon.models.registry import save_checkpoint

    other = PipelineConfig().model
    other.backbone, other.feature_channels, other.num_depths = "mvsnet", (8,), (8,)
    from patchrecon.models.registry import build_model

    save_checkpoint(tmp_path / "mvs.pt", build_model(other), other, 0)
    with pytest.raises(PatchreconError, match="mvs.pt"):
        tr.load_weights(str(tmp_path / "mvs.pt"), conf.model)


def _selfsup_conf(steps: int, every: int = 2) -> PipelineConfig:
    conf = tiny_conf()
    sc = conf.selfsup
    sc.weights, sc.steps, sc.height, sc.width, sc.max_image_size = "none", steps, 64, 64, 0
    sc.eval_views, sc.checkpoint_every = 2, every
    sc.pseudo_rounds, sc.validate = 0, False  # (the trainer and its resume; those have tests of their own)
    return conf


def test_selfsupervise_writes_adapted_and_reports_losses(tmp_path: Path) -> None:
    import json

    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    conf = _selfsup_conf(3)
    path = selfsup.main(conf, ws)
    assert path == ws / "checkpoints" / "adapted.pt" and path.exists()
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["step"] == 3 and ckpt["start_weights"] == "random init"
    s = json.loads((ws / "summary.json").read_text())["selfsupervise"]
    assert s["steps"] == 3 and s["seconds"] > 0
    assert torch.isfinite(torch.tensor([s["loss_before"], s["loss_after"]])).all()
    assert not (ws / "checkpoints" / "adapting.pt").exists()
    mtime = path.stat().st_mtime_ns
    selfsup.main(conf, ws)  # resumable: done → skipped
    assert path.stat().st_mtime_ns == mtime
    w = tr.load_weights("adapted", conf.model, ws / "checkpoints")  # what depth's 'adapted' resolves to
    assert w.source == str(path)


def test_selfsupervise_continues_an_interrupted_run(tmp_path: Path) -> None:
    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    selfsup.main(_selfsup_conf(2), ws)
    # as if killed after step 2 of 4: the finished file becomes the progress file
    (ws / "checkpoints" / "adapted.pt").rename(ws / "checkpoints" / "adapting.pt")
    selfsup.main(_selfsup_conf(4), ws)
    assert torch.load(ws / "checkpoints" / "adapted.pt", weights_only=True)["step"] == 4
    with open(ws / "logs" / "selfsup_log.csv", newline="") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [0, 1, 2, 3]


TINY_SETS = ["model.feature_channels=[8, 8, 4]", "model.num_depths=[8, 4, 2]", "model.reg_channels=4",
             "model.channels_last=false", "loss.w_feature=0"]


def _sets() -> list[str]:
    return [a for s in TINY_SETS for a in ("--set", s)]


def test_cli_train_and_selfsupervise(scene: Path, tmp_path: Path, capsys) -> None:
    from patchrecon.cli import main

    out = tmp_path / "cli"
    args = ["train", str(scene), str(out), "--max-steps", "1", "--height", "64", "--width", "64",
            "--max-image-size", "0", "--sources", "2", "--no-bf16", "--threads", "1", *_sets()]
    assert main(args) == 0
    assert (out / "checkpoints" / "last.pt").exists() and len(_log(out)) == 1
    assert main(["train", str(out)]) == 1
    assert "DATA... OUT" in capsys.readouterr().err

    ws = make_plane_scene(tmp_path / "ws", n_views=3, sources=True)
    args = ["selfsupervise", str(ws), "--weights", "none", "--steps", "1", "--height", "64", "--width",
            "64", "--max-image-size", "0", "--sources", "2", "--no-bf16", "--set", "selfsup.eval_views=1",
            *_sets()]
    assert main(args) == 0
    assert "loss " in capsys.readouterr().out and (ws / "checkpoints" / "adapted.pt").exists()


def test_loader_workers_give_the_same_batches(scene: Path) -> None:
    from patchrecon.data import build_dataset

    steps = tr.StepBatches(build_dataset([scene], 2, 64, 64, 0, seed=3), batch_size=2, seed=3)
    a = list(tr.batches(steps, 1, 5, num_workers=0, pin=False))
    b = list(tr.batches(steps, 1, 5, num_workers=2, pin=False))
    assert [x["step"] for x in b] == [1, 2, 3, 4]
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x["images"], y["images"]) and torch.equal(x["K"], y["K"])


def _label_scene(root: Path) -> None:
    """Pseudo-labels (a constant depth, full weight) for every view of the scene, as a teacher writes them."""
    import json

    import numpy as np

    from patchrecon.pseudo import FUSED, write_labels
    from patchrecon.scene import Scene

    scene = Scene.from_json(root / "scene.json")
    for v in scene.views:
        d = np.full((64, 64), 0.5 * (v.depth_min + v.depth_max), np.float32)
        write_labels(root / "pseudo" / f"{v.stem}.npz", d, np.ones_like(d), np.full(d.shape, FUSED, np.uint8))
    (root / "pseudo" / "labels.json").write_text(json.dumps({"round": 1}))


def test_training_on_a_teachers_pseudo_labels(scene: Path, tmp_path: Path) -> None:
    """train.pseudo_labels: every sample of a labelled workspace carries its labels and the pseudo term
    is trained; without any labelled workspace the run stops with one line."""
    import shutil

    ws = tmp_path / "plane"
    shutil.copytree(scene, ws)
    with pytest.raises(PatchreconError, match="no training workspace has pseudo-labels"):
        tr.train(tiny_conf(max_steps=1, pseudo_labels=True), [ws], tmp_path / "none")
    _label_scene(ws)
    tr.train(tiny_conf(max_steps=2, pseudo_labels=True), [ws], tmp_path / "run")
    rows = _log(tmp_path / "run")
    assert len(rows) == 2 and all(float(r["pseudo"]) > 0 for r in rows)
    tr.train(tiny_conf(max_steps=1), [ws], tmp_path / "plain")
    assert "pseudo" not in _log(tmp_path / "plain")[0] or _log(tmp_path / "plain")[0]["pseudo"] in ("", "nan")
