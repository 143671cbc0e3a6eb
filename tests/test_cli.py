"""The command line: outputs of `jacreg run`, and one-line errors with exit 2."""

import json

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from jacreg.cli import main

from .conftest import FAST, sample_paths

OUTPUTS = {
    "config.yaml", "warped.png", "reference.png", "matching.png", "grid.png", "difference.png",
    "checkerboard.png", "jacobian.png", "regions.png", "sad.csv", "sad.png", "nodes.npz",
    "metrics.json", "run.log",
}
METRIC_KEYS = {
    "sad_initial", "sad_final", "ncc_before", "ncc_after", "mse_before", "mse_after",
    "fold_fraction", "iterations", "wall_time_s", "optimize_time_s", "jacreg_version",
}


@pytest.fixture
def runner():
    return CliRunner()


def _config(write_config, **extra):
    return write_config({**sample_paths("phantom_rot05"), **FAST, **extra})


def test_run_writes_every_output(runner, write_config, tmp_path):
    out = tmp_path / "out"
    result = runner.invoke(main, ["run", str(_config(write_config)), "-o", str(out), "-q"])
    assert result.exit_code == 0, result.output
    assert OUTPUTS <= {p.name for p in out.iterdir()}
    metrics = json.loads((out / "metrics.json").read_text())
    assert METRIC_KEYS <= set(metrics)
    assert {"epe_mean", "epe_identity", "epe_ratio"} <= set(metrics)
    assert metrics["iterations"] == sum(c["iterations"] for c in metrics["cycles"])
    nodes = np.load(out / "nodes.npz")
    assert nodes["original"].shape == nodes["final"].shape == nodes["field"].shape == (32, 32, 2)
    header = (out / "sad.csv").read_text().splitlines()[0].split(",")
    assert header[:7] == ["cycle", "blur", "iteration", "total_iteration", "sad", "md", "mad"]
    assert {"regions", "crossings"} <= set(header)
    resolved = yaml.safe_load((out / "config.yaml").read_text())
    assert resolved["preprocess"]["blur"]["count"] == 4


@pytest.mark.slow
def test_field_in_nodes_reproduces_warped(runner, write_config, tmp_path):
    out = tmp_path / "out"
    runner.invoke(main, ["run", str(_config(write_config)), "-o", str(out), "-q"])
    nodes = np.load(out / "nodes.npz")
    matching = cv2.imread(sample_paths("phantom_rot05")["matching"], 0).astype(np.float32)
    warped = cv2.imread(str(out / "warped.png"), 0).astype(np.float32)
    gy, gx = np.mgrid[0:32, 0:32].astype(np.float32)
    field = nodes["field"]
    remapped = cv2.remap(matching, gx + field[..., 0], gy + field[..., 1], cv2.INTER_LINEAR)
    covered = nodes["covered"]
    assert np.abs(remapped - warped)[covered].mean() < 8.0  # gray levels, interpolation only


@pytest.mark.slow
def test_existing_folder_is_refused_without_force(runner, write_config, tmp_path):
    out = tmp_path / "out"
    cfg = str(_config(write_config))
    assert runner.invoke(main, ["run", cfg, "-o", str(out), "-q"]).exit_code == 0
    again = runner.invoke(main, ["run", cfg, "-o", str(out), "-q"])
    assert again.exit_code == 2
    assert "output folder exists" in again.output and "--force" in again.output
    forced = runner.invoke(main, ["run", cfg, "-o", str(out), "-q", "--force"])
    assert forced.exit_code == 0


@pytest.mark.slow
def test_rerun_from_the_output_folder_alone(runner, write_config, tmp_path):
    out = tmp_path / "out"
    runner.invoke(main, ["run", str(_config(write_config)), "-o", str(out), "-q"])
    again = runner.invoke(main, ["run", str(out / "config.yaml"), "-o", str(tmp_path / "b"), "-q"])
    assert again.exit_code == 0, again.output
    first = json.loads((out / "metrics.json").read_text())
    second = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert first["sad_final"] == second["sad_final"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"optimize": {"stpe": 0.5}}, "unknown config key 'optimize.stpe' (did you mean"),
        ({"optimize": {"step": -2}}, "config key 'optimize.step'"),
        ({"matching": "missing.png"}, "matching image not found"),
        ({"reference": str(sample_paths("phantom_rot05", 64)["reference"])}, "differ in size"),
    ],
)
def test_bad_input_exits_2_with_one_line(runner, write_config, tmp_path, change, message):
    cfg = write_config({**sample_paths("phantom_rot05"), **FAST, **change})
    result = runner.invoke(main, ["run", str(cfg), "-o", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 2
    assert message in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert "Traceback" not in result.output
    assert not (tmp_path / "out").exists()


def test_bad_set_and_missing_config(runner, write_config, tmp_path):
    cfg = str(_config(write_config))
    bad = runner.invoke(main, ["run", cfg, "--set", "mode=diagonal", "-q"])
    assert bad.exit_code == 2 and "config key 'mode'" in bad.output
    missing = runner.invoke(main, ["run", str(tmp_path / "none.yaml")])
    assert missing.exit_code == 2 and "config file not found" in missing.output


def test_validate_prints_the_resolved_config(runner, write_config):
    result = runner.invoke(main, ["validate", str(_config(write_config)),
                                  "--set", "preset=thesis"])
    assert result.exit_code == 0
    resolved = yaml.safe_load(result.output)
    assert resolved["optimize"]["fold_guard"] is False
    assert resolved["stop"]["patience"] == 10


@pytest.mark.slow
def test_snapshots_write_a_strip_and_a_gif(runner, write_config, tmp_path):
    out = tmp_path / "out"
    cfg = _config(write_config, output={"snapshots": 10})
    assert runner.invoke(main, ["run", str(cfg), "-o", str(out), "-q"]).exit_code == 0
    assert (out / "snapshots.png").exists() and (out / "snapshots.gif").exists()
