"""Multi-modal registration: the multi-modal samples, the similarity terms and their checks."""

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

SAMPLES = Path(__file__).parents[1] / "samples"
MULTI = [e for e in json.loads((SAMPLES / "manifest.json").read_text())
         if e.get("modality") == "multi"]


@pytest.fixture(scope="module")
def make_samples():
    """The sample generator, imported from its path."""
    spec = importlib.util.spec_from_file_location("make_samples", SAMPLES / "make_samples.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _interior_mad(a, b):
    """Mean absolute difference without a 10 % border (float64)."""
    h = a.shape[0] // 10
    return np.abs(a.astype(np.float64) - b.astype(np.float64))[h:-h, h:-h].mean()


def test_multimodal_samples_cover_every_pair_at_32_to_128_px(make_samples):
    keys = {(e["size"], e["pair"]) for e in MULTI}
    assert keys == {(s, p) for s in (32, 64, 128) for p in make_samples.MULTIMODAL_PAIRS}


@pytest.mark.parametrize("entry", [e for e in MULTI if e["size"] <= 64],
                         ids=lambda e: f"{e['size']}-{e['pair']}")
def test_multimodal_field_aligns_in_the_matching_contrast(make_samples, entry):
    """The field aligns the matching image with the reference seen in the matching's contrast,
    while the raw intensities of the pair differ (another modality)."""
    reference, matching, field, companion = make_samples.multimodal_pair(entry["pair"],
                                                                         entry["size"])
    np.testing.assert_array_equal(matching, cv2.imread(str(SAMPLES / entry["matching"]), 0))
    warped = make_samples.warp_matching(matching, field)
    blur = [cv2.GaussianBlur(im.astype(np.float32), (0, 0), 1.0)
            for im in (companion, matching, warped)]
    assert _interior_mad(blur[0], blur[2]) <= 0.5 * _interior_mad(blur[0], blur[1])
    # the contrast differs: reference and companion are far apart at the identity
    assert _interior_mad(reference, companion) > 10.0
