"""The public API: a short ``__all__``, ``jacreg.flow``, and the docstring examples as doctests."""

from __future__ import annotations

import doctest
import inspect

import numpy as np
import pytest

import jacreg
import jacreg.methods
from jacreg.methods import FLOW_KEYS

from .conftest import FAST


def test_the_public_names_are_few_and_all_importable():
    assert len(jacreg.__all__) <= 15
    assert {"register", "Registration", "flow", "load_config", "run_experiment", "run_sweep",
            "__version__", "JacregError", "UsageError", "ConfigError", "ImageError",
            "RunError"} <= set(jacreg.__all__)
    assert all(hasattr(jacreg, name) for name in jacreg.__all__)


@pytest.mark.parametrize("module", [jacreg, jacreg.methods])
def test_docstring_examples_run(module):
    outcome = doctest.testmod(module, optionflags=doctest.ELLIPSIS, verbose=False)
    assert outcome.attempted > 0 and outcome.failed == 0


def test_flow_is_the_field_of_register(smooth_pair):
    reference, matching = smooth_pair
    field = jacreg.flow(reference, matching, blur_count=4, multiscale=True, max_iterations=60,
                        multiscale__step=2)
    result = jacreg.register(reference, matching, FAST)
    assert field.shape == (32, 32, 2) and field.dtype == np.float32
    np.testing.assert_array_equal(field, result.field)


def test_flow_keywords_are_keyword_only_and_documented_with_their_config_key():
    parameters = inspect.signature(jacreg.flow).parameters
    doc = inspect.getdoc(jacreg.flow)
    for name, key in FLOW_KEYS.items():
        assert parameters[name].kind is inspect.Parameter.KEYWORD_ONLY
        assert parameters[name].default is None  # None: the config's (or the preset's) value
        assert f"``{key}``" in doc


def test_flow_keeps_the_preset_where_a_keyword_is_not_given(smooth_pair):
    reference, matching = smooth_pair
    thesis = jacreg.flow(reference, matching, preset="thesis", max_iterations=5,
                         blur_count=2, multiscale=False)
    same = jacreg.register(reference, matching, {"preset": "thesis", "stop.max_iterations": 5,
                                                 "preprocess.blur.count": 2,
                                                 "multiscale.enabled": False}).field
    np.testing.assert_array_equal(thesis, same)
    plain = jacreg.flow(reference, matching, max_iterations=5, blur_count=2, multiscale=False)
    assert not np.array_equal(thesis, plain)  # the preset did change the run
