"""The thesis preset's readings (issue 16, METHOD sections 1-3).

ITK's relative Perona-Malik conductance, forward-difference gradients, the
information weight in 8-bit units, and what they do on the textured 32 px
photograph pair ``samples/32/photo_translation``.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from jacreg.config import RunConfig, resolve
from jacreg.core.objectives import EIGHT_BIT_INFORMATION, node_features
from jacreg.core.preprocess import perona_malik, relative_conductance
from jacreg.core.sampling import image_gradient
from jacreg.methods import register

PHOTO = Path(__file__).parents[1] / "samples" / "32" / "photo_translation"

#: Step heights of the staircase image, on the [0, 1] scale, and their columns.
STEP_HEIGHTS = (0.02, 0.05, 0.1, 0.2, 0.4)
STEP_COLUMNS = (5, 11, 17, 23, 29)


def _photo(name: str = "reference") -> np.ndarray:
    return cv2.imread(str(PHOTO / f"{name}.png"), cv2.IMREAD_GRAYSCALE) / 255.0


def _staircase() -> np.ndarray:
    """32 x 32 vertical steps of increasing height, with a little fixed noise."""
    image = np.zeros((32, 32))
    for column, height in zip(STEP_COLUMNS, STEP_HEIGHTS, strict=True):
        image[:, column:] += height
    return image + np.random.default_rng(0).normal(0.0, 0.01, image.shape)


def _surviving_share(image: np.ndarray) -> np.ndarray:
    """Each step's remaining jump as a share of its height (1 = kept, 0 = gone)."""
    jumps = [image[:, c].mean() - image[:, c - 1].mean() for c in STEP_COLUMNS]
    return np.array(jumps) / np.array(STEP_HEIGHTS)


def _plateau_share(image: np.ndarray) -> float:
    """Share of pixels whose gradient is below one 8-bit gray level per pixel."""
    grad_y, grad_x = np.gradient(image)
    return float(np.mean(np.hypot(grad_x, grad_y) < 1.0 / 255.0))


def _itk_diffusion(image: np.ndarray, iterations: int, dt: float) -> np.ndarray:
    sitk = pytest.importorskip("SimpleITK")
    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    out = sitk.GradientAnisotropicDiffusion(
        sitk.GetImageFromArray(image), timeStep=dt, conductanceParameter=0.2,
        conductanceScalingUpdateInterval=1, numberOfIterations=iterations)
    return sitk.GetArrayFromImage(out)


def test_relative_conductance_is_sqrt2_c_rms_with_zero_flux_border():
    ramp = np.tile(np.arange(6, dtype=np.float64), (4, 1))  # I_x = 1, I_y = 0
    padded = np.pad(ramp, 1, mode="edge")
    # central differences with the border replicated: 1 inside, 1/2 on the two end columns
    mean_square = (4 * 4 * 1.0 + 2 * 4 * 0.25) / 24
    assert relative_conductance(padded, 0.2) == pytest.approx(np.sqrt(2 * mean_square) * 0.2)


def test_relative_conductance_keeps_the_same_steps_as_itk():
    # ITK's discretisation (half-point gradients) differs; what the conductance
    # decides must not: the same steps survive, each within 0.1 of its height
    image = _staircase()
    ours = _surviving_share(perona_malik(image, iterations=100, conductance=0.2, dt=0.125,
                                         conductance_scale="relative"))
    theirs = _surviving_share(_itk_diffusion(image, 100, 0.125))
    np.testing.assert_array_equal(ours > 0.5, theirs > 0.5)
    assert (ours > 0.5).tolist() == [False, True, True, True, True]
    np.testing.assert_allclose(ours, theirs, atol=0.1)


def test_relative_conductance_plateaus_match_itk_on_the_photo():
    photo = _photo()
    ours = perona_malik(photo, iterations=1000, conductance=0.2, dt=0.125,
                        conductance_scale="relative")
    theirs = _itk_diffusion(photo, 1000, 0.125)
    assert abs(_plateau_share(ours) - _plateau_share(theirs)) < 0.1
    assert abs((ours.max() - ours.min()) - (theirs.max() - theirs.min())) < 0.1


