"""Evaluation figures: end-point error against ground truth, MI, fold fraction, map Jacobian."""

import numpy as np
import pytest

from jacreg.core.mesh import Rendering, fold_fraction, identity_positions
from jacreg.core.metrics import (
    endpoint_error,
    entropy,
    joint_histogram,
    map_jacobian_min,
    mutual_information,
)
from jacreg.methods import as_config
from jacreg.result import CycleSummary, Registration, compute_metrics

SHAPE = (24, 20)


@pytest.fixture
def truth():
    """A smooth, non-constant ground-truth field (H, W, 2)."""
    y, x = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]].astype(float)
    return np.stack([1.5 * np.sin(x / 6.0), 0.8 * np.cos(y / 5.0) + 0.3], axis=-1)


def result_with_field(field: np.ndarray) -> Registration:
    """A hand-made result whose dense field is ``field`` (images and mesh at identity)."""
    rng = np.random.default_rng(0)
    image = rng.uniform(size=SHAPE)
    grid = identity_positions(SHAPE)
    return Registration(
        config=as_config({}), reference=image, matching=image, reference_pre=image,
        matching_pre=image, original=grid, final=grid, cycle_positions=[grid],
        cycles=[CycleSummary(0, 0, "test", 0.0)], history=[],
        rendering=Rendering(warped=image, field=field.astype(np.float32),
                            covered=np.ones(SHAPE, dtype=bool)),
        det_initial=np.zeros(SHAPE), det_final=np.zeros(SHAPE),
    )


def metrics_of(field: np.ndarray, truth: np.ndarray) -> dict:
    return compute_metrics(result_with_field(field), sad=None, cost=None, ground_truth=truth,
                           wall_time_s=0.0)


def test_zero_field_has_the_identity_epe(truth):
    metrics = metrics_of(np.zeros_like(truth), truth)
    assert metrics["epe_mean"] == pytest.approx(metrics["epe_identity"])
    assert metrics["epe_ratio"] == pytest.approx(1.0)


def test_known_field_has_zero_epe(truth):
    metrics = metrics_of(truth, truth)
    assert metrics["epe_mean"] == pytest.approx(0.0, abs=1e-6)
    assert metrics["epe_ratio"] == pytest.approx(0.0, abs=1e-6)
    assert metrics["epe_identity"] > 0


def test_endpoint_error_of_a_constant_offset_is_its_length():
    field = np.zeros((*SHAPE, 2))
    assert endpoint_error(field + [3.0, 4.0], field) == pytest.approx(5.0)


def test_no_ratio_without_motion():
    zero = np.zeros((*SHAPE, 2))
    assert metrics_of(zero, zero)["epe_ratio"] is None


def test_mutual_information_with_itself_is_the_entropy():
    image = np.random.default_rng(1).uniform(size=(40, 40)) ** 2
    assert mutual_information(image, image) == pytest.approx(entropy(image), rel=1e-12)
    assert entropy(image) > 0


@pytest.mark.parametrize("bins", [4, 16, 32, 255])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_joint_histogram_counts_as_numpy_histogram2d(bins, dtype):
    # the values on every edge and one step either side of it, where rounding of the
    # scaled value alone would put some in the neighbouring bin; outside values and NaN
    rng = np.random.default_rng(bins)
    edges = np.linspace(0.0, 1.0, bins + 1)
    values = np.concatenate([rng.random(5000), edges, np.nextafter(edges, 2.0),
                             np.nextafter(edges, -1.0), [np.nan, -0.25, 1.5, 0.0, 1.0]])
    a, b = values.astype(dtype), rng.permutation(values).astype(dtype)
    expected, _, _ = np.histogram2d(a, b, bins=bins, range=[[0.0, 1.0], [0.0, 1.0]])
    np.testing.assert_array_equal(joint_histogram(a, b, bins), expected)


def test_fold_fraction_counts_the_flipped_triangles_exactly():
    positions = identity_positions((8, 9))
    assert fold_fraction(positions) == 0.0
    # Node (3, 4) moved 1.5 px right, past its right neighbour (3, 5): of its six
    # triangles exactly the two that also have (3, 5) as a corner flip, namely
    # (n, right, down-right) and (up, right, n).
    positions[3, 4, 0] += 1.5
    total = 2 * (8 - 1) * (9 - 1)
    assert fold_fraction(positions) == pytest.approx(2 / total)


def test_map_jacobian_min():
    zero = np.zeros((*SHAPE, 2), dtype=np.float32)
    assert map_jacobian_min(zero) == pytest.approx(1.0)
    mirrored = zero.copy()
    mirrored[..., 0] = -2.0 * identity_positions(SHAPE)[..., 0]  # x -> -x: a fold
    assert map_jacobian_min(mirrored) < 0
