"""The compiled kernels must never stand in for a similarity term they do not implement."""

import numpy as np
import pytest

from jacreg.core import kernels
from jacreg.core.objectives import compiled_applies, node_features
from jacreg.core.settings import StepSettings


@pytest.mark.parametrize("similarity", ["ncc", "mi"])
def test_no_kernel_for_ncc_or_mi_terms(monkeypatch, similarity):
    monkeypatch.setattr(kernels, "available", lambda nodes=None: True)
    rng = np.random.default_rng(0)
    matching = rng.random((16, 16)).astype(np.float32)
    ssd = StepSettings()
    other = StepSettings(similarity=similarity)
    assert compiled_applies(node_features(matching, ssd), ssd, 16 * 16)
    assert not compiled_applies(node_features(matching, other), other, 16 * 16)