def test_thesis_preset_perona_malik_keeps_edges_and_forms_plateaus():
    pm = RunConfig.model_validate({}).preprocess.perona_malik  # defaults, for the contrast
    preset = resolve({"preset": "thesis"}).preprocess.perona_malik
    assert (preset.conductance_scale, preset.conductance, preset.dt) == ("relative", 0.2, 0.125)
    photo = _photo()
    kwargs = dict(iterations=1000, conductance=preset.conductance, dt=preset.dt,
                  function=preset.function)
    out = perona_malik(photo, conductance_scale=preset.conductance_scale, **kwargs)
    assert out.max() - out.min() > 0.4
    assert _plateau_share(out) > 0.3
    assert _plateau_share(photo) < 0.1  # the plateaus are the filter's
    # the absolute reading of the same K turns the photo into a smooth gray ramp
    flat = perona_malik(photo, conductance_scale=pm.conductance_scale, **kwargs)
    assert flat.max() - flat.min() < 0.15
    assert np.hypot(*np.gradient(flat)).max() < 0.01


def test_forward_differences_on_a_ramp_and_their_zero_border():
    ramp = 0.3 * np.arange(5)[None, :] + 0.1 * np.arange(4)[:, None]  # (4, 5)
    grad_x, grad_y = image_gradient(ramp, "forward")
    np.testing.assert_allclose(grad_x[:, :-1], 0.3)
    np.testing.assert_allclose(grad_y[:-1], 0.1)
    assert not grad_x[:, -1].any() and not grad_y[-1].any()
    # the thesis's range: an 8-bit black/white step gives 255 sqrt(2) on the diagonal
    corner = np.zeros((5, 5))
    corner[3:, :] = 255
    corner[:, 3:] = 255
    gx, gy = image_gradient(corner, "forward")
    assert np.hypot(gx, gy).max() == pytest.approx(255 * np.sqrt(2))
    cx, cy = image_gradient(corner)  # central: half-steps away from the border
    assert np.hypot(cx, cy)[1:-1, 1:-1].max() < 200


def test_forward_gradient_is_the_thesis_preset_and_not_the_default():
    assert RunConfig.model_validate({}).optimize.gradient == "central"
    assert resolve({"preset": "thesis"}).optimize.gradient == "forward"


def test_information_weight_in_8_bit_units():
    photo = _photo()
    default = RunConfig.model_validate({}).optimize
    thesis = resolve({"preset": "thesis"}).optimize
    assert default.regularization.information_unit == "unit"
    assert thesis.regularization.information_unit == "8-bit"
    unit = node_features(photo, default)
    eight = node_features(photo, thesis)
    assert unit.information_scale == 1.0
    assert eight.information_scale == pytest.approx(1 / 255)
    assert EIGHT_BIT_INFORMATION == pytest.approx(1 / 255)
    # the same weight computed on 0..255 intensities: |gM| x255, |d| x255^2
    grad_x, grad_y = image_gradient(photo * 255, "forward")
    gm_255 = np.hypot(grad_x, grad_y)
    det_scale = 255.0**2
    w_255 = gm_255 / det_scale  # for a unit |d| on the [0, 1] scale
    np.testing.assert_allclose(w_255, eight.grad_norm * eight.information_scale, rtol=1e-5,
                               atol=1e-9)


def test_keep_inside_is_an_option_off_in_the_thesis_preset():
    assert RunConfig.model_validate({}).optimize.keep_inside is True
    assert resolve({"preset": "thesis"}).optimize.keep_inside is False


def _moved(settings: dict, multiscale: bool = False) -> np.ndarray:
    cfg = resolve({"preset": "thesis", "multiscale": {"enabled": multiscale}}, settings)
    result = register(_photo("reference"), _photo("matching"), cfg)
    return np.hypot(*np.moveaxis(result.final - result.original, -1, 0))


def _ring_and_inner(moved: np.ndarray) -> tuple[float, float]:
    ring = np.concatenate([moved[0], moved[-1], moved[1:-1, 0], moved[1:-1, -1]])
    return float(ring.mean()), float(moved[1:-1, 1:-1].mean())


def test_thesis_preset_border_without_forward_neighbour_barely_moves():
    # forward differences vanish on the last row: those nodes stay nearly still
    moved = _moved({})
    inner = moved[1:-1, 1:-1].mean()
    assert moved[-1, 1:-1].mean() < 0.5 * inner
    # with central differences (today's default) the same row moves like the inner nodes
    central = _moved({"optimize.gradient": "central"})
    assert central[-1, 1:-1].mean() > 0.5 * central[1:-1, 1:-1].mean()


def test_thesis_preset_outer_ring_moves_less_than_half_the_inner_nodes():
    # the preset's fields read zero beyond the image, so a node that leaves it stops; with
    # replicated borders the top row and left column slide out of the image instead
    ring, inner = _ring_and_inner(_moved({}, multiscale=True))
    assert ring < 0.5 * inner
    ring_replicated, inner_replicated = _ring_and_inner(
        _moved({"optimize.outside": "replicate"}, multiscale=True))
    assert ring_replicated > inner_replicated
