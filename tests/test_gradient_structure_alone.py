"""GRADIENT_STRUCTURE_ALONE: the gradient-structure cost registering with no intensity term."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import jacreg
from jacreg.core.modality import GRADIENT_STRUCTURE_ALONE, GRADIENT_STRUCTURE_BLUR
from jacreg.schema import OptimizeConfig

SAMPLES = Path(__file__).parents[1] / "samples"
ENTRIES = [e for e in json.loads((SAMPLES / "manifest.json").read_text()) if e.get("field")]

#: The named setting as run settings, with short cycles (the 32 px pairs move by ~2 px).
SETTING = {**{f"optimize.{key}": value for key, value in GRADIENT_STRUCTURE_ALONE.items()},
           "preprocess.blur.count": GRADIENT_STRUCTURE_BLUR, "stop.max_iterations": 150}


def _sample(size, pair):
    """``(reference, matching, field)`` of a bundled pair, images on [0, 1]."""
    entry = next(e for e in ENTRIES if e["size"] == size and e["pair"] == pair)
    images = (cv2.imread(str(SAMPLES / entry[k]), 0) / 255.0 for k in ("reference", "matching"))
    return (*images, np.load(SAMPLES / entry["field"]))


def test_the_setting_has_no_intensity_term_and_valid_keys():
    """An honest intensity-free setting: weight exactly 0, no mi/ncc state, keys that exist."""
    assert GRADIENT_STRUCTURE_ALONE["intensity_weight"] == 0.0
    assert GRADIENT_STRUCTURE_ALONE["similarity"] == "ssd"
    OptimizeConfig.model_validate(GRADIENT_STRUCTURE_ALONE)
    assert set(GRADIENT_STRUCTURE_ALONE) <= set(OptimizeConfig.model_fields)


@pytest.mark.slow
def test_the_cost_alone_beats_the_former_unit_step_defaults_without_intensity_term():
    """32 px phantom rotated by 10 degrees: well below not moving, and below the old row's.

    Measured 0.068 against the old defaults (unit steps of 0.25 px) with the weight set
    to 0 (0.088); the bound leaves room for platform rounding, not for the old setting.
    (The defaults' percentile steps with the weight 0 reach 0.067 on this pair.)
    """
    reference, matching, field = _sample(32, "phantom_rot10")
    alone = jacreg.register(reference, matching, SETTING, ground_truth=field)
    plain = jacreg.register(reference, matching, {"optimize.similarity": "ssd",
                                                  "optimize.intensity_weight": 0.0,
                                                  "optimize.step_scale": "unit",
                                                  "optimize.step": 0.25},
                            ground_truth=field)
    assert alone.metrics["similarity_used"] == "none"
    assert alone.metrics["epe_ratio"] < 0.08 < plain.metrics["epe_ratio"]


@pytest.mark.slow
def test_an_inverted_matching_image_registers_as_the_original():
    """Sign invariance end to end: the nodes end where they end for the original image.

    No pre-alignment (its guard is a separate judgement), short cycles. Inversion
    changes the blurred images by rounding only, so the meshes agree to far below a
    pixel. (A contrast scale ``a M`` would not: the regularizer's information weight
    ``|gM| / |d|`` grows with ``a``.)
    """
    reference, matching, field = _sample(32, "translation")
    settings = {**SETTING, "prealign": "none", "preprocess.blur.count": 4,
                "multiscale.step": 2, "stop.max_iterations": 40}
    original = jacreg.register(reference, matching, settings, ground_truth=field)
    inverted = jacreg.register(reference, 1.0 - matching, settings, ground_truth=field)
    assert original.metrics["epe_ratio"] < 0.5
    np.testing.assert_allclose(inverted.final, original.final, atol=1e-3)
