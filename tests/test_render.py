"""Rasterising the mesh (METHOD section 7)."""

import cv2
import numpy as np

from jacreg.core.mesh import FILL_VALUE, identity_positions, render
from jacreg.io import read_image

from .conftest import sample_paths


def test_identity_mesh_renders_the_matching_image_exactly():
    matching = np.random.default_rng(0).random((17, 23))
    out = render(matching, identity_positions(matching.shape))
    np.testing.assert_array_equal(out.warped, matching)
    assert out.covered.all()
    np.testing.assert_array_equal(out.field, 0.0)


def test_integer_shift_renders_the_shifted_image():
    matching = np.random.default_rng(1).random((20, 20))
    positions = identity_positions(matching.shape)
    positions[..., 0] += 3
    positions[..., 1] -= 2
    out = render(matching, positions)
    np.testing.assert_array_equal(out.warped[:-2, 3:], matching[2:, :-3])
    assert np.all(out.warped[-2:, :] == FILL_VALUE) and np.all(out.warped[:, :3] == FILL_VALUE)
    np.testing.assert_allclose(out.field[..., 0], -3)
    np.testing.assert_allclose(out.field[..., 1], 2)


def test_field_reproduces_warped_with_remap_on_a_sample():
    matching = read_image(sample_paths("phantom_rot10")["matching"])
    h, w = matching.shape
    positions = identity_positions(matching.shape)
    # a smooth, fold-free deformation of up to ~1.5 px
    positions[..., 0] += 1.5 * np.sin(positions[..., 1] / 6.0)
    positions[..., 1] += 1.0 * np.cos(positions[..., 0] / 7.0)
    out = render(matching, positions)
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    remapped = cv2.remap(matching.astype(np.float32), gx + out.field[..., 0],
                         gy + out.field[..., 1], cv2.INTER_LINEAR)
    diff = np.abs(remapped - out.warped)[out.covered]
    assert out.covered.mean() > 0.9
    # triangle-linear vs bilinear interpolation of the same map: small differences only
    assert diff.mean() < 0.02 and diff.max() < 0.25
