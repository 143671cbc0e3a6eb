"""Checks of the committed sample pairs in ``samples/``.

Field convention under test: ``reference(x) = matching(x + u(x))``, i.e.
``cv2.remap(matching, gx + u[..., 0], gy + u[..., 1], cv2.INTER_LINEAR)``
approximates ``reference``.
"""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

SAMPLES = Path(__file__).parents[1] / "samples"
MANIFEST = json.loads((SAMPLES / "manifest.json").read_text())
MONO = [e for e in MANIFEST if e.get("modality", "mono") == "mono"]
# multi-modal pairs are checked in tests/test_similarity.py (in the matching's contrast)
SMALL = [e for e in MONO if e["size"] in (32, 64)]

# At 32 px the 5 degree rotation moves the interior by < 1 px on average; the
# bilinear interpolation error of the sub-pixel thin skull is then as large
# as the raw identity difference, so only the smoothed comparison applies.
TINY_RAW = {(32, "phantom_rot05")}


def entry_id(entry):
    """Readable pytest id of a manifest entry."""
    return f"{entry['size']}-{entry['pair']}"


def load(entry):
    """Load ``(reference, matching, field)`` of a manifest entry."""
    reference = cv2.imread(str(SAMPLES / entry["reference"]), cv2.IMREAD_UNCHANGED)
    matching = cv2.imread(str(SAMPLES / entry["matching"]), cv2.IMREAD_UNCHANGED)
    field = np.load(SAMPLES / entry["field"])
    return reference, matching, field


def remap(matching, field):
    """Resample ``matching`` at ``x + field(x)`` with bilinear interpolation."""
    h, w = matching.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(matching, gx + field[..., 0], gy + field[..., 1], cv2.INTER_LINEAR)


def interior_mad(a, b, border=0.1):
    """Mean absolute difference with a ``border`` fraction excluded per side."""
    h, w = a.shape
    bh, bw = int(round(border * h)), int(round(border * w))
    diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
    return diff[bh : h - bh, bw : w - bw].mean()


def test_manifest_lists_every_size_and_pair(make_samples):
    keys = [(e["size"], e["pair"]) for e in MANIFEST]
    assert len(keys) == len(set(keys))
    keys = {(e["size"], e["pair"]) for e in MONO}
    # the phantom pairs at every size, the real-image pairs from 64 px up
    assert keys == ({(s, p) for s in (32, 64, 128, 256) for p in make_samples.PAIRS}
                    | {(s, p) for s in (64, 128, 256) for p in make_samples.REAL_PAIRS})


def test_manifest_names_the_source_of_every_pair(make_samples):
    real = {e["pair"] for e in MANIFEST if e["source"] == "real"}
    assert real == {"photo_translation", "photo_channels", "mri_elastic", "histology_elastic",
                    "histology_stains"}
    assert {e["source"] for e in MANIFEST} == {"real", "synthetic"}
    stains = [e for e in MANIFEST if e["pair"] == "histology_stains"]
    assert {e["size"] for e in stains} == {64, 128, 256}
    assert {e["modality"] for e in stains} == {"multi"}


@pytest.mark.parametrize("pair", ["mri_elastic", "histology_elastic", "histology_stains"])
def test_generator_reproduces_committed_64px_real_pairs(make_samples, pair):
    """The real-image pairs at 64 px (histology needs scikit-image, a dev-only extra)."""
    if pair.startswith("histology"):
        pytest.importorskip("skimage")
    entry = next(e for e in MANIFEST if e["size"] == 64 and e["pair"] == pair)
    reference, matching, field = make_samples.make_pair(pair, 64)
    committed_ref, committed_mat, committed_field = load(entry)
    np.testing.assert_array_equal(reference, committed_ref)
    np.testing.assert_array_equal(matching, committed_mat)
    np.testing.assert_allclose(field, committed_field, rtol=0, atol=1e-5)


def test_real_pairs_rotate_and_deform(make_samples):
    """Their field is the elastic bumps plus a 3 degree rotation (a mean curl)."""
    field = load(next(e for e in MANIFEST if e["size"] == 128 and e["pair"] == "mri_elastic"))[2]
    assert 7.0 < np.hypot(field[..., 0], field[..., 1]).max() < 9.0
    dux_dy = np.gradient(field[..., 0].astype(np.float64), axis=0)
    duy_dx = np.gradient(field[..., 1].astype(np.float64), axis=1)
    # the bumps vanish at the border, so their curl averages to zero over the image; what
    # is left is the rotation's, 2 sin(3 deg)
    assert abs((duy_dx - dux_dy).mean() - 2 * np.sin(np.deg2rad(3.0))) < 0.005


@pytest.mark.parametrize("entry", MANIFEST, ids=entry_id)
def test_pair_files(entry):
    for key in ("reference", "matching", "field"):
        assert (SAMPLES / entry[key]).is_file(), entry[key]
    reference, matching, field = load(entry)
    size = entry["size"]
    for image in (reference, matching):
        assert image is not None
        assert image.dtype == np.uint8
        assert image.shape == (size, size)
    assert field.dtype == np.float32
    assert field.shape == (size, size, 2)
    assert np.isfinite(field).all()


@pytest.mark.parametrize("entry", SMALL, ids=entry_id)
def test_field_aligns_matching_to_reference(entry):
    reference, matching, field = load(entry)
    warped = remap(matching, field)

    # Raw comparison, as the registration code would do it.
    if (entry["size"], entry["pair"]) not in TINY_RAW:
        identity = interior_mad(reference, matching)
        remapped = interior_mad(reference, warped)
        assert remapped <= 0.6 * identity, (identity, remapped)

    # After a 1 px smoothing that suppresses sub-pixel interpolation error.
    def smooth(image):
        return cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)

    identity = interior_mad(smooth(reference), smooth(matching))
    remapped = interior_mad(smooth(reference), smooth(warped))
    assert remapped <= 0.5 * identity, (identity, remapped)


@pytest.mark.parametrize("entry", [e for e in MANIFEST if e["size"] == 32], ids=entry_id)
def test_generator_reproduces_committed_32px_pairs(make_samples, entry):
    reference, matching, field = make_samples.make_pair(entry["pair"], entry["size"])
    committed_ref, committed_mat, committed_field = load(entry)
    np.testing.assert_array_equal(reference, committed_ref)
    np.testing.assert_array_equal(matching, committed_mat)
    assert field.dtype == np.float32
    np.testing.assert_allclose(field, committed_field, rtol=0, atol=1e-5)
