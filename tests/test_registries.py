"""The core's registries of parts against the config schema, and a part added in a test."""

from __future__ import annotations

from dataclasses import fields
from typing import get_args

import numpy as np
import pytest

import jacreg
from jacreg.config import (
    MultiscaleConfig,
    OptimizeConfig,
    RegularizationConfig,
    RunConfig,
    StopConfig,
    core_settings,
    resolve,
)
from jacreg.core.couplings import COUPLINGS
from jacreg.core.objectives import OBJECTIVES, Objective
from jacreg.core.regularizers import REGULARIZERS
from jacreg.core.settings import (
    MultiscaleSettings,
    RegularizationSettings,
    StepSettings,
    StopSettings,
)

#: A short run on 32x32 images.
QUICK = {"preprocess.blur.count": 4, "multiscale.step": 2, "stop.max_iterations": 15}


def _choices(model, name: str) -> set[str]:
    return set(get_args(model.model_fields[name].annotation))


def test_config_literals_are_the_registries_keys():
    assert _choices(OptimizeConfig, "objective") == set(OBJECTIVES)
    assert _choices(RegularizationConfig, "kind") == set(REGULARIZERS)
    assert _choices(RunConfig, "mode") == set(COUPLINGS)


@pytest.mark.parametrize(("settings", "model"), [
    (StepSettings, OptimizeConfig), (RegularizationSettings, RegularizationConfig),
    (StopSettings, StopConfig), (MultiscaleSettings, MultiscaleConfig),
])
def test_settings_have_the_config_fields_and_defaults(settings, model):
    assert [item.name for item in fields(settings)] == list(model.model_fields)
    defaults = model()
    for item in fields(settings):
        value = getattr(defaults, item.name)
        if isinstance(value, list):
            value = tuple(value)
        if item.name != "regularization":
            assert getattr(settings(), item.name) == value, item.name


def test_core_settings_carry_every_value_over():
    config = resolve({"preset": "thesis", "mode": "local-rigid"}, {"optimize.step": 0.25})
    core = core_settings(config)
    assert core.mode == "local-rigid"
    assert core.step.step == 0.25 and core.step.objective == "determinant"
    assert core.step.regularization.information_unit == "8-bit"
    assert core.stop == StopSettings(patience=10, max_iterations=500, tol=1e-3, stall=0,
                                     net_tol=0.0, net_tol_downsampled=False)  # thesis: off
    assert core.preprocess.perona_malik.conductance_scale == "relative"
    assert core.multiscale.downsample is False


class IntensityOnly(Objective):
    """Plain SSD of intensities: no gradient term, only the intensity term ``w (R - M)^2``."""

    calls = 0

    def cost_factors(self, gradient, m_x, m_y, det, direction_only):
        IntensityOnly.calls += 1
        zero = np.zeros(gradient.shape, np.float32)
        return (None if direction_only else zero.copy()), zero, zero.copy()


def _with_objective(overrides: dict, name: str) -> RunConfig:
    # the config's Literal does not know the test's key: set it past validation
    config = resolve({}, overrides)
    return config.model_copy(update={"optimize": config.optimize.model_copy(
        update={"objective": name})})


def _blob(cx: float) -> np.ndarray:
    y, x = np.mgrid[0:32, 0:32]
    return 0.1 + 0.5 * np.exp(-((x - cx) ** 2 + (y - 16.0) ** 2) / 30.0)  # within [0, 1]


def test_a_toy_objective_registers_with_one_entry(monkeypatch):
    monkeypatch.setitem(OBJECTIVES, "ssd", IntensityOnly())
    IntensityOnly.calls = 0
    config = _with_objective({**QUICK, "optimize.intensity_weight": 1000.0}, "ssd")
    result = jacreg.register(_blob(15.0), _blob(16.0), config)
    assert IntensityOnly.calls > 0  # the registry's class did the work
    assert result.metrics["mse_after"] < 0.5 * result.metrics["mse_before"]
    # the matching blob sits 1 px right of the reference one: a node carries its matching
    # intensity to where the reference has it, so the nodes near the centre go 1 px left
    moved = result.final[12:20, 12:20, 0] - result.original[12:20, 12:20, 0]
    assert -1.5 < float(moved.mean()) < -0.5


@pytest.mark.parametrize("mode", sorted(COUPLINGS))
@pytest.mark.parametrize("objective", sorted(OBJECTIVES))
def test_identical_images_do_not_move(objective, mode):
    config = resolve({"mode": mode}, {**QUICK, "optimize.objective": objective})
    image = _blob(15.5) + 0.3 * _blob(8.0) - 0.03
    result = jacreg.register(image, image, config)
    assert np.array_equal(result.final, result.original)


def test_the_toy_objective_leaves_identical_images_alone(monkeypatch):
    monkeypatch.setitem(OBJECTIVES, "ssd", IntensityOnly())
    image = _blob(15.5)
    result = jacreg.register(image, image, _with_objective(QUICK, "ssd"))
    assert np.array_equal(result.final, result.original)
