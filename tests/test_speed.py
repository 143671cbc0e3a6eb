"""The speed work of issue 13: the NGF cost's algebra, the integrators, the schedule's early stops.

Numerical properties only (no timings): the cheaper NGF algebra against a finite
difference and the |G - m| |G + m| form, its exact zeros at G = ±m, and the
integrators' positions on fields whose exact solution is known.
"""

import numpy as np
import pytest

from jacreg.core.objectives import NGF_DELTA, ngf_factors


def _pairs(seed=0, shape=(8, 16)):
    rng = np.random.default_rng(seed)
    gradient = rng.normal(scale=0.6, size=shape) + 1j * rng.normal(scale=0.6, size=shape)
    m_x, m_y = rng.normal(scale=0.6, size=shape), rng.normal(scale=0.6, size=shape)
    return gradient, m_x, m_y


def _ngf_cost(g_x, g_y, m_x, m_y):
    """The NGF cost in its defining form |G - m|^2 |G + m|^2 / (|G|^2 + |m|^2 + delta)^2."""
    uu = (g_x - m_x) ** 2 + (g_y - m_y) ** 2
    ww = (g_x + m_x) ** 2 + (g_y + m_y) ** 2
    return uu * ww / (g_x ** 2 + g_y ** 2 + m_x ** 2 + m_y ** 2 + float(NGF_DELTA)) ** 2


def test_ngf_algebra_equals_its_defining_form_and_a_finite_difference():
    gradient, m_x, m_y = _pairs()
    cost, factor_a, factor_b = ngf_factors(gradient, m_x, m_y)
    g_x, g_y = gradient.real, gradient.imag
    np.testing.assert_allclose(cost, _ngf_cost(g_x, g_y, m_x, m_y), rtol=1e-12, atol=1e-14)
    step = 1e-6  # central differences in float64: error ~ step^2
    d_x = (_ngf_cost(g_x + step, g_y, m_x, m_y) - _ngf_cost(g_x - step, g_y, m_x, m_y)) / 2 / step
    d_y = (_ngf_cost(g_x, g_y + step, m_x, m_y) - _ngf_cost(g_x, g_y - step, m_x, m_y)) / 2 / step
    np.testing.assert_allclose(factor_a, d_x, atol=1e-7)
    np.testing.assert_allclose(factor_b, d_y, atol=1e-7)
    assert np.abs(factor_a).max() > 0.1  # the gradient is not trivially small


def test_ngf_float32_agrees_with_float64_and_passes_m_square():
    gradient, m_x, m_y = _pairs(seed=1)
    exact = ngf_factors(gradient, m_x, m_y)
    g32 = gradient.astype(np.complex64)
    x32, y32 = m_x.astype(np.float32), m_y.astype(np.float32)
    square = x32 * x32
    square += y32 * y32
    for given in (None, square):
        single = ngf_factors(g32, x32, y32, given)
        for value, reference in zip(single, exact, strict=True):
            assert value.dtype == np.float32
            np.testing.assert_allclose(value, reference, atol=2e-6)


@pytest.mark.parametrize("sign", [1, -1])
def test_ngf_is_exactly_zero_at_parallel_gradients_in_float32(sign):
    _, m_x, m_y = _pairs(seed=2)
    m_x, m_y = m_x.astype(np.float32), m_y.astype(np.float32)
    gradient = np.empty(m_x.shape, np.complex64)
    gradient.real, gradient.imag = sign * m_x, sign * m_y
    cost, factor_a, factor_b = ngf_factors(gradient, m_x, m_y)
    # not merely small: a unit direction would turn rounding noise into a full step
    assert not cost.any() and not factor_a.any() and not factor_b.any()
