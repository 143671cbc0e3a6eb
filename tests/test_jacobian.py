"""The determinant field and its descent direction (METHOD section 2)."""

import numpy as np

from jacreg.config import OptimizeConfig
from jacreg.core.mesh import identity_positions
from jacreg.core.objectives import (
    NGF_DELTA,
    determinant_map,
    evaluate,
    node_features,
    reference_fields,
)
from jacreg.core.sampling import image_gradient


def _ramps(a, b, c, e, shape=(16, 20)):
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    return a * x + b * y, c * x + e * y


def test_determinant_of_two_linear_ramps_is_analytic():
    ref, mat = _ramps(0.02, 0.01, -0.005, 0.03)
    d = determinant_map(image_gradient(ref), image_gradient(mat))
    np.testing.assert_allclose(d, 0.02 * 0.03 - 0.01 * -0.005, rtol=1e-12)


def test_determinant_is_zero_for_parallel_and_antiparallel_gradients():
    ref, _ = _ramps(0.02, 0.01, 0, 0)
    for factor in (3.0, -0.5):
        d = determinant_map(image_gradient(ref), image_gradient(factor * ref))
        np.testing.assert_allclose(d, 0.0, atol=1e-15)


def test_plateau_gives_zero_determinant():
    ref = np.full((10, 10), 0.3)
    _, mat = _ramps(0, 0, 0.01, 0.02, (10, 10))
    assert np.all(determinant_map(image_gradient(ref), image_gradient(mat)) == 0)


def test_sampled_determinant_at_identity_equals_the_distribution():
    rng = np.random.default_rng(0)
    ref = rng.random((12, 14))
    mat = rng.random((12, 14))
    config = OptimizeConfig(objective="determinant", intensity_weight=0.0)
    ev = evaluate(reference_fields(ref, config), node_features(mat, config),
                  identity_positions(ref.shape), config)
    expected = determinant_map(image_gradient(ref), image_gradient(mat))
    np.testing.assert_allclose(ev.det, expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(ev.cost, np.abs(expected), rtol=1e-5, atol=1e-7)


def test_descent_direction_is_unit_or_zero():
    rng = np.random.default_rng(1)
    ref, mat = rng.random((12, 12)), rng.random((12, 12))
    config = OptimizeConfig()
    ev = evaluate(reference_fields(ref, config), node_features(mat, config),
                  identity_positions(ref.shape), config)
    norms = np.linalg.norm(ev.direction, axis=-1)
    assert np.all((np.abs(norms - 1) < 1e-5) | (norms == 0))


def test_ngf_cost_is_zero_for_parallel_edges_and_high_on_plateau():
    ref, _ = _ramps(0.05, 0.02, 0, 0)
    config = OptimizeConfig(objective="ngf", edge_eps=1e-4, intensity_weight=0.0)
    nodes = node_features(-2 * ref, config)
    ev = evaluate(reference_fields(ref, config), nodes, identity_positions(ref.shape), config)
    np.testing.assert_allclose(ev.cost, 0.0, atol=1e-4)
    flat = np.full_like(ref, 0.5)
    ev = evaluate(reference_fields(flat, config), nodes, identity_positions(ref.shape), config)
    # |m|^4 / (|m|^2 + delta)^2 with |m| = 1: high, where parallel edges cost 0
    np.testing.assert_allclose(ev.cost, 1.0 / (1.0 + float(NGF_DELTA)) ** 2, atol=1e-5)
