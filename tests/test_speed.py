"""The speed work of issue 13: the NGF cost's algebra, the integrators, the schedule's early stops.

Numerical properties only (no timings): the cheaper NGF algebra against a finite
difference and the |G - m| |G + m| form, its exact zeros at G = ±m, and the
integrators' positions on fields whose exact solution is known.
"""

from types import SimpleNamespace

import numpy as np
import pytest

from jacreg.config import core_settings, resolve
from jacreg.core import optimizer
from jacreg.core.mesh import identity_positions
from jacreg.core.objectives import NGF_DELTA, Evaluation, ngf_factors
from jacreg.core.optimizer import SadOscillation, gradient_step
from jacreg.core.pyramid import level_stop, side_settings
from jacreg.core.sampling import as_complex
from jacreg.core.settings import StepSettings, StopSettings
from jacreg.errors import ConfigError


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


# ---------------------------------------------------------------------------
# optimize.integrator on a direction field with a known solution

CENTRE = np.array([15.5, 15.5])


def _circulation(positions):
    """The unit field tangent to circles about CENTRE: its flow turns p by h / r radians."""
    offset = positions - CENTRE
    tangent = np.stack([-offset[..., 1], offset[..., 0]], axis=-1)
    return tangent / np.linalg.norm(tangent, axis=-1, keepdims=True)


def _direction_only(fields, nodes, rows, positions, config, *, direction_only=False):
    direction = _circulation(positions.astype(np.float64)).astype(np.float32)
    return Evaluation(det=None, cost=None, direction=as_complex(np.ascontiguousarray(direction)),
                      free=None)


def _expected_step(positions, h, integrator):
    """The textbook one-step formulas in float64."""
    def f(p):
        return _circulation(p)

    k1 = f(positions)
    if integrator == "euler":
        return h * k1
    if integrator == "heun":
        return h / 2 * (k1 + f(positions + h * k1))
    k2 = f(positions + h / 2 * k1)
    k3 = f(positions + h / 2 * k2)
    k4 = f(positions + h * k3)
    return h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _integrated(monkeypatch, integrator, h=0.5):
    monkeypatch.setenv("JACREG_KERNELS", "0")
    monkeypatch.setattr(optimizer, "evaluate_rows", _direction_only)
    positions = identity_positions((32, 32)) + np.float32(0.25)  # never on the centre
    current = Evaluation(det=None, cost=np.ones((32, 32), np.float32),  # damping weight 1
                         direction=_circulation(positions.astype(np.float64)).astype(np.float32),
                         free=None)
    config = StepSettings(step=h, integrator=integrator)
    nodes = SimpleNamespace(passive=None, similarity=None)  # no mask, SSD: only what is read
    step = gradient_step(None, nodes, positions, current, config)
    return positions.astype(np.float64), step


@pytest.mark.parametrize("integrator", ["euler", "heun", "rk4"])
def test_each_integrator_takes_its_textbook_step(monkeypatch, integrator):
    positions, step = _integrated(monkeypatch, integrator)
    np.testing.assert_allclose(step, _expected_step(positions, 0.5, integrator), atol=2e-6)


def test_higher_order_integrators_follow_the_exact_flow_closer(monkeypatch):
    errors = {}
    for integrator in ("euler", "heun", "rk4"):
        positions, step = _integrated(monkeypatch, integrator)
        offset = positions - CENTRE
        radius = np.linalg.norm(offset, axis=-1)
        angle = 0.5 / radius  # arc length h along the circle
        cos, sin = np.cos(angle), np.sin(angle)
        exact = np.stack([cos * offset[..., 0] - sin * offset[..., 1],
                          sin * offset[..., 0] + cos * offset[..., 1]], axis=-1) - offset
        far = radius > 4  # float32 rounding dominates RK4's error near the centre
        errors[integrator] = np.abs(step - exact)[far].max()
    # local errors O(h^2), O(h^3), O(h^5): each order at least 5x closer here
    assert errors["heun"] < errors["euler"] / 5
    assert errors["rk4"] < errors["heun"] / 5


def test_the_integrator_is_a_config_key_and_the_thesis_keeps_rk4():
    assert resolve({}, {}).optimize.integrator == "rk4"
    assert resolve({"preset": "thesis"}, {}).optimize.integrator == "rk4"
    assert core_settings(resolve({}, {"optimize.integrator": "heun"})).step.integrator == "heun"
    with pytest.raises(ConfigError, match="integrator"):
        resolve({}, {"optimize.integrator": "midpoint"})


# ---------------------------------------------------------------------------
# stop.stall: a cycle that no longer lowers its cost ends


def _stop_iteration(costs, **stop):
    rule = SadOscillation(StopSettings(**{"patience": 10, "tol": 0.0, **stop}), costs[0])
    for iteration, cost in enumerate(costs[1:], start=1):
        verdict = rule.update(iteration, cost, mean_step=0.1)
        if verdict is not None:
            return iteration, verdict
    return None


def test_a_cycle_stalls_after_so_many_iterations_without_a_new_lowest_cost():
    # lowest at iteration 3, then an oscillation above it (rises every other iteration)
    costs = [10.0, 8.0, 7.0, 6.0, 6.5, 6.2, 6.6, 6.1, 6.7, 6.3, 6.8, 6.4, 6.9, 6.5, 7.0]
    assert _stop_iteration(costs, stall=4) == (7, "stalled")
    assert _stop_iteration(costs, stall=0) is None  # off: only the rises count (6 < 10)
    assert StopSettings().stall == 0  # off by default (a short schedule loses travel)
    # a new lowest cost restarts the count
    assert _stop_iteration([10.0, 9.0, 9.5, 9.6, 8.0, 8.5, 8.6, 8.7], stall=3) == (7, "stalled")


def test_the_stall_rule_is_off_in_the_thesis_preset():
    assert resolve({"preset": "thesis"}, {}).stop.stall == 0


def test_the_stall_rule_counts_in_full_size_cycles_only():
    stop = StopSettings(stall=5, tol=1e-3)
    assert level_stop(stop, 1).stall == 5
    assert level_stop(stop, 2).stall == 0 and level_stop(stop, 2).tol == pytest.approx(5e-4)


# ---------------------------------------------------------------------------
# the regularizer grows with the image side, like the levels


@pytest.mark.parametrize(("side", "scale"), [(32, 1.0), (256, 1.0), (512, 2.0), (2048, 8.0)])
def test_smoothing_sigmas_grow_with_the_side_above_the_tuned_size(side, scale):
    config = resolve({}, {}).optimize
    grown = side_settings(StepSettings.coerce(config), (side, side + 64))
    assert grown.regularization.elastic_sigma == pytest.approx(2.5 * scale)
    assert grown.regularization.fluid_sigma == pytest.approx(config.regularization.fluid_sigma
                                                             * scale)


def test_the_thesis_preset_keeps_its_sigmas_at_any_size():
    thesis = StepSettings.coerce(resolve({"preset": "thesis"}, {}).optimize)
    assert side_settings(thesis, (2048, 2048)) is thesis
    fixed = StepSettings.coerce(resolve({}, {"optimize.regularization.scale_with_blur": False})
                                .optimize)
    assert side_settings(fixed, (2048, 2048)) is fixed
