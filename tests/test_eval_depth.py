"""pipelines/eval_depth.py: the paired gains of one checkpoint over another, with their standard error."""

import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("eval_depth", REPO / "pipelines" / "eval_depth.py")
eval_depth = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(eval_depth)


def test_gains_are_paired_means_with_their_standard_error_and_wins() -> None:
    base = {"s1": {"within1": 0.50, "weak_within1": None, "f2": 0.30},
            "s2": {"within1": 0.60, "weak_within1": 0.20, "f2": 0.40},
            "s3": {"within1": 0.40, "weak_within1": 0.10, "f2": 0.20}}
    new = {"s1": {"within1": 0.52, "weak_within1": None, "f2": 0.31},
           "s2": {"within1": 0.64, "weak_within1": 0.25, "f2": 0.38},
           "s3": {"within1": 0.43, "weak_within1": float("nan"), "f2": 0.20},
           "other": {"within1": 0.9, "weak_within1": 0.9, "f2": 0.9}}  # no base scene: not paired
    md = eval_depth.gains({"old": base, "new": new}, "old")
    row = next(line for line in md.splitlines() if line.startswith("| new |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    # within1: differences 0.02, 0.04, 0.03 → mean 0.03, s.d. 0.01, s.e. 0.01 / √3 = 0.0058
    assert cells[2] == "+0.0300 ± 0.0058; 3/3"
    assert cells[3] == "+0.0500 ± nan; 1/1"  # the one scene where both have weak pixels
    mean = (0.01 - 0.02 + 0.0) / 3
    assert cells[4].startswith(f"{mean:+.4f} ± ") and cells[4].endswith("; 1/3")
    se = float(cells[4].split("± ")[1].split(";")[0])
    assert se == pytest.approx(0.0153 / 3 ** 0.5, abs=1e-4)  # s.d. 0.0153
    assert not any(line.startswith("| old |") for line in md.splitlines())  # not compared with itself


def test_chained_gains_compare_each_step_with_the_one_before() -> None:
    def scenes(a: float, b: float) -> dict:
        return {"s1": {"within1": a, "weak_within1": 0.1, "f2": 0.3},
                "s2": {"within1": b, "weak_within1": 0.2, "f2": 0.4}}

    old, new, sup = scenes(0.50, 0.60), scenes(0.55, 0.63), scenes(0.56, 0.65)
    md = eval_depth.gains({"old": old, "new": new, "sup": sup})
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
            for line in md.splitlines() if line.startswith("| ") and "Δ" not in line}
    assert set(rows) == {"new", "sup"}
    assert rows["new"][1] == "old" and rows["new"][2] == "+0.0400 ± 0.0100; 2/2"  # 0.05, 0.03
    assert rows["sup"][1] == "new" and rows["sup"][2] == "+0.0150 ± 0.0050; 2/2"  # 0.01, 0.02 (not vs old)


def test_the_brief_table_keeps_only_the_means_over_all_scenes() -> None:
    res = {"a": {"ws_rich_1": {"preset": "rich", "within1": 0.6, "f2": 0.5},
                 "ws_weak_1": {"preset": "weak", "within1": 0.2, "f2": float("nan")}}}
    full = [line for line in eval_depth.table(res).splitlines() if line.startswith("| a |")]
    brief = [line for line in eval_depth.table(res, brief=True).splitlines() if line.startswith("| a |")]
    assert [line.split("|")[2].strip() for line in full] == ["rich", "weak", "all"]
    assert brief == [full[-1]]
    cells = [c.strip() for c in brief[0].strip("|").split("|")]
    assert cells[1:4] == ["all", "2", "0.4000"] and cells[-1] == "0.5000"  # NaN F@2 left out of the mean


def test_a_run_stopped_part_way_is_redone_not_scored(tmp_path: Path, monkeypatch) -> None:
    from patchrecon import depth

    ws = tmp_path / "ws_rich_931"
    (ws / "images").mkdir(parents=True)
    calls = []

    def fake_depth(dconf, mconf, target, fusion=None):
        calls.append(target.name)
        (target / "depth").mkdir(exist_ok=True)
        (target / "depth" / "000.depth.pfm").write_text("finished")

    monkeypatch.setattr(depth, "main", fake_depth)
    monkeypatch.setattr(eval_depth, "evaluate", lambda target, scene, thr: {
        "within1": float((target / "depth" / "000.depth.pfm").read_text() == "finished")})
    # a run killed inside the planes pass: the network's maps are there, the stage is not done
    stopped = tmp_path / "out" / "runs" / "w" / ws.name / "depth"
    stopped.mkdir(parents=True)
    (stopped / "000.depth.pfm").write_text("network only")
    res = eval_depth.run_weights("w", "default", [(tmp_path / "scene", ws)], tmp_path / "out", [])
    assert calls == [ws.name] and res[ws.name]["within1"] == 1.0
    res = eval_depth.run_weights("w", "default", [(tmp_path / "scene", ws)], tmp_path / "out", [])
    assert calls == [ws.name] and res[ws.name]["within1"] == 1.0  # finished: scored again, not redone


def test_a_seed_the_shipped_checkpoint_trained_on_is_refused(tmp_path: Path) -> None:
    for seed in (11, 15, 18):  # generation 3 trained on 11 … 18, the earlier ones on 11 and 12
        with pytest.raises(SystemExit):
            eval_depth.main(["--out", str(tmp_path), "--weights", "w=default", "--seeds", "931", str(seed)])
    assert not (tmp_path / "scenes").exists()
