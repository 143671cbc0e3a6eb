"""Baselines beside the method: field convention, result completeness, `jacreg run`."""

import functools
import json
import sys

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import jacreg
from jacreg.cli import main
from jacreg.core.mesh import identity_positions
from jacreg.core.metrics import endpoint_error
from jacreg.errors import MissingExtraError, RunError
from jacreg.methods import METHODS, baselines
from jacreg.methods.baselines import SOLVERS, Flow, invert_field, pyramid_levels, warp

from .conftest import sample_paths

SHIFT = (1.6, -1.2)  # (dx, dy), 2 px long


def blobs(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth 64x64 test image: a sum of Gaussian blobs, on [0, ~1]."""
    table = [(20, 22, 6.0, 0.9), (42, 28, 8.0, 0.7), (28, 44, 5.0, 0.8), (48, 48, 7.0, 0.6)]
    return sum(a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s)) for cx, cy, s, a in table)


@pytest.fixture(scope="module")
def shifted_pair():
    """``reference(x) = matching(x + SHIFT)``, rendered analytically, and its field."""
    y, x = np.mgrid[0:64, 0:64].astype(float)
    reference = blobs(x, y)
    matching = blobs(x - SHIFT[0], y - SHIFT[1])
    truth = np.broadcast_to(np.array(SHIFT), (64, 64, 2)).copy()
    return reference, matching, truth


def needs(method: str) -> None:
    if method.startswith("simpleitk-"):
        pytest.importorskip("SimpleITK")


@pytest.mark.parametrize("method", list(SOLVERS))
def test_baseline_recovers_a_translation(method, shifted_pair):
    needs(method)
    reference, matching, truth = shifted_pair
    flow = SOLVERS[method](reference, matching)
    assert flow.field.shape == (64, 64, 2) and flow.field.dtype == np.float32
    assert endpoint_error(flow.field, truth) < 0.3
    # the convention: remapping the matching by the field gives back the reference
    interior = (slice(8, 56), slice(8, 56))
    after = np.abs(warp(matching, flow.field) - reference)[interior].mean()
    before = np.abs(matching - reference)[interior].mean()
    assert after < 0.15 * before


@pytest.mark.parametrize("method", list(SOLVERS))
def test_register_returns_a_complete_result(method, shifted_pair):
    needs(method)
    reference, matching, truth = shifted_pair
    # prealign none: the method's own result (its mesh in the matching frame), not composed
    result = jacreg.register(reference, matching, {"method": method, "prealign": "none"},
                             ground_truth=truth)
    assert result.field.dtype == np.float32 and result.field.shape == (64, 64, 2)
    assert result.rendering.covered.all()
    assert result.decomposition_first is None
    assert [c.stop_reason for c in result.cycles] == [method]
    assert [row["iteration"] for row in result.history] == [0, 1]
    assert result.history[1]["sad"] < result.history[0]["sad"]
    metrics = result.metrics
    assert metrics["method"] == method
    assert metrics["epe_mean"] < 0.3 and metrics["epe_ratio"] < 0.15
    assert metrics["optimize_time_s"] == result.cycles[0].optimize_time_s
    assert metrics["fold_fraction"] == 0.0
    # the mesh is the forward map: each node lands where the field points back to it
    moved = result.final - result.original
    assert np.linalg.norm(moved + np.array(SHIFT), axis=-1)[8:56, 8:56].mean() < 0.3


def test_invert_field_of_a_smooth_map():
    y, x = np.mgrid[0:48, 0:48].astype(np.float32)
    field = np.stack([1.5 * np.sin(x / 7.0), 1.0 * np.cos(y / 9.0)], axis=-1).astype(np.float32)
    positions = invert_field(field)
    landed = cv2.remap(field, positions[..., 0], positions[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    # cv2.remap quantises bilinear weights to 1/32 px, hence the tolerance
    assert np.abs(positions + landed - identity_positions((48, 48)))[4:-4, 4:-4].max() < 0.02


def test_pyramid_levels():
    assert pyramid_levels((32, 32), 16, 5) == 2
    assert pyramid_levels((256, 200), 16, 5) == 4
    assert pyramid_levels((8, 8), 16, 5) == 1
    assert pyramid_levels((4096, 4096), 16, 5) == 5


def test_demons_without_simpleitk_names_the_extra(monkeypatch, shifted_pair):
    monkeypatch.setitem(sys.modules, "SimpleITK", None)
    reference, matching, _ = shifted_pair
    with pytest.raises(MissingExtraError, match=r"pip install 'jacreg\[baselines\]'"):
        jacreg.register(reference, matching, {"method": "simpleitk-demons"})


def test_non_finite_field_is_a_run_error(monkeypatch, shifted_pair):
    def broken(reference, matching):
        return Flow(np.full((*reference.shape, 2), np.nan, dtype=np.float32), 0, 0.0)

    monkeypatch.setitem(METHODS, "opencv-dis", functools.partial(baselines.register_flow, broken))
    reference, matching, _ = shifted_pair
    with pytest.raises(RunError, match="NaN or infinite"):
        jacreg.register(reference, matching, {"method": "opencv-dis"})


def test_jacreg_run_with_a_baseline(write_config, tmp_path):
    config = write_config({**sample_paths("translation"), "method": "opencv-dis"})
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["run", str(config), "-o", str(out), "-q"])
    assert result.exit_code == 0, result.output
    names = {p.name for p in out.iterdir()}
    assert {"warped.png", "nodes.npz", "metrics.json", "grid.png", "sad.png", "sad.csv"} <= names
    assert "jacobian.png" not in names
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"epe_mean", "epe_identity", "epe_ratio"} <= set(metrics)
    assert metrics["method"] == "opencv-dis" and metrics["epe_ratio"] < 0.5
    with np.load(out / "nodes.npz") as nodes:
        assert nodes["field"].shape == (32, 32, 2)
        assert nodes["region_labels"].shape[0] == 0
