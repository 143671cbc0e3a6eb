"""``jacreg run --reference A --matching B``: a run without a config file."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from jacreg.cli import main

from .conftest import sample_paths

#: --set items that keep the 32 px runs short.
FAST_SETS = ["--set", "preprocess.blur.count=4", "--set", "stop.max_iterations=20",
             "--set", "output.pictures=none"]


def test_pair_run_equals_the_run_of_a_two_key_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    paths = sample_paths("translation")
    shutil.copy(paths["reference"], "ref.png")
    shutil.copy(paths["matching"], "moved.png")
    runner = CliRunner()
    result = runner.invoke(main, ["run", "--reference", "ref.png", "--matching", "moved.png",
                                  "-q", *FAST_SETS])
    assert result.exit_code == 0, result.output
    pair = tmp_path / "out" / "moved"  # default: out/<matching stem>
    written = yaml.safe_load((pair / "config.yaml").read_text(encoding="utf-8"))
    assert written["reference"] == str(tmp_path / "ref.png")  # absolute, so it repeats
    (tmp_path / "two.yaml").write_text("reference: ref.png\nmatching: moved.png\n",
                                       encoding="utf-8")
    result = runner.invoke(main, ["run", "two.yaml", "-o", "from_file", "-q", *FAST_SETS])
    assert result.exit_code == 0, result.output
    assert yaml.safe_load((tmp_path / "from_file" / "config.yaml").read_text()) == written
    with np.load(pair / "nodes.npz") as a, np.load(tmp_path / "from_file" / "nodes.npz") as b:
        np.testing.assert_array_equal(a["field"], b["field"])
    # the written config.yaml repeats the run
    result = runner.invoke(main, ["run", str(pair / "config.yaml"), "-o", "again", "-q"])
    assert result.exit_code == 0, result.output
    with np.load(pair / "nodes.npz") as a, np.load(tmp_path / "again" / "nodes.npz") as b:
        np.testing.assert_array_equal(a["field"], b["field"])


@pytest.mark.parametrize("args, message", [
    ([], "give a CONFIG file, or both --reference and --matching"),
    (["--reference", "a.png"], "give a CONFIG file, or both --reference and --matching"),
    (["--matching", "b.png"], "give a CONFIG file, or both --reference and --matching"),
    (["c.yaml", "--reference", "a.png", "--matching", "b.png"],
     "give either CONFIG or --reference and --matching, not both"),
])
def test_exactly_one_of_config_or_the_pair(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, ["run", *args])
    assert result.exit_code == 2
    assert result.output == f"jacreg: error: {message}\n"
    assert not list(tmp_path.iterdir())


def test_missing_pair_image_is_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, ["run", "--reference", "a.png", "--matching", "b.png"])
    assert result.exit_code == 2
    assert result.output.startswith("jacreg: error: ") and result.output.count("\n") == 1
    assert "a.png" in result.output
    assert not list(tmp_path.iterdir())
