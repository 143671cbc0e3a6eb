"""optimize.step_scale and optimize.cost_gradient: descending the intensity-free cost (issue 14)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

import jacreg
from jacreg.config import ConfigError, core_settings, resolve
from jacreg.core.mesh import identity_positions
from jacreg.core.objectives import (
    Evaluation,
    compiled_applies,
    evaluate,
    node_features,
    reference_fields,
)
from jacreg.core.optimizer import gradient_step, strength_weight
from jacreg.core.settings import StepSettings

SAMPLES = Path(__file__).parents[1] / "samples"
ENTRIES = [e for e in json.loads((SAMPLES / "manifest.json").read_text()) if e.get("field")]

#: The gradient-structure cost alone (``similarity: auto``'s choice for two contrasts before
#: its mi term): the settings the step options are measured against here.
NGF_ALONE = {"similarity": "ssd", "intensity_weight": 0.0, "objective": "ngf-relative",
                  "damping": 0.2}


def _sample(size, pair):
    """``(reference, matching, field)`` of a bundled pair, the images on [0, 1]."""
    entry = next(e for e in ENTRIES if e["size"] == size and e["pair"] == pair)
    images = (cv2.imread(str(SAMPLES / entry[k]), 0) / 255.0 for k in ("reference", "matching"))
    return (*images, np.load(SAMPLES / entry["field"]))


def _euler_step(strength, step_scale, percentile=99.0, h=0.5):
    """One Euler step of nodes whose unit direction is +x, damping off, given ``|grad c|``."""
    shape = strength.shape
    direction = np.zeros((*shape, 2), np.float32)
    direction[..., 0] = 1.0
    current = Evaluation(det=None, cost=np.ones(shape, np.float32), direction=direction,
                         free=None, strength=strength.astype(np.float32))
    config = StepSettings(step=h, damping=0.0, integrator="euler", step_scale=step_scale,
                          step_percentile=percentile)
    nodes = SimpleNamespace(passive=None, similarity=None)
    return gradient_step(None, nodes, identity_positions(shape), current, config)


def test_nodes_at_the_percentile_move_h_and_weaker_ones_proportionally_less():
    strength = np.linspace(0.01, 2.0, 32 * 32).reshape(32, 32)
    step = _euler_step(strength, "percentile", percentile=90.0)
    length = np.hypot(step[..., 0], step[..., 1])
    top = np.percentile(strength, 90.0)
    strong = strength >= top
    np.testing.assert_allclose(length[strong], 0.5, rtol=1e-6)
    np.testing.assert_allclose(length[~strong], 0.5 * strength[~strong] / top, rtol=1e-5)
    assert np.all(step[..., 1] == 0)  # the direction is kept, only the length scales


def test_unit_steps_ignore_the_gradient_strength():
    strength = np.linspace(0.01, 2.0, 32 * 32).reshape(32, 32)
    np.testing.assert_allclose(_euler_step(strength, "unit")[..., 0], 0.5)


def test_the_percentile_is_taken_over_the_moving_nodes_only():
    """Free or passive nodes (weight 0) do not set the scale, and no gradient means factor 1."""
    strength = np.full((4, 4), 1.0, np.float32)
    strength[0] = 100.0
    active = np.ones((4, 4), bool)
    active[0] = False
    np.testing.assert_allclose(strength_weight(strength, active, 99.0)[1:], 1.0)
    np.testing.assert_array_equal(strength_weight(np.zeros((4, 4), np.float32), active, 99.0), 1)


def _evaluation(reference, matching, **keys):
    config = StepSettings(**{**NGF_ALONE, **keys})
    fields = reference_fields(reference.astype(np.float32), config)
    nodes = node_features(matching.astype(np.float32), config)
    positions = identity_positions(reference.shape) + np.float32(0.3)
    return evaluate(fields, nodes, positions, config), nodes, config


def test_the_evaluation_carries_the_cost_gradient_norm_on_the_numpy_path(monkeypatch):
    monkeypatch.setenv("JACREG_KERNELS", "0")
    reference, matching, _ = _sample(32, "elastic_inverted")
    scaled, nodes, config = _evaluation(reference, matching, step_scale="percentile")
    assert not compiled_applies(nodes, config, reference.size)
    unit, _, _ = _evaluation(reference, matching, step_scale="unit")
    assert unit.strength is None
    # same direction as the unit evaluation; |grad c| > 0 exactly where a direction is defined
    np.testing.assert_allclose(scaled.direction, unit.direction, atol=1e-5)
    moving = np.hypot(scaled.direction[..., 0], scaled.direction[..., 1]) > 0.5
    assert moving.mean() > 0.3
    np.testing.assert_array_equal(scaled.strength > 1e-12, moving)


@pytest.mark.parametrize("keys", [{"step_scale": "percentile"},
                                  {"step_scale": "percentile", "cost_gradient": "difference"}])
def test_an_inverted_matching_image_gives_the_same_cost_and_steps(keys):
    reference, matching, _ = _sample(32, "elastic_inverted")
    plain, _, _ = _evaluation(reference, matching, **keys)
    inverted, _, _ = _evaluation(reference, 1.0 - matching, **keys)
    np.testing.assert_allclose(inverted.cost, plain.cost, atol=1e-5)
    np.testing.assert_allclose(inverted.strength, plain.strength, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(inverted.direction, plain.direction, atol=1e-3)


def test_the_difference_gradient_points_where_the_analytic_one_does_on_a_smooth_pair():
    reference, matching, _ = _sample(32, "elastic_inverted")
    smooth = [cv2.GaussianBlur(im, (0, 0), 1.5) for im in (reference, matching)]
    analytic, _, _ = _evaluation(*smooth, step_scale="percentile")
    difference, _, _ = _evaluation(*smooth, step_scale="percentile", cost_gradient="difference")
    agree = (analytic.direction * difference.direction).sum(axis=-1)  # cos of the angle
    strong = analytic.strength > np.percentile(analytic.strength, 50)
    assert np.median(agree[strong]) > 0.95
    # a slope over 1 px and a derivative at the point: the same size where the cost is smooth
    ratio = difference.strength[strong] / analytic.strength[strong]
    assert 0.7 < np.median(ratio) < 1.3


def test_the_keys_are_config_keys_and_the_thesis_pins_unit_steps():
    assert (resolve({}, {}).optimize.step_scale, resolve({}, {}).optimize.step_percentile) == (
        "auto", 50.0)
    assert resolve({}, {}).optimize.cost_gradient == "analytic"
    assert resolve({"preset": "thesis"}, {}).optimize.step_scale == "unit"
    step = core_settings(resolve({}, {"optimize.step_scale": "percentile",
                                      "optimize.step_percentile": 90})).step
    assert (step.step_scale, step.step_percentile) == ("percentile", 90)
    for key, value in (("step_scale", "sqrt"), ("step_percentile", 0), ("cost_gradient", "x")):
        with pytest.raises(ConfigError, match=key):
            resolve({}, {f"optimize.{key}": value})


@pytest.mark.slow
def test_an_inverted_32px_pair_registers_with_percentile_steps():
    reference, matching, truth = _sample(32, "phantom_rot10_inverted")
    # the option itself on the NGF cost alone (under auto, its TWO_CONTRASTS would set it)
    config = {"optimize": {**NGF_ALONE, "step_scale": "percentile"}}
    result = jacreg.register(reference, matching, config, ground_truth=truth)
    assert result.metrics["similarity_used"] == "none"
    assert result.metrics["epe_ratio"] < 0.5


def test_the_difference_gradient_exerts_no_force_outside_a_reference_mask():
    # outside the mask the reference reads no gradient (s = 0) but keeps its filled-in
    # intensity, so a difference of the SSD cost there would push; the analytic one does not
    reference, matching, _ = _sample(32, "elastic")
    inside = np.zeros(reference.shape, bool)
    inside[:, :16] = True
    config = StepSettings(intensity_weight=30000.0, cost_gradient="difference")
    fields = reference_fields(reference, config, inside)
    nodes = node_features(matching, config)
    result = evaluate(fields, nodes, identity_positions(reference.shape), config)
    assert np.all(result.direction[:, 17:] == 0.0)  # both samples at +-0.5 px read outside
    assert np.count_nonzero(result.direction[:, :15].any(axis=-1)) > 100


@pytest.mark.parametrize("size", [1, 2, 3, 10, 11, 1024, 65537])
def test_the_step_scale_percentile_is_numpys(size):
    from jacreg.core.optimizer import percentile_of

    rng = np.random.default_rng(size)
    for trial in range(20):
        values = (rng.random(size) * rng.random()).astype(np.float32)
        if trial % 2:
            values = np.round(values * 10) / np.float32(10)  # ties
        for percentile in (0.0, 10.0, 33.3, 50.0, 90.0, 99.0, 100.0):
            expected = np.float32(np.percentile(values, percentile))
            np.testing.assert_allclose(percentile_of(values, percentile), expected,
                                       rtol=2e-7, atol=0)
