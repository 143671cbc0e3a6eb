"""The fixes of the thesis's failure modes (METHOD section 9) and the chosen defaults."""

import json

import numpy as np
import pytest

import jacreg
from jacreg.io import read_image

from .conftest import SAMPLES


def _plateau_pair():
    """Reference: a vertical edge between two plateaus. Matching: a diagonal edge."""
    y, x = np.mgrid[0:32, 0:32].astype(float)
    reference = 0.2 + 0.6 / (1 + np.exp(-(x - 16) / 1.0))
    matching = 0.2 + 0.6 / (1 + np.exp(-((x - 16) + (y - 16)) / 1.4))
    return reference, matching


def _share_on_plateau(objective: str) -> float:
    reference, matching = _plateau_pair()
    result = jacreg.register(reference, matching, {
        "preset": "thesis", "optimize.objective": objective,
        "multiscale.enabled": False, "preprocess.blur.count": 0,
    })
    ref_y, ref_x = np.gradient(reference)
    plateau = np.hypot(ref_x, ref_y) < 1e-3
    mat_y, mat_x = np.gradient(matching)
    edge_nodes = np.hypot(mat_x, mat_y) > 0.05
    end = np.clip(np.rint(result.final[edge_nodes]).astype(int), 0, 31)
    return float(plateau[end[:, 1], end[:, 0]].mean())


def test_thesis_objective_pulls_edge_nodes_onto_the_plateau():
    assert _share_on_plateau("determinant") > 0.9


def test_ngf_cost_keeps_edge_nodes_off_the_plateau():
    assert _share_on_plateau("ngf") < 0.05


def test_nodes_stay_near_the_image():
    reference, matching = _plateau_pair()
    result = jacreg.register(reference, matching, {"preset": "thesis",
                                                   "optimize.objective": "normalized-determinant",
                                                   "optimize.keep_inside": True})
    # within the margin of a tenth of the side (3.2 px here)
    assert result.final.min() >= -3.2 and result.final.max() <= 31 + 3.2


def test_adaptive_step_shrinks_reversing_nodes():
    from jacreg.core.optimizer import adapt_lengths

    lengths = np.full((1, 3), 0.4, np.float32)
    step = np.array([[[1, 0], [1, 0], [0, 0]]], np.float32)
    previous = np.array([[[-1, 0], [1, 0], [1, 0]]], np.float32)
    out = adapt_lengths(lengths, step, previous, h_max=0.45)
    np.testing.assert_allclose(out[0], [0.2, 0.45, 0.4])


# the multi-modal pairs (another contrast) are not registered by the defaults' SSD term:
# README "Multi-modal registration"; tests/test_similarity.py covers them
MULTI_MODAL = {e["pair"] for e in json.loads((SAMPLES / "manifest.json").read_text())
               if e.get("modality") == "multi"}
GROUND_TRUTH = sorted(p.parent for p in SAMPLES.glob("*/*/field.npy")
                      if p.parts[-3] in {"32", "64", "128"} and p.parts[-2] not in MULTI_MODAL)
#: The 128 px pairs take about 1.5 s each: part of make test, not of make test-fast.
#: So do the real-image pairs (from 64 px up; about 1.8 s each at 64 px).
REAL_IMAGE_PAIRS = {"mri_elastic", "histology_elastic"}
GROUND_TRUTH_MARKED = [pytest.param(f, marks=pytest.mark.slow)
                       if f.parts[-2] == "128" or f.parts[-1] in REAL_IMAGE_PAIRS else f
                       for f in GROUND_TRUTH]


@pytest.mark.parametrize("folder", GROUND_TRUTH_MARKED,
                         ids=lambda p: f"{p.parts[-2]}-{p.parts[-1]}")
def test_defaults_beat_the_identity_without_folds(folder):
    reference = read_image(folder / "reference.png")
    matching = read_image(folder / "matching.png")
    result = jacreg.register(reference, matching, ground_truth=np.load(folder / "field.npy"))
    assert result.metrics["epe_mean"] < result.metrics["epe_identity"]
    assert result.metrics["fold_fraction"] == 0.0


@pytest.mark.parametrize("folder", [pytest.param(f, marks=pytest.mark.slow)
                                    if f.parts[-1] in REAL_IMAGE_PAIRS else f
                                    for f in GROUND_TRUTH if f.parts[-2] in {"32", "64"}],
                         ids=lambda p: f"{p.parts[-2]}-{p.parts[-1]}")
def test_smoothing_regularizer_alone_leaves_no_fold(folder):
    # the fold guard off: coherence comes from the Gaussian regularizer itself
    reference = read_image(folder / "reference.png")
    matching = read_image(folder / "matching.png")
    result = jacreg.register(reference, matching, {"optimize.fold_guard": False})
    assert result.metrics["fold_fraction"] == 0.0
