"""The compiled kernels (jacreg.core.kernels) against the numpy path and the float64 formulas.

Every kernel is pinned three ways: to the numpy path it replaces (to float32
rounding), to the slow float64 references of ``test_hot_path`` where they exist,
and to itself with one and with two threads (identical, bit for bit).
"""

import warnings

import numba
import numpy as np
import pytest

from jacreg.config import OptimizeConfig
from jacreg.core import kernels
from jacreg.core.mesh import fold_guard, identity_positions
from jacreg.core.nullset import decompose
from jacreg.core.objectives import evaluate, node_features, reference_fields
from jacreg.core.optimizer import gradient_step, node_velocity, run_cycle
from jacreg.core.settings import StopSettings
from tests.test_hot_path import _expected, _jittered_mesh, _smooth_images

pytestmark = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed")


@pytest.fixture(autouse=True)
def _kernels_on_small_meshes(monkeypatch):
    """Kernels on (outside a run: JACREG_KERNELS=1), also on meshes below their size threshold."""
    monkeypatch.setenv("JACREG_KERNELS", "1")
    monkeypatch.setattr(kernels, "MIN_NODES", 0)

OBJECTIVES = ("ngf", "normalized-determinant", "determinant")


def _config(objective, intensity=30000.0, plateau=0.0, **extra):
    return OptimizeConfig.model_validate({"objective": objective, "intensity_weight": intensity,
                                          "plateau_threshold": plateau, **extra})


def _both(monkeypatch, function):
    """``function()`` with the kernels, then with the numpy path."""
    compiled = function()
    monkeypatch.setenv("JACREG_KERNELS", "0")
    reference = function()
    monkeypatch.setenv("JACREG_KERNELS", "1")
    return compiled, reference


def _state(objective, shape=(32, 32), jitter=1.5, **settings):
    ref, mat = _smooth_images(shape, seed=2)
    config = _config(objective, **settings)
    positions, step = _jittered_mesh(shape, seed=4, jitter=jitter)
    return config, reference_fields(ref, config), node_features(mat, config), positions, step


def _close(a, b, scale):
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-5 * scale)


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.parametrize(("intensity", "plateau"), [(30000.0, 0.0), (0.0, 0.02), (50.0, 0.0)])
def test_evaluation_equals_the_numpy_path(monkeypatch, objective, intensity, plateau):
    config, fields, nodes, positions, _ = _state(objective, intensity=intensity, plateau=plateau)
    fast, slow = _both(monkeypatch, lambda: evaluate(fields, nodes, positions, config))
    _close(fast.det, slow.det, np.abs(slow.det).max())
    _close(fast.cost, slow.cost, np.abs(slow.cost).max())
    assert (fast.free is None) == (slow.free is None)
    if slow.free is not None:
        assert fast.free.any() and np.array_equal(fast.free, slow.free)
    # directions are unit vectors of sums that cancel: compare where the gradient is not tiny
    agree = np.abs(fast.direction - slow.direction).max(axis=-1) < 1e-3
    assert agree.mean() > 0.995
    # the records' sums, accumulated in the kernel
    assert fast.sad == pytest.approx(np.abs(slow.det).sum(dtype=np.float64), rel=1e-6)
    assert fast.total_cost == pytest.approx(slow.cost.sum(dtype=np.float64), rel=1e-6)


@pytest.mark.parametrize("objective", OBJECTIVES)
def test_percentile_steps_run_in_the_kernels_with_the_numpy_path_strength(monkeypatch,
                                                                            objective):
    """``step_scale: percentile`` (the default): the kernels give |grad c| as the numpy path."""
    config, fields, nodes, positions, _ = _state(objective, intensity=30.0,
                                                 step_scale="percentile", step_percentile=50.0)
    fast, slow = _both(monkeypatch, lambda: evaluate(fields, nodes, positions, config))
    assert fast.sad is not None and slow.sad is None  # the first ran in the kernel
    assert fast.strength is not None and fast.strength.dtype == np.float32
    np.testing.assert_allclose(fast.strength, slow.strength, rtol=1e-4,
                               atol=1e-6 * slow.strength.max())
    steps = _both(monkeypatch, lambda: gradient_step(fields, nodes, positions, fast, config))
    agree = np.abs(steps[0] - steps[1]).max(axis=-1) < 1e-4
    assert agree.mean() > 0.99
    # the step scale is in effect: the weaker half of the gradients take shorter steps than h
    lengths = np.hypot(steps[0][..., 0], steps[0][..., 1])
    assert lengths.max() > 0.9 * config.step
    assert np.percentile(lengths, 30) < 0.9 * config.step


