"""CLI plumbing: help, one-line errors with non-zero exit codes, --set overrides."""

import pytest

from patchrecon.cli import main
from patchrecon.cli.app import build_config
from patchrecon.errors import PatchreconError


def test_help_lists_the_pipeline(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "run" in out


def test_run_on_missing_folder_is_one_red_line(tmp_path, capsys):
    code = main(["run", str(tmp_path / "nope"), str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "does not exist" in err[0]


def test_set_overrides_and_bad_keys():
    conf = build_config("default", None, ["fusion.conf_threshold=0.7", "model.num_depths=[16, 8, 4]"])
    assert conf.fusion.conf_threshold == 0.7 and conf.model.num_depths == (16, 8, 4)
    with pytest.raises(PatchreconError, match="unknown config key"):
        build_config("default", None, ["fusion.nope=1"])
    with pytest.raises(PatchreconError, match="key=value"):
        build_config("default", None, ["fusion.conf_threshold"])


def test_set_reads_exponents_without_a_point_as_floats():
    """YAML 1.1 reads 5e-5 (no '.') as text; a float field takes it as the number it spells."""
    conf = build_config("default", None, ["selfsup.lr=5e-5", "train.lr=1E3", "fusion.conf_threshold=.5e-1"])
    assert (conf.selfsup.lr, conf.train.lr, conf.fusion.conf_threshold) == (5e-5, 1000.0, 0.05)
    with pytest.raises(PatchreconError, match="must be float"):
        build_config("default", None, ["selfsup.lr=5e-5x"])
    with pytest.raises(PatchreconError, match="must be int"):
        build_config("default", None, ["selfsup.steps=5e1"])


def test_set_refuses_values_that_would_leave_fusion_or_depth_without_work():
    """A tolerance of 0 or less, or a confidence threshold above 1, fuses no point without a word;
    one view per depth map has no source: each is an error naming its key and what it asks."""
    for item, asked in (("fusion.max_depth_error=-1", "above 0"), ("fusion.max_reproj_error=0", "above 0"),
                        ("fusion.conf_threshold=2", "between 0 and 1"),
                        ("fusion.num_sources=0", "at least 1"), ("depth.num_views=1", "at least 2")):
        key = item.split("=")[0].split(".")[1]
        with pytest.raises(PatchreconError, match=f"config key '{key}' of .* must be {asked}"):
            build_config("default", None, [item])
    conf = build_config("default", None, ["fusion.conf_threshold=1", "fusion.conf_threshold=0",
                                          "depth.num_views=2"])
    assert (conf.fusion.conf_threshold, conf.depth.num_views) == (0.0, 2)
