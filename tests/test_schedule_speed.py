"""Issue 13 (speed, the registration itself): faster paths that keep the values."""

import numpy as np
import pytest

from jacreg.core.mesh import clip_near_identity, identity_positions
from jacreg.core.similarity import clip_displacement


@pytest.mark.parametrize("shape, fraction", [((17, 29), 0.25), ((40, 12), 0.05), ((8, 8), 0.0)])
def test_the_broadcast_clip_gives_clip_displacements_values(shape, fraction):
    rng = np.random.default_rng(sum(shape))
    target = identity_positions(shape) + rng.normal(0, 6, (*shape, 2)).astype(np.float32)
    expected = clip_displacement(target.copy(), fraction)
    got = clip_near_identity(target, fraction)
    assert got is target  # in place, as the optimizer uses it
    np.testing.assert_array_equal(got, expected)
    moved = np.abs(got - identity_positions(shape)).max()
    assert moved <= fraction * max(shape) + 1e-5



@pytest.mark.parametrize("blur, factor", [(64, 4), (36, 2), (5, 2), (1, 2), (0, 4)])
def test_the_level_blur_has_the_full_size_passes_variance(blur, factor):
    from jacreg.core.pyramid import level_blur

    delta = np.zeros((41, 41))
    delta[20, 20] = 1.0
    out = level_blur(delta, blur, factor)
    offsets = np.arange(41) - 20.0
    assert out.sum() == pytest.approx(1.0)
    assert float((out.sum(axis=0) * offsets ** 2).sum()) == pytest.approx(blur / (2 * factor ** 2))


@pytest.mark.parametrize("blur, factor, bound", [
    (64, 4, 0.01), (32, 2, 0.01),  # the blur spans over a level pixel: nearly the same
    (48, 8, 0.05), (64, 16, 0.1),  # a fraction of one (large images): the box dominates
])
def test_blurring_on_the_level_is_blurring_at_full_size_then_downsampling(blur, factor, bound):
    import cv2

    from jacreg.core.preprocess import gaussian_blur
    from jacreg.core.pyramid import downsample, level_blur

    rng = np.random.default_rng(blur)
    image = cv2.GaussianBlur(rng.random((128, 128)), (0, 0), 2.0)  # texture at every scale
    image += rng.random((128, 128)) * 0.2
    level = (128 // factor, 128 // factor)
    full = downsample(gaussian_blur(image, blur), level)
    inner = (slice(2, -2), slice(2, -2))  # the borders replicate different pixels
    error = np.abs(level_blur(downsample(image, level), blur, factor) - full)[inner].mean()
    assert error < bound * np.ptp(full[inner])
    unblurred = np.abs(downsample(image, level) - full)[inner].mean()
    assert error < unblurred / 2  # far closer than the level without its blur


def test_a_schedule_blurs_its_downsampled_cycles_on_the_level():
    from dataclasses import replace

    from jacreg.config import resolve
    from jacreg.core.optimizer import run_cycle
    from jacreg.schedule import run_schedule

    rng = np.random.default_rng(1)
    import cv2

    image = cv2.GaussianBlur(rng.random((64, 64)), (0, 0), 3.0)
    seen = {}

    def solver(fields, nodes, positions, settings, stop, mode, **kwargs):
        seen.setdefault(on, []).append(positions.shape[0])
        return run_cycle(fields, nodes, positions, settings, replace(stop, max_iterations=2),
                         mode, **kwargs)

    outcomes = {}
    for on in (True, False):
        config = resolve({}, {"multiscale.schedule": [40, 0], "prealign": "none",
                              "multiscale.blur_on_level": on})
        outcomes[on] = run_schedule(image, np.roll(image, 1, axis=1), config, solver=solver)
    assert seen[True] == seen[False] == [32, 64]  # the first cycle on the /2 level
    first = [outcomes[on].cycles[0].positions for on in (True, False)]
    assert np.abs(first[0] - first[1]).max() < 0.05  # nearly the same coarse steps
    np.testing.assert_array_equal(*(outcomes[on].preprocessed[0] for on in (True, False)))
    assert resolve({"preset": "thesis"}, {}).multiscale.blur_on_level is False
