"""multiscale.skip_quiet (issue 13): the schedule skips cycles that no longer move.

The driver runs a stand-in solver that ends every cycle by ``no-net-motion``
after a few iterations (as the full-size cycles of a default run do), so the
skip is decided by the rule alone; the skipped blurs are reported, never lost.
"""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from jacreg.config import resolve
from jacreg.core.optimizer import run_cycle
from jacreg.schedule import QUIET_CYCLES, QUIET_LEVEL_CYCLES, Stage, quiet_cycle, run_schedule

SCHEDULE = [12, 8, 6, 4, 2, 0]


def _quiet_solver(*args, **kwargs):
    """``run_cycle`` for 3 iterations, reported as stopped by ``no-net-motion``."""
    fields, nodes, positions, settings, stop, mode = args
    cycle = run_cycle(fields, nodes, positions, settings, replace(stop, max_iterations=3),
                      mode, **kwargs)
    cycle.stop_reason = "no-net-motion"
    return cycle


def _schedule(smooth_pair, **keys):
    config = resolve({}, {"multiscale.schedule": SCHEDULE, "multiscale.downsample": False,
                          "prealign": "none", **keys})
    events = []
    outcome = run_schedule(*smooth_pair, config, solver=_quiet_solver, callback=events.append)
    return outcome, events


def test_after_a_quiet_cycle_the_schedule_goes_to_its_last(smooth_pair):
    outcome, events = _schedule(smooth_pair)
    assert QUIET_CYCLES == 1
    assert [c.blur for c in outcome.cycles] == [12, 0]
    assert [c.skipped for c in outcome.cycles] == [[8, 6, 4, 2], []]
    skipped = [e.blur for e in events if e.stage is Stage.CYCLE_SKIPPED]
    assert skipped == [8, 6, 4, 2]  # a progress bar still advances over every cycle
    ends = [e for e in events if e.stage in (Stage.CYCLE_END, Stage.CYCLE_SKIPPED)]
    assert len(ends) == len(SCHEDULE) and all(e.cycles == len(SCHEDULE) for e in ends)
    assert outcome.cycles[-1].positions.shape == (32, 32, 2)


def test_skip_quiet_zero_runs_every_cycle(smooth_pair):
    outcome, events = _schedule(smooth_pair, **{"multiscale.skip_quiet": 0})
    assert [c.blur for c in outcome.cycles] == SCHEDULE
    assert all(c.skipped == [] for c in outcome.cycles)
    assert not any(e.stage is Stage.CYCLE_SKIPPED for e in events)


def test_a_cycle_is_quiet_only_at_full_size_by_net_motion_and_soon(smooth_pair):
    outcome, _ = _schedule(smooth_pair, **{"multiscale.skip_quiet": 0})
    cycle = outcome.cycles[0]  # a CycleEnd has what quiet_cycle reads
    assert cycle.stop_reason == "no-net-motion" and cycle.iterations == 3
    assert quiet_cycle(cycle, 1, 12) and quiet_cycle(cycle, 1, 3)
    assert not quiet_cycle(cycle, 1, 2)  # stopped later than skip_quiet
    assert not quiet_cycle(cycle, 2, 12)  # a downsampled cycle
    assert not quiet_cycle(cycle, 1, 0)  # off
    cycle.stop_reason = "converged"  # hardly moving at all is quiet too
    assert quiet_cycle(cycle, 1, 12) and not quiet_cycle(cycle, 1, 2)
    for reason in ("sad-oscillation", "stalled", "max-iterations"):
        cycle.stop_reason = reason
        assert not quiet_cycle(cycle, 1, 12)


def test_the_thesis_preset_pins_the_skip_off():
    assert resolve({"preset": "thesis"}, {}).multiscale.skip_quiet == 0
    assert resolve({}, {}).multiscale.skip_quiet == 12
    with pytest.raises(Exception, match="skip_quiet"):
        resolve({}, {"multiscale.skip_quiet": -1})


def test_metrics_list_the_skipped_blurs(smooth_pair):
    import jacreg.methods.jacobian as jacobian

    config = resolve({}, {"multiscale.schedule": SCHEDULE, "multiscale.downsample": False,
                          "prealign": "none"})
    original = jacobian.run_schedule
    try:
        jacobian.run_schedule = lambda *a, **k: original(*a, solver=_quiet_solver, **k)
        result = jacobian.register_jacobian(*(np.asarray(im) for im in smooth_pair), config)
    finally:
        jacobian.run_schedule = original
    cycles = result.metrics["cycles"]
    assert [c["blur"] for c in cycles] == [12, 0]
    assert [c["skipped_blurs"] for c in cycles] == [[8, 6, 4, 2], []]


@pytest.mark.parametrize("counts", [[64, 60, 56, 36, 32, 17, 16, 15, 4, 0], [5, 40, 0, 33, 16]])
def test_the_blur_ladder_gives_the_passes_of_gaussian_blur(counts):
    from jacreg.core.preprocess import gaussian_blur
    from jacreg.schedule import BlurLadder

    image = np.random.default_rng(3).random((12, 10))
    ladder = BlurLadder(image)
    for index, count in enumerate(counts):
        later = max(counts[index + 1:], default=0)
        got = ladder.blurred(count, later)
        assert got.dtype == np.float64 and got is not image
        np.testing.assert_array_equal(got, gaussian_blur(image, count))  # bit for bit
        assert max(ladder.checkpoints) <= max(later, 0) and 0 in ladder.checkpoints


