"""``config_used.yaml``: the config as it ran, with what ``auto`` chose for the pair."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from jacreg.cli import main
from jacreg.config import config_changes, resolve
from jacreg.core.modality import TWO_CONTRASTS, TWO_CONTRASTS_BLUR

from .conftest import sample_paths

#: --set items that keep the 32 px runs short (the blur count left to auto on purpose).
SHORT = ["--set", "stop.max_iterations=8", "--set", "output.pictures=none",
         "--set", "output.report=false"]


def _run(runner: CliRunner, config: str, folder: str) -> None:
    result = runner.invoke(main, ["run", config, "-o", folder, "-q", *SHORT])
    assert result.exit_code == 0, result.output


def _yaml(path) -> dict:
    return yaml.safe_load(path.read_text(encoding="utf-8"))


def test_config_changes_lists_only_the_keys_that_differ():
    given = resolve({})
    used = resolve({"optimize": {"similarity": "mi", "step": 0.4}})
    assert config_changes(given, used) == [f"optimize.step: {given.optimize.step} -> 0.4",
                                           "optimize.similarity: auto -> mi"]
    assert config_changes(given, given) == []


@pytest.mark.slow
def test_two_contrast_run_records_auto_choices_and_they_repeat_the_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    paths = sample_paths("elastic_inverted")
    (tmp_path / "run.yaml").write_text(
        f"reference: {paths['reference']}\nmatching: {paths['matching']}\n", encoding="utf-8")
    runner = CliRunner()
    _run(runner, "run.yaml", "first")
    given, used = _yaml(tmp_path / "first" / "config.yaml"), _yaml(
        tmp_path / "first" / "config_used.yaml")
    assert given["optimize"]["similarity"] == "auto"  # the run's own config, as given
    assert given["preprocess"]["blur"]["count"] == 64
    assert used["optimize"]["similarity"] == TWO_CONTRASTS["similarity"]
    assert used["optimize"]["objective"] == TWO_CONTRASTS["objective"]
    assert used["preprocess"]["blur"]["count"] == TWO_CONTRASTS_BLUR
    assert used["prealign"] != "auto"  # the model the guard kept
    log = (tmp_path / "first" / "run.log").read_text(encoding="utf-8")
    assert "similarity auto: two contrasts" in log and "optimize.similarity: auto -> mi" in log
    # the recorded settings are concrete: run again from them, the same mesh
    _run(runner, "first/config_used.yaml", "again")
    with np.load(tmp_path / "first" / "nodes.npz") as a, \
            np.load(tmp_path / "again" / "nodes.npz") as b:
        np.testing.assert_array_equal(a["final"], b["final"])


def test_one_contrast_run_records_ssd_and_the_kept_prealign(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    paths = sample_paths("phantom_rot10")
    (tmp_path / "run.yaml").write_text(
        f"reference: {paths['reference']}\nmatching: {paths['matching']}\n", encoding="utf-8")
    _run(CliRunner(), "run.yaml", "out")
    used = _yaml(tmp_path / "out" / "config_used.yaml")
    assert used["optimize"]["similarity"] == "ssd"
    assert used["preprocess"]["blur"]["count"] == 64  # auto changes no other key here
    metrics = yaml.safe_load((tmp_path / "out" / "metrics.json").read_text(encoding="utf-8"))
    assert used["prealign"] == metrics["prealign_kept"]


def test_report_section_lists_what_auto_changed(tmp_path):
    from jacreg.config import dump_yaml, to_dict
    from jacreg.report.run_page import _auto_choices

    given = resolve({})
    used_path = tmp_path / "config_used.yaml"
    used_path.write_text(dump_yaml(resolve({"optimize": {"similarity": "ssd"}})), encoding="utf-8")
    assert "optimize.similarity: auto -&gt; ssd" in _auto_choices(to_dict(given), used_path)
    used_path.write_text(dump_yaml(given), encoding="utf-8")
    assert "nothing: the config ran as given" in _auto_choices(to_dict(given), used_path)
    assert "missing" in _auto_choices(to_dict(given), tmp_path / "absent.yaml")