@pytest.mark.parametrize(("objective", "intensity"), [
    ("determinant", 0.0), ("ngf", 0.0), ("ngf", 1000.0), ("normalized-determinant", 50.0)])
def test_evaluation_equals_the_float64_formulas(objective, intensity):
    ref, mat = _smooth_images()
    config = _config(objective, intensity)
    positions = identity_positions(ref.shape) + np.array([0.37, -0.61], np.float32)
    ev = evaluate(reference_fields(ref, config), node_features(mat, config), positions, config)
    det, cost, direction = _expected(ref, mat, positions, config)
    np.testing.assert_allclose(ev.det, det, atol=2e-5 * np.abs(det).max())
    np.testing.assert_allclose(ev.cost, cost, rtol=1e-3, atol=1e-5 * cost.max())
    np.testing.assert_allclose(ev.direction, direction, atol=2e-3)


@pytest.mark.parametrize("objective", OBJECTIVES)
@pytest.mark.parametrize("adaptive", [False, True])
def test_rk4_step_equals_the_numpy_path(monkeypatch, objective, adaptive):
    config, fields, nodes, positions, _ = _state(objective)
    current = evaluate(fields, nodes, positions, config)
    lengths = None
    if adaptive:  # per-node step lengths
        lengths = np.random.default_rng(1).uniform(0.1, 0.5, positions.shape[:2]).astype(
            np.float32)
    fast, slow = _both(monkeypatch, lambda: gradient_step(fields, nodes, positions, current,
                                                          config, lengths))
    # a stage's direction can turn where its gradient nearly vanishes: nearly all agree
    agree = np.abs(fast - slow).max(axis=-1) < 1e-4
    assert agree.mean() > 0.99
    assert np.abs(fast).max() > 0.05  # the nodes do move


@pytest.mark.parametrize("mode", ["global", "local-rigid", "local-non-rigid"])
@pytest.mark.parametrize(("distance", "information"), [(True, True), (True, False),
                                                       (False, True), (False, False)])
def test_neighbour_term_and_velocity_equal_the_numpy_path(monkeypatch, mode, distance,
                                                          information):
    config = _config("ngf", regularization={"distance": distance, "information": information})
    _, fields, nodes, positions, step = _state("ngf")
    current = evaluate(fields, nodes, positions, config)
    decomposition = None
    if mode != "global":
        decomposition = decompose(current.det, positions, 1e-3)
    fast, slow = _both(monkeypatch, lambda: node_velocity(
        fields, nodes, positions, current, config, decomposition, step=step))
    np.testing.assert_allclose(fast, slow, rtol=1e-4, atol=1e-5 * np.abs(slow).max())


def test_fold_check_equals_the_numpy_path(monkeypatch):
    rng = np.random.default_rng(5)
    positions = identity_positions((40, 50))
    for sigma in (0.05, 0.8):  # no fold at all, and many
        velocity = rng.normal(0, sigma, positions.shape).astype(np.float32)
        fast, slow = _both(monkeypatch, lambda v=velocity: fold_guard(positions, v))
        np.testing.assert_array_equal(fast, slow)


