"""pipelines/pretrain.py: a fine-tuned checkpoint's provenance carries its lineage into the model card."""

import importlib.util
import json
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("pretrain", REPO / "pipelines" / "pretrain.py")
pretrain = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pretrain)


def _run(root: Path, name: str, step: int, minutes: float, sets: list[str], **extra) -> Path:
    run = root / name
    (run / "checkpoints").mkdir(parents=True)
    record = {"command": f"pretrain.py --out {name}", "train_set": sets, "data": ["ws_rich_11"], **extra}
    (run / "pretrain.json").write_text(json.dumps(record))
    torch.save({"step": step, "elapsed_s": minutes * 60, "model": {}}, run / "checkpoints" / "last.pt")
    return run / "checkpoints" / "last.pt"


def test_a_fine_tuned_run_names_every_generation(tmp_path: Path) -> None:
    base = _run(tmp_path, "base", 2790, 72.0, ["train.height=128"])
    r1 = _run(tmp_path, "r1", 200, 10.0, ["train.height=128", f"train.init_weights={base}"],
              teacher=str(base), real_repeat=3)
    r2 = _run(tmp_path, "r2", 200, 11.0, ["train.height=128", f"train.init_weights={r1}"], teacher=str(r1))
    prov = pretrain.provenance_of(r2)
    assert [g["step"] for g in pretrain.lineage(prov)] == [2790, 200, 200]
    table = pretrain.lineage_table(prov)
    rows = [line for line in table.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == 3 and "72.0 min" in rows[0] and "| 3 |" in rows[1] and "| last.pt | 1 |" in rows[2]
    note = pretrain.recipe_note(prov)
    assert "93 min of training in all" in note and note.count("`pretrain.py --out") == 3
    # an exported checkpoint carries its provenance: it is read, not rebuilt from a run folder
    exported = tmp_path / "exported.pt"
    torch.save({"step": 1, "model": {}, "provenance": {"command": "x", "step": 7}}, exported)
    assert pretrain.provenance_of(exported) == {"command": "x", "step": 7}
    assert pretrain.recipe_note({"train_set": []}) == pretrain.BASE_NOTE  # random init: the base recipe


def test_a_soup_averages_the_runs_and_names_its_ingredients(tmp_path: Path) -> None:
    import pytest

    from patchrecon.errors import PatchreconError

    base = _run(tmp_path, "base", 2790, 72.0, ["train.height=128"])
    runs = []
    for name, value, minutes in (("a", 1.0, 10.0), ("b", 3.0, 12.0)):
        sets = ["train.height=128", f"train.init_weights={base}", f"train.lr={value}"]
        _run(tmp_path, name, 200, minutes, sets, teacher=str(base))
        ckpt = torch.load(tmp_path / name / "checkpoints" / "last.pt", weights_only=False)
        ckpt["model"] = {"w": torch.full((2, 2), value), "n": torch.tensor(7)}
        torch.save(ckpt, tmp_path / name / "checkpoints" / "last.pt")
        runs.append(tmp_path / name)
    out = pretrain.soup(runs, tmp_path / "soup", "pretrain.py --soup a b")
    merged = torch.load(out, weights_only=False)
    assert torch.equal(merged["model"]["w"], torch.full((2, 2), 2.0)) and int(merged["model"]["n"]) == 7
    assert merged["step"] == 400 and merged["elapsed_s"] == 22 * 60
    prov = pretrain.provenance_of(out)
    assert [g["step"] for g in pretrain.lineage(prov)] == [2790, 400]  # the start, then the soup
    note = pretrain.recipe_note(prov)
    assert "mean of the weights of 2 runs" in note and "train.lr=1.0" in note and "train.lr=3.0" in note
    assert "94 min of training in all" in note
    other = _run(tmp_path, "c", 200, 5.0, ["train.height=128"])  # from random init: not a fine-tune of base
    with pytest.raises(PatchreconError, match="one start"):
        pretrain.soup([runs[0], other.parent.parent], tmp_path / "bad", "x")


def test_the_card_appends_its_sections_in_order_and_refuses_a_missing_one(tmp_path: Path) -> None:
    import pytest

    from patchrecon.errors import PatchreconError

    weights = tmp_path / "w" / "default.pt"
    weights.parent.mkdir()
    torch.save({"model": {"a": torch.zeros(3, 4)}, "model_conf": {"backbone": "casmvsnet"},
                "provenance": {"command": "pretrain.py --out x", "step": 5}}, weights)
    held, abl = tmp_path / "heldout.md", tmp_path / "ablation.md"
    held.write_text("## Held-out\n\n| a |\n")
    abl.write_text("## Ablation\n\n| b |\n")
    text = pretrain.write_card(weights, [held, abl]).read_text()
    assert "| parameters | 12 (" in text and "`pretrain.py --out x`" in text
    assert text.index("## Held-out") < text.index("## Ablation")
    with pytest.raises(PatchreconError, match="missing.md does not exist"):
        pretrain.write_card(weights, [held, tmp_path / "missing.md"])


def test_a_start_share_interpolates_the_fine_tune_towards_its_start(tmp_path: Path) -> None:
    import pytest

    from patchrecon.errors import PatchreconError

    base = _run(tmp_path, "base", 2790, 72.0, ["train.height=128"])
    torch.save({"step": 2790, "model": {"w": torch.zeros(2, 2), "n": torch.tensor(3)}}, base)
    _run(tmp_path, "ft", 200, 8.0, ["train.height=128", f"train.init_weights={base}"], teacher=str(base),
         parent=pretrain.provenance_of(base))  # as a real run records its start when it begins
    ckpt = torch.load(tmp_path / "ft" / "checkpoints" / "last.pt", weights_only=False)
    ckpt["model"] = {"w": torch.full((2, 2), 4.0), "n": torch.tensor(7)}
    torch.save(ckpt, tmp_path / "ft" / "checkpoints" / "last.pt")
    (tmp_path / "ft" / "train_log.csv").write_text("step,pseudo,total\n1,0.5,2.0\n2,0.25,1.0\n")
    out = pretrain.soup([tmp_path / "ft"], tmp_path / "wise", "pretrain.py --soup ft --start-share 0.25",
                        start_share=0.25)
    merged = torch.load(out, weights_only=False)
    assert torch.allclose(merged["model"]["w"], torch.full((2, 2), 3.0))  # 0.25 · 0 + 0.75 · 4
    assert int(merged["model"]["n"]) == 7 and merged["step"] == 200  # integers: the fine-tune's
    note = pretrain.recipe_note(pretrain.provenance_of(out))
    assert "0.25 × the weights of its start `last.pt` + 0.75 × the mean of 1 run" in note
    exported = pretrain.export(tmp_path / "wise", tmp_path / "card" / "default.pt")
    card = pretrain.write_card(exported).read_text()  # the soup trained nothing: its ingredient's terms
    assert "| final total loss of the soup's first ingredient (mean of last 50 steps) | 1.5 |" in card
    assert "| pseudo | 0.375 |" in card
    with pytest.raises(PatchreconError, match="two or more runs"):
        pretrain.soup([tmp_path / "ft"], tmp_path / "bad", "x")  # one run without a start share
    with pytest.raises(PatchreconError, match=r"in \[0, 1\)"):
        pretrain.soup([tmp_path / "ft"], tmp_path / "bad", "x", start_share=1.0)
    torch.save({"step": 1, "model": {"w": torch.ones(2, 2), "n": torch.tensor(3)}}, base)  # start replaced
    with pytest.raises(PatchreconError, match="no longer the weights the runs started from"):
        pretrain.soup([tmp_path / "ft"], tmp_path / "bad", "x", start_share=0.25)


def test_training_seeds_add_scenes_and_held_out_seeds_are_refused(tmp_path: Path, monkeypatch) -> None:
    import pytest

    made = []
    def workspace(root, preset, seed, *_):
        made.append((preset, seed))
        return root, root / f"ws_{preset}_{seed}"

    monkeypatch.setattr(pretrain, "synthetic_workspace", workspace)
    out = pretrain.synthetic_scenes(tmp_path, 8, 64, 48, presets=("rich", "weak"), seeds=(11, 12, 13))
    assert len(out) == 6 and made == [(p, s) for p in ("rich", "weak") for s in (11, 12, 13)]
    for seed in (931, 991, 901):
        with pytest.raises(SystemExit, match=f"seeds \\[{seed}\\] are held-out"):
            pretrain.main(["--out", str(tmp_path / "r"), "--seeds", "11", str(seed)])
    assert not (tmp_path / "r").exists()
