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
    conf = build_config("default", None, ["selfsup.lr=5e-5", "train.lr=1E3", "fusion.conf_threshold=-.5e-1"])
    assert (conf.selfsup.lr, conf.train.lr, conf.fusion.conf_threshold) == (5e-5, 1000.0, -0.05)
    with pytest.raises(PatchreconError, match="must be float"):
        build_config("default", None, ["selfsup.lr=5e-5x"])
    with pytest.raises(PatchreconError, match="must be int"):
        build_config("default", None, ["selfsup.steps=5e1"])