def test_kernels_run_where_the_run_permits_and_skip_small_meshes(monkeypatch):
    monkeypatch.setattr(kernels, "MIN_NODES", 1 << 17)
    assert kernels.available(1 << 17) and not kernels.available((1 << 17) - 1)
    monkeypatch.setenv("JACREG_KERNELS", "0")
    assert not kernels.available(1 << 20)
    with kernels.permitted(True):
        assert not kernels.available(1 << 20)  # JACREG_KERNELS=0 wins
    monkeypatch.delenv("JACREG_KERNELS")
    assert not kernels.available(1 << 20)  # outside a run: only when asked for
    with kernels.permitted(True):
        assert kernels.available(1 << 20) == kernels.ENABLED_BY_DEFAULT
        with kernels.permitted(False):
            assert not kernels.available(1 << 20)
        assert kernels.available(1 << 20) == kernels.ENABLED_BY_DEFAULT
    monkeypatch.setenv("JACREG_KERNELS", "1")
    with kernels.permitted(False):  # optimize.compiled: false (the thesis preset) wins
        assert not kernels.available(1 << 20)


def _launched(monkeypatch) -> list[str]:
    """The names of the kernels launched from now on (the real kernels still run)."""
    names: list[str] = []
    real = kernels._kernel

    def spy(name):
        names.append(name)
        return real(name)

    monkeypatch.setattr(kernels, "_kernel", spy)
    return names


def test_optimize_compiled_off_keeps_a_run_on_the_numpy_path(monkeypatch, smooth_pair):
    import jacreg

    ref, mat = smooth_pair
    overrides = {"multiscale.enabled": False, "stop.max_iterations": 3}
    # JACREG_KERNELS=1 (the fixture): asked for, and optimize.compiled: false still wins,
    # in every evaluation of the run (the end-of-run totals too)
    launched = _launched(monkeypatch)
    on = jacreg.register(ref, mat, overrides).field
    assert {"evaluate_kernel", "rk4_kernel", "neighbour_average_kernel"} <= set(launched)
    launched.clear()
    off = jacreg.register(ref, mat, {**overrides, "optimize.compiled": False}).field
    assert launched == []
    monkeypatch.setenv("JACREG_KERNELS", "0")
    np.testing.assert_array_equal(off, jacreg.register(ref, mat, overrides).field)
    assert np.abs(on - off).max() < 1e-3  # the kernels: the same to float32 rounding


def test_the_thesis_preset_pins_the_numpy_path():
    from jacreg.config import resolve

    assert resolve({"preset": "thesis"}).optimize.compiled is False
    assert resolve({}).optimize.compiled is True


def test_a_cold_cache_is_announced_once(monkeypatch):
    from jacreg.errors import JacregNotice

    class Cold:
        @staticmethod
        def cold(name):
            return name == "rk4_kernel"

    monkeypatch.setattr(kernels, "_NOTICE_GIVEN", False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        kernels._notice_if_cold(Cold, "evaluate_kernel")  # cached: nothing to say
    with pytest.warns(JacregNotice, match="compiling jacreg's kernels"):
        kernels._notice_if_cold(Cold, "rk4_kernel")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        kernels._notice_if_cold(Cold, "rk4_kernel")  # once per process
    from jacreg.core import _compiled

    config, fields, nodes, positions, _ = _state("ngf")
    evaluate(fields, nodes, positions, config)  # the kernel ran: it is in the cache now
    assert _compiled.cold("evaluate_kernel") is False


def test_threads_of_one_process_may_run_kernels_at_once():
    """numba's workqueue layer ends a process on concurrent launches; the kernels take turns."""
    from concurrent.futures import ThreadPoolExecutor

    config, fields, nodes, positions, _ = _state("ngf")
    expected = evaluate(fields, nodes, positions, config).direction
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda _: evaluate(fields, nodes, positions, config).direction,
                                range(40)))
    for direction in results:
        np.testing.assert_array_equal(direction, expected)


def test_non_finite_positions_are_read_inside_the_fields():
    """A NaN or infinite node samples the border, not memory outside the arrays."""
    config, fields, nodes, positions, _ = _state("ngf")
    positions[3, 4] = (np.nan, 2.0)
    positions[5, 6] = (np.inf, -np.inf)
    ev = evaluate(fields, nodes, positions, config)
    assert np.isfinite(ev.cost).all()


