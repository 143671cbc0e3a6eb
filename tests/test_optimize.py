"""The optimization step, regularization, fold guard and stopping (METHOD sections 3, 5, 6)."""

import numpy as np
import pytest

import jacreg
from jacreg.config import OptimizeConfig, StopConfig
from jacreg.core.mesh import fold_fraction, fold_guard, identity_positions, triangle_areas
from jacreg.core.objectives import evaluate, node_features, reference_fields
from jacreg.core.optimizer import SadOscillation, gradient_step
from jacreg.io import read_image

from .conftest import FAST, sample_paths


def _pair(name="phantom_rot10"):
    paths = sample_paths(name)
    return read_image(paths["reference"]), read_image(paths["matching"])


def test_one_rk4_step_lowers_the_determinant_on_a_smooth_pair(smooth_pair):
    ref, mat = smooth_pair
    config = OptimizeConfig(step=0.1, damping=0.0, objective="determinant", intensity_weight=0.0)
    fields, nodes = reference_fields(ref, config), node_features(mat, config)
    start = identity_positions(ref.shape)
    before = evaluate(fields, nodes, start, config)
    moved = start + gradient_step(fields, nodes, start, before, config)
    after = evaluate(fields, nodes, moved, config)
    assert after.cost.sum() < 0.9 * before.cost.sum()
    movers = np.linalg.norm(moved - start, axis=-1) > 0
    assert np.mean(after.cost[movers] < before.cost[movers]) > 0.8


def test_step_length_is_h_for_undamped_nodes(smooth_pair):
    ref, mat = smooth_pair
    config = OptimizeConfig(step=0.3, damping=0.0, objective="determinant")
    fields, nodes = reference_fields(ref, config), node_features(mat, config)
    start = identity_positions(ref.shape)
    step = gradient_step(fields, nodes, start, evaluate(fields, nodes, start, config), config)
    assert np.linalg.norm(step, axis=-1).max() <= 0.3 + 1e-5


@pytest.mark.parametrize("pair", ["phantom_rot10", "translation"])
def test_regularization_off_reaches_lower_sad_than_on(pair):
    # each node free to find its own optimum (one cycle, patient stopping rule)
    ref, mat = _pair(pair)
    base = {"preset": "thesis", "multiscale.enabled": False, "preprocess.blur.count": 8,
            "stop.patience": 50}
    off = jacreg.register(ref, mat, {**base, "optimize.regularization.weight": 0.0})
    on = jacreg.register(ref, mat, {**base, "optimize.regularization.weight": 1.0})
    assert off.metrics["sad_final"] <= on.metrics["sad_final"]
    assert off.metrics["sad_final"] < 0.2 * off.metrics["sad_initial"]


def test_without_regularization_and_guard_the_mesh_overlaps():
    ref, mat = _pair()
    result = jacreg.register(ref, mat, {**FAST, "preset": "thesis",
                                        "optimize.regularization.weight": 0.0})
    assert result.metrics["fold_fraction"] > 0


def test_fold_guard_keeps_every_triangle_oriented():
    ref, mat = _pair()
    result = jacreg.register(ref, mat, {**FAST, "preset": "thesis",
                                        "optimize.regularization.weight": 0.0,
                                        "optimize.fold_guard": True})
    for positions in result.cycle_positions:
        upper, lower = triangle_areas(positions)
        assert upper.min() > 0 and lower.min() > 0
    assert result.metrics["fold_fraction"] == 0.0


def test_fold_guard_shortens_only_offending_steps():
    positions = identity_positions((6, 6))
    velocity = np.zeros_like(positions)
    velocity[2, 2] = (2.5, 0.0)  # would jump across its right neighbour
    velocity[4, 0] = (0.1, 0.0)  # harmless
    guarded = fold_guard(positions, velocity)
    assert np.linalg.norm(guarded[2, 2]) < 1.0
    np.testing.assert_array_equal(guarded[4, 0], velocity[4, 0])
    assert fold_fraction(positions + guarded) == 0.0


def test_multiscale_moves_nodes_farther_than_one_cycle():
    ref, mat = _pair("phantom_rot15")
    settings = {"preset": "thesis", "preprocess.blur.count": 16, "stop.max_iterations": 200}
    single = jacreg.register(ref, mat, {**settings, "multiscale.enabled": False})
    multi = jacreg.register(ref, mat, {**settings, "multiscale.enabled": True})
    assert len(multi.cycles) > 1 and len(single.cycles) == 1
    assert multi.metrics["mean_displacement_px"] > single.metrics["mean_displacement_px"]


def test_sad_oscillation_rule_counts_rises():
    rule = SadOscillation(StopConfig(patience=2, max_iterations=100, tol=0.0), 10.0)
    verdicts = [rule.update(i, cost, 1.0) for i, cost in enumerate([9, 9.5, 9, 9.2, 9, 9.1], 1)]
    assert verdicts[:4] == [None, None, None, None]
    assert verdicts[5] == "sad-oscillation"


def test_stop_reasons_and_iteration_cap():
    ref, mat = _pair()
    result = jacreg.register(ref, mat, {"multiscale.enabled": False, "preprocess.blur.count": 2,
                                        "stop.max_iterations": 7, "stop.patience": 1000,
                                        "stop.tol": 0.0, "stop.net_tol": 0.0})
    assert result.cycles[0].iterations == 7
    assert result.cycles[0].stop_reason == "max-iterations"
    assert len(result.history) == 8  # the starting state plus seven iterations


@pytest.mark.parametrize("mode", ["global", "local-rigid", "local-non-rigid"])
def test_every_mode_lowers_sad_on_every_32px_sample(mode):
    for pair in ("phantom_rot05", "phantom_rot10", "phantom_rot15", "translation",
                 "elastic", "template_shift"):
        ref, mat = _pair(pair)
        result = jacreg.register(ref, mat, {**FAST, "preset": "thesis", "mode": mode})
        assert result.metrics["sad_final"] < result.metrics["sad_initial"], pair


def test_fold_guard_halves_late_offenders_instead_of_stopping_them():
    """Halvings are counted per node: on a smooth shear every offending node gets away
    with a shorter step (a shared round counter stopped some 3000 nodes outright here)."""
    from jacreg.core.mesh import fold_guard, identity_positions, triangle_areas

    positions = identity_positions((64, 64))
    rows, cols = np.mgrid[0:64, 0:64]
    velocity = np.stack([3 * np.sin(rows / 3.0), 3 * np.cos(cols / 2.5)], -1).astype(np.float32)
    assert min(area.min() for area in triangle_areas(positions + velocity)) <= 0
    guarded = fold_guard(positions, velocity)
    assert min(area.min() for area in triangle_areas(positions + guarded)) > 0
    shortened = np.any(guarded != velocity, axis=-1)
    stopped = np.all(guarded == 0, axis=-1) & np.any(velocity != 0, axis=-1)
    assert shortened.sum() > 1000 and not stopped.any()
