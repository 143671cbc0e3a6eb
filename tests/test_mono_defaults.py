"""The mono-modal defaults: a light SSD term (weight 30), 0.3 px steps, damping 1e-4 (issue 14)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import jacreg
from jacreg.config import resolve
from jacreg.core.settings import StepSettings

from .conftest import sample_paths


def _sample(pair: str, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(reference, matching, field)`` of a bundled pair."""
    paths = sample_paths(pair, size)
    reference, matching = (cv2.imread(paths[key], cv2.IMREAD_GRAYSCALE)
                           for key in ("reference", "matching"))
    return reference, matching, np.load(paths["ground_truth"])


def test_the_config_and_the_core_share_the_new_values():
    optimize = resolve({}).optimize
    core = StepSettings()
    for settings in (optimize, core):
        assert (settings.intensity_weight, settings.step, settings.damping) == (30.0, 0.3, 1e-4)
    thesis = resolve({"preset": "thesis"}).optimize
    assert (thesis.intensity_weight, thesis.step) == (0.0, 0.5)  # the thesis stays exact
    assert thesis.damping == pytest.approx(1 / 255**2)


@pytest.mark.slow  # 0.3-0.6 s: two 64 px runs
@pytest.mark.parametrize(("pair", "factor"), [("histology_elastic", 0.85),
                                              ("photo_translation", 0.7)])
def test_the_light_ssd_term_beats_the_heavy_one_on_real_images(pair, factor):
    """The weight 30 against the former 30000, the rest the defaults.

    Measured: histology 0.071 against 0.092, photograph 0.019 against 0.033 (EPE
    ratio); the gain is on deformable and textured pairs (README, defaults).
    """
    reference, matching, truth = _sample(pair, 64)
    light, heavy = (jacreg.register(reference, matching, {"optimize.intensity_weight": weight},
                                    ground_truth=truth).metrics["epe_ratio"]
                    for weight in (30.0, 30000.0))
    assert light < factor * heavy
    assert light < 0.1