def test_one_and_two_threads_give_identical_results():
    config, fields, nodes, positions, step = _state("ngf")
    stop = StopSettings(max_iterations=5, patience=100, tol=0.0)
    previous = numba.get_num_threads()
    results = []
    try:
        for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(threads)
            current = evaluate(fields, nodes, positions, config)
            cycle = run_cycle(fields, nodes, positions, config, stop, "local-non-rigid")
            results.append((current, cycle))
    finally:
        numba.set_num_threads(previous)
    (one, cycle_one), (two, cycle_two) = results
    for name in ("det", "cost", "direction"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    assert one.sad == two.sad and one.total_cost == two.total_cost
    np.testing.assert_array_equal(cycle_one.positions, cycle_two.positions)
    assert [r.sad for r in cycle_one.records] == [r.sad for r in cycle_two.records]


@pytest.mark.parametrize("mode", ["global", "local-non-rigid"])
@pytest.mark.parametrize(("intensity", "median", "worst"), [(100.0, 1e-5, 1e-3),
                                                            (30000.0, 1e-4, 0.1)])
def test_a_cycle_equals_the_numpy_path(monkeypatch, mode, intensity, median, worst):
    """Eight iterations of a cycle follow the numpy path to float32 rounding.

    With a large intensity weight (30000, once the default) the direction of a node near the
    intensity optimum is the sign of ``R(p) - M`` times 60000, whose float32
    rounding differs between the two paths: such nodes (some in ten) part by up
    to a hundredth of a pixel in eight iterations, the rest stay together.
    """
    config, fields, nodes, positions, _ = _state("ngf", jitter=0.3, intensity=intensity)
    stop = StopSettings(max_iterations=8, patience=100, tol=0.0)
    fast, slow = _both(monkeypatch, lambda: run_cycle(fields, nodes, positions, config, stop,
                                                      mode))
    gap = np.abs(fast.positions - slow.positions).max(axis=-1)
    assert np.median(gap) < median and gap.max() < worst
    assert fast.records[-1].cost == pytest.approx(slow.records[-1].cost, rel=1e-4)


def test_level_choice_scales_with_the_image():
    """Above 256 px a cycle's blur picks the same coarse mesh relative to the image."""
    from jacreg.core.pyramid import level_factor
    from jacreg.core.settings import MultiscaleSettings

    levels = MultiscaleSettings(finest_side=0)  # the blur's choice alone (finest_side: below)
    schedule = range(64, -1, -4)  # the default linear schedule
    for side in (64, 128, 256):  # the blur's own width picks the level
        assert [level_factor(b, (side, side), levels) for b in schedule] == [
            2 if b >= 8 else 1 for b in schedule]  # first_downsample_sigma 1.0
    for side in (512, 1024, 2048):
        factors = [level_factor(b, (side, side), levels) for b in schedule]
        assert side // factors[0] == 128  # the coarsest mesh is a fixed fraction of the image
        assert factors == sorted(factors, reverse=True) and factors[-1] == 1
        assert sum(f == 1 for f in factors) <= 2  # full size only for the last cycles
    assert level_factor(64, (2048, 1024), levels) == 8  # the shorter side decides
    off = MultiscaleSettings(downsample=False)  # the thesis preset: always full size
    assert {level_factor(b, (2048, 2048), off) for b in schedule} == {1}


@pytest.mark.slow  # a fresh process or a sweep: kept out of make test-fast
def test_the_library_leaves_numbas_threading_layer_and_the_cli_chooses_it(monkeypatch, tmp_path):
    """Importing the kernels changes nothing process-wide; ``jacreg`` sets the layer first."""
    import os
    import subprocess
    import sys

    from click.testing import CliRunner

    from jacreg.cli import main

    env = {k: v for k, v in os.environ.items() if k != "NUMBA_THREADING_LAYER"}
    probe = ("import numba, jacreg.core._compiled; print(numba.config.THREADING_LAYER)")
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "default"
    monkeypatch.delenv("NUMBA_THREADING_LAYER", raising=False)
    result = CliRunner().invoke(main, ["run", str(tmp_path / "missing.yaml")])
    assert result.exit_code == 2
    assert os.environ["NUMBA_THREADING_LAYER"] == kernels.THREADING_LAYER
