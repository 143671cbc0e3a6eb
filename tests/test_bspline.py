"""The ``simpleitk-bspline`` baseline: B-spline transform, Mattes MI, LBFGSB."""

import sys

import numpy as np
import pytest

import jacreg
from jacreg.errors import MissingExtraError, RunError
from jacreg.methods.baselines import bspline_flow, warp

pytest.importorskip("SimpleITK")

SHIFT = (1.5, -1.0)  # (dx, dy) of the matching's content, px


def scene(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth 48 px image of Gaussian blobs of different sizes and contrasts, on [0, 1]."""
    table = [(15, 16, 4.5, 0.9), (32, 20, 6.0, 0.7), (20, 33, 4.0, 0.8), (35, 35, 5.0, 0.5)]
    total = sum(a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
                for cx, cy, s, a in table)
    return np.clip(total, 0.0, 1.0)


@pytest.fixture(scope="module")
def inverted_pair():
    """``reference(x) = 1 - matching(x + SHIFT)``: a translated pair of inverted contrast."""
    y, x = np.mgrid[0:48, 0:48].astype(float)
    reference = scene(x, y)
    matching = 1.0 - scene(x - SHIFT[0], y - SHIFT[1])
    truth = np.broadcast_to(np.array(SHIFT, np.float32), (48, 48, 2)).copy()
    return reference, matching, truth


def test_bspline_recovers_a_translation_across_inverted_contrast(inverted_pair):
    reference, matching, truth = inverted_pair
    result = jacreg.register(reference, matching, {"method": "simpleitk-bspline"},
                             ground_truth=truth)
    assert result.metrics["method"] == "simpleitk-bspline"
    assert result.metrics["epe_ratio"] < 0.3
    assert result.metrics["fold_fraction"] == 0.0


def test_bspline_warped_is_the_matching_carried_by_its_field(inverted_pair):
    reference, matching, _ = inverted_pair
    result = jacreg.register(reference, matching, {"method": "simpleitk-bspline"})
    np.testing.assert_allclose(result.warped, warp(matching, result.field), atol=1e-6)
    np.testing.assert_allclose(result.warp(matching), result.warped, atol=1e-6)
    # and the carried matching image lines up with the reference (in inverted contrast)
    interior = (slice(6, 42), slice(6, 42))
    before = np.abs((1.0 - matching) - reference)[interior].mean()
    after = np.abs((1.0 - result.warped) - reference)[interior].mean()
    assert after < 0.3 * before


def test_bspline_is_deterministic(inverted_pair):
    reference, matching, _ = inverted_pair
    first = bspline_flow(reference, matching)
    second = bspline_flow(reference, matching)
    # all pixels, no random sampling: equal up to the rounding of ITK's multi-threaded sums
    np.testing.assert_allclose(first.field, second.field, rtol=0, atol=1e-4)
    assert first.iterations > 0


def test_bspline_without_simpleitk_names_the_extra(monkeypatch, inverted_pair):
    monkeypatch.setitem(sys.modules, "SimpleITK", None)
    reference, matching, _ = inverted_pair
    with pytest.raises(MissingExtraError, match=r"simpleitk-bspline needs SimpleITK: "
                                                r"pip install 'jacreg\[baselines\]'"):
        jacreg.register(reference, matching, {"method": "simpleitk-bspline"})


def test_bspline_failure_is_one_line_run_error(monkeypatch, inverted_pair):
    import SimpleITK as sitk

    def fails(self, fixed, moving):
        raise RuntimeError("Exception thrown in SimpleITK ImageRegistrationMethod_Execute: "
                           "/x/itkMetric.hxx:307:\nITK ERROR: MattesMetricv4(0x55cf): All "
                           "samples map outside moving image buffer.")

    monkeypatch.setattr(sitk.ImageRegistrationMethod, "Execute", fails)
    reference, matching, _ = inverted_pair
    with pytest.raises(RunError, match=r"^method simpleitk-bspline failed: All samples map "
                                       r"outside moving image buffer\.$"):
        bspline_flow(reference, matching)


def test_bspline_displacement_stays_within_its_bound():
    """Coefficients bounded by a quarter of the side bound every displacement (12 px here)."""
    y, x = np.mgrid[0:48, 0:48].astype(float)
    blob = lambda cx: np.exp(-((x - cx) ** 2 + (y - 24) ** 2) / (2 * 9.0**2))  # noqa: E731
    field = bspline_flow(blob(16), blob(34)).field  # the content moved 18 px: beyond reach
    assert np.abs(field).max() <= 0.25 * 48 + 1e-4
    assert field[24, 16, 0] > 0.9 * 0.25 * 48  # it went as far as it may (18 px unbounded)
