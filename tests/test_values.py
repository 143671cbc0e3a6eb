"""Bad and borderline values (issue 11): fixed points, ranges, scales, divergence, errors."""

from __future__ import annotations

import numpy as np
import pytest

import jacreg
from jacreg.io import read_image

from .conftest import sample_paths

# ---------------------------------------------------------------------------
# identical images are a fixed point


@pytest.mark.parametrize("mode", ["global", "local-rigid", "local-non-rigid"])
@pytest.mark.parametrize("objective", ["determinant", "normalized-determinant", "ngf"])
@pytest.mark.parametrize("intensity", [0.0, 1000.0])
def test_identical_images_give_a_zero_field(mode, objective, intensity):
    image = read_image(sample_paths("elastic")["reference"], notify=False)
    result = jacreg.register(image, image, {
        "mode": mode, "optimize.objective": objective, "optimize.intensity_weight": intensity,
        "optimize.fold_guard": True, "optimize.regularization.fluid_sigma": 1.0,
        "preprocess.blur.count": 4, "multiscale.step": 2, "stop.max_iterations": 20,
    })
    # not a single node moves, so the warped image is the matching image itself
    assert np.array_equal(result.final, result.original)
    assert np.abs(result.field).max() == 0.0
    assert result.metrics["ncc_after"] == pytest.approx(1.0, abs=1e-12)
