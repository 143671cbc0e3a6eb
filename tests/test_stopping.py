"""stop.net_tol (issue 13): a cycle whose nodes go back and forth in place ends.

The rule on synthetic position sequences (whole meshes moved by hand), the
config key, its stop reason in a cycle's metrics, and the thesis preset.
"""

import numpy as np
import pytest

import jacreg
from jacreg.config import core_settings, resolve
from jacreg.core.mesh import identity_positions
from jacreg.core.optimizer import NET_WINDOW, NetMotion, SadOscillation
from jacreg.core.pyramid import level_stop
from jacreg.core.settings import StopSettings
from jacreg.errors import ConfigError


def _verdicts(moves, net_tol, shape=(6, 5)):
    """Stop verdicts for a mesh moved by ``moves[t]`` (H, W, 2) at iteration t + 1.

    The cost falls every iteration (so patience and stall never fire) and
    tol is off: only the net-motion rule can end the sequence.
    """
    positions = identity_positions(shape)
    rule = SadOscillation(StopSettings(patience=10, tol=0.0, net_tol=net_tol), 100.0, positions)
    verdicts = []
    for iteration, move in enumerate(moves, start=1):
        positions = positions + move
        mean_step = float(np.mean(np.hypot(move[..., 0], move[..., 1])))
        verdicts.append(rule.update(iteration, 100.0 - iteration, mean_step, positions))
    return verdicts


def _back_and_forth(count, length=0.5, shape=(6, 5)):
    """Every node steps ``length`` px along x and back, alternately."""
    step = np.zeros((*shape, 2), np.float32)
    step[..., 0] = length
    return [step if t % 2 == 0 else -step for t in range(count)]


def test_nodes_stepping_back_and_forth_stop_the_cycle_at_the_first_window():
    verdicts = _verdicts(_back_and_forth(20), net_tol=0.01)
    assert verdicts[:NET_WINDOW - 1] == [None] * (NET_WINDOW - 1)
    assert verdicts[NET_WINDOW - 1] == "no-net-motion"


def test_nodes_travelling_steadily_do_not_stop_however_short_their_steps():
    rng = np.random.default_rng(3)
    direction = rng.normal(size=(6, 5, 2)).astype(np.float32)
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    moves = [np.float32(0.02) * direction] * 30  # 0.02 px per iteration > net_tol 0.01
    assert _verdicts(moves, net_tol=0.01) == [None] * 30
    # the same steps at 0.005 px per iteration are standing still for net_tol 0.01
    assert _verdicts([np.float32(0.005) * direction] * 30, net_tol=0.01)[NET_WINDOW - 1] == (
        "no-net-motion")


def test_a_drift_under_an_oscillation_counts_by_its_net_motion_alone():
    shape = (6, 5)
    drift = np.zeros((*shape, 2), np.float32)
    drift[..., 1] = 0.03  # 0.03 px per iteration along y, under a 0.5 px back-and-forth
    moves = [move + drift for move in _back_and_forth(24, shape=shape)]
    assert _verdicts(moves, net_tol=0.02) == [None] * 24
    assert _verdicts(moves, net_tol=0.04)[NET_WINDOW - 1] == "no-net-motion"


def test_net_motion_measures_net_and_path_over_the_window():
    positions = identity_positions((4, 4))
    motion = NetMotion(positions, window=4)
    results = []
    for move in [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, 2.0)] * 2:
        positions = positions + np.array(move, np.float32)
        results.append(motion.update(positions, float(np.hypot(*move))))
    assert results[:3] == [None] * 3 and results[4:7] == [None] * 3
    assert results[3] == pytest.approx((3.0, 5.0))  # net (0, 3), path 1 + 1 + 1 + 2
    assert results[7] == pytest.approx((3.0, 5.0))  # the second window starts at the first's end


def test_the_rule_is_off_without_positions_or_at_zero():
    assert _verdicts(_back_and_forth(20), net_tol=0.0) == [None] * 20
    rule = SadOscillation(StopSettings(tol=0.0, net_tol=0.01), 100.0)  # no positions given
    assert rule.motion is None


def test_the_config_key_and_the_thesis_preset():
    assert core_settings(resolve({}, {"stop.net_tol": 0.01})).stop.net_tol == 0.01
    with pytest.raises(ConfigError, match="net_tol"):
        resolve({}, {"stop.net_tol": -1})
    thesis = resolve({"preset": "thesis"}, {"stop.net_tol": 0.5})  # the user's value wins
    assert thesis.stop.net_tol == 0.5
    assert resolve({"preset": "thesis"}, {}).stop.net_tol == 0.0  # the preset pins it off


def test_the_rule_counts_in_full_size_cycles_only():
    stop = StopSettings(net_tol=0.01, net_tol_downsampled=False)
    assert level_stop(stop, 1).net_tol == 0.01 and level_stop(stop, 4).net_tol == 0.0


def test_on_a_downsampled_level_net_tol_is_in_image_pixels():
    stop = StopSettings(net_tol=0.01)  # net_tol_downsampled by default
    assert level_stop(stop, 1).net_tol == 0.01
    assert level_stop(stop, 4).net_tol == pytest.approx(0.0025)  # 0.01 image px in level px
    assert level_stop(stop, 4).stall == 0
    assert resolve({"preset": "thesis"}, {}).stop.net_tol_downsampled is False


def test_a_registration_records_the_stop_reason():
    y, x = np.mgrid[0:32, 0:32].astype(np.float32)
    reference = np.exp(-((x - 15) ** 2 + (y - 16) ** 2) / 40.0)
    matching = np.exp(-((x - 16) ** 2 + (y - 16) ** 2) / 40.0)
    settings = {"multiscale.enabled": False, "preprocess.blur.count": 2, "prealign": "none",
                "stop.max_iterations": 200, "stop.patience": 1000, "stop.tol": 0.0}
    loose = jacreg.register(reference, matching, {**settings, "stop.net_tol": 10.0})
    assert loose.metrics["cycles"][0]["stop_reason"] == "no-net-motion"
    assert loose.metrics["cycles"][0]["iterations"] == NET_WINDOW
    off = jacreg.register(reference, matching, {**settings, "stop.net_tol": 0.0})
    assert off.metrics["cycles"][0]["stop_reason"] == "max-iterations"


def test_the_rule_is_on_by_default():
    # measured (issue 13): mono mean EPE ratio 0.1197 -> 0.1136, multi 0.656 -> 0.660,
    # a default 256 px run 0.37-0.64x the time
    assert StopSettings().net_tol == 0.004
    assert resolve({}, {}).stop.net_tol == 0.004
