"""Perona–Malik and the repeated 3x3 blur (METHOD section 1)."""

import cv2
import numpy as np
import pytest

from jacreg.config import PreprocessConfig
from jacreg.core.preprocess import blur_pair, diffuse_pair, gaussian_blur, perona_malik


def _noisy_step(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    clean = np.zeros((32, 32))
    clean[:, 16:] = 0.8
    noise = np.random.default_rng(seed).normal(0, 0.02, clean.shape)
    return clean, clean + noise


def test_perona_malik_keeps_edge_and_flattens_noise():
    clean, noisy = _noisy_step()
    out = perona_malik(noisy, iterations=50, conductance=0.2)
    # noise inside the flat halves shrinks a lot ...
    assert out[:, 2:13].std() < 0.3 * noisy[:, 2:13].std()
    # ... while the 0.8 step between columns 15 and 16 survives almost whole
    step = out[:, 16].mean() - out[:, 15].mean()
    assert step > 0.7


def test_perona_malik_zero_iterations_is_identity():
    _, noisy = _noisy_step()
    np.testing.assert_array_equal(perona_malik(noisy, iterations=0), noisy)


def test_thousand_iterations_form_plateaus():
    y, x = np.mgrid[0:32, 0:32]
    image = 0.5 + 0.3 * np.sin(x / 5.0) * np.cos(y / 7.0)
    image = image + np.random.default_rng(1).normal(0, 0.01, image.shape)

    def flat_fraction(a):
        gy, gx = np.gradient(a)
        return np.mean(np.hypot(gx, gy) < 1e-3)

    out = perona_malik(image, iterations=1000, conductance=0.2)
    assert flat_fraction(out) > flat_fraction(image) + 0.2


def test_relative_conductance_runs_and_differs():
    _, noisy = _noisy_step()
    a = perona_malik(noisy, iterations=20, conductance=0.2)
    b = perona_malik(noisy, iterations=20, conductance=0.2, conductance_scale="relative")
    assert not np.allclose(a, b)


@pytest.mark.parametrize("count", [1, 3, 7])
def test_blur_count_is_repeated_3x3_gaussian(count):
    image = np.random.default_rng(2).random((20, 24))
    expected = image.copy()
    kernel = cv2.getGaussianKernel(3, 0)
    for _ in range(count):
        expected = cv2.sepFilter2D(expected, -1, kernel, kernel, borderType=cv2.BORDER_REPLICATE)
    np.testing.assert_allclose(gaussian_blur(image, count), expected, atol=1e-12)


def test_blur_count_zero_is_identity():
    image = np.random.default_rng(3).random((10, 10))
    np.testing.assert_array_equal(gaussian_blur(image, 0), image)


def test_apply_to_one_image_only():
    ref = np.random.default_rng(4).random((16, 16))
    mat = np.random.default_rng(5).random((16, 16))
    out_ref, out_mat = blur_pair(ref, mat, 3, "matching")
    np.testing.assert_array_equal(out_ref, ref)
    assert not np.allclose(out_mat, mat)
    config = PreprocessConfig.model_validate(
        {"perona_malik": {"iterations": 5, "apply_to": "reference"}}
    )
    d_ref, d_mat = diffuse_pair(ref, mat, config)
    assert not np.allclose(d_ref, ref)
    np.testing.assert_array_equal(d_mat, mat)