def test_the_coarse_step_grows_with_the_image_side_up_to_a_level_pixel():
    from jacreg.core.pyramid import level_step_gain

    assert level_step_gain((256, 256), 2) == 1.0  # the tuned size: unchanged
    assert level_step_gain((200, 900), 4) == 1.0  # the shorter side counts
    assert level_step_gain((1024, 1024), 1) == 1.0  # full-size cycles keep optimize.step
    assert level_step_gain((1024, 1024), 8) == 4.0
    assert level_step_gain((2048, 2048), 2) == 2.0  # at most f: one level pixel per unit step
    assert resolve({}, {}).multiscale.scale_step is True
    assert resolve({"preset": "thesis"}, {}).multiscale.scale_step is False


@pytest.mark.slow  # 0.6 s: a 300 px pair, over the side where the step starts to grow
def test_the_schedule_hands_the_grown_step_to_the_coarse_cycles():
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.random((300, 300)), (0, 0), 6)
    steps = {}

    def solver(fields, nodes, positions, settings, stop, mode, **kwargs):
        steps[positions.shape[0]] = settings.step
        return run_cycle(fields, nodes, positions, settings, replace(stop, max_iterations=1),
                         mode, **kwargs)

    for scale in (True, False):
        config = resolve({}, {"multiscale.schedule": [64, 0], "multiscale.scale_step": scale,
                              "prealign": "none"})
        run_schedule(image, image, config, solver=solver)
        gain = 300 / 256 if scale else 1.0
        assert steps == {150: pytest.approx(0.3 / 2 * gain), 300: 0.3}


@pytest.mark.parametrize("size", [1, 2, 3, 10, 11, 1024, 1025])
def test_the_records_median_is_numpys(size):
    from jacreg.core.optimizer import median_of

    rng = np.random.default_rng(size)
    for dtype in (np.float32, np.float64):
        for _ in range(10):
            values = (rng.standard_normal(size) * rng.random()).astype(dtype)
            values[rng.random(size) < 0.2] = 0.5  # ties
            assert median_of(values) == float(np.median(values))
            assert median_of(values.reshape(1, -1)) == float(np.median(values))
            for zeros in (0.3, 0.5, 0.9):  # the flat pixels' determinants: a block of zeros
                some = values.copy()
                some[rng.random(size) < zeros] = 0.0
                assert median_of(some) == float(np.median(some))
                assert median_of(np.abs(some)) == float(np.median(np.abs(some)))
    with_nan = np.arange(7, dtype=np.float32)
    with_nan[2] = np.nan
    assert np.isnan(median_of(with_nan))


LEVELS = [64, 48, 40, 32, 8, 4, 0]  # on 64 px: factor 2 down to blur 32, then full size


@pytest.fixture
def smooth_pair_64(smooth_pair):
    """The smooth pair at 64 px, large enough for a downsampled level (32 nodes a side)."""
    return tuple(cv2.resize(im, (64, 64), interpolation=cv2.INTER_LINEAR) for im in smooth_pair)


@pytest.mark.parametrize("levels, ran, skipped", [
    (True, [64, 8, 0], [[48, 40, 32], [4], []]),  # /2 skipped to full size, then to the last
    (False, [64, 48, 40, 32, 8, 0], [[]] * 4 + [[4], []]),  # only full-size cycles count
])
def test_a_quiet_downsampled_level_skips_to_the_next_level(smooth_pair_64, levels, ran, skipped):
    config = resolve({}, {"multiscale.schedule": LEVELS, "prealign": "none",
                          "multiscale.skip_quiet_levels": levels,
                          "multiscale.first_downsample_sigma": 1.5})  # blur 8 at full size
    events = []
    outcome = run_schedule(*smooth_pair_64, config, solver=_quiet_solver, callback=events.append)
    assert [c.blur for c in outcome.cycles] == ran
    assert [c.downsample for c in outcome.cycles] == [2 if b >= 32 else 1 for b in ran]
    assert [c.skipped for c in outcome.cycles] == skipped
    ends = [e for e in events if e.stage in (Stage.CYCLE_END, Stage.CYCLE_SKIPPED)]
    assert [e.blur for e in ends] == LEVELS  # every blur is reported, run or skipped
    assert QUIET_LEVEL_CYCLES == 1  # one quiet cycle ends a downsampled level


def test_quiet_levels_count_downsampled_cycles_and_the_thesis_pins_them_off(smooth_pair):
    from jacreg.schedule import skip_ahead

    outcome, _ = _schedule(smooth_pair, **{"multiscale.skip_quiet": 0})
    cycle = outcome.cycles[0]
    assert quiet_cycle(cycle, 2, 12, levels=True) and not quiet_cycle(cycle, 2, 12)
    cycle.records[-1] = replace(cycle.records[-1], iteration=18)
    assert quiet_cycle(cycle, 2, 12, levels=True)  # a coarse level: one window more (6)
    assert not quiet_cycle(cycle, 1, 12, levels=True)
    cycle.records[-1] = replace(cycle.records[-1], iteration=19)
    assert not quiet_cycle(cycle, 2, 12, levels=True)  # later than that
    assert skip_ahead(4, 4) and not skip_ahead(4, 2)  # the rest of the quiet level only
    assert skip_ahead(1, 1) and not skip_ahead(None, 1)  # full size: on to the last cycle
    assert resolve({}, {}).multiscale.skip_quiet_levels is True
    assert resolve({"preset": "thesis"}, {}).multiscale.skip_quiet_levels is False


def test_the_records_median_is_numpys_with_blocks_of_zeros_and_ties():
    from jacreg.core.optimizer import median_of

    rng = np.random.default_rng(7)
    for size in range(1, 40):
        for trial in range(60):
            values = rng.integers(-3, 4, size).astype(np.float32 if trial % 2 else np.float64)
            if trial % 3 == 0:
                values = np.abs(values)  # |det|: no negatives, the zeros first
            assert median_of(values) == float(np.median(values)), values
