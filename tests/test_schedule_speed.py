"""Issue 13 (speed, the registration itself): faster paths that keep the values."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

import jacreg
from jacreg.config import resolve
from jacreg.core.mesh import clip_near_identity, identity_positions, interpolate_on_mesh
from jacreg.core.optimizer import run_cycle
from jacreg.core.preprocess import gaussian_blur
from jacreg.core.pyramid import downsample, level_blur, level_factor
from jacreg.core.settings import MultiscaleSettings
from jacreg.schedule import run_schedule


@pytest.mark.parametrize("shape, fraction", [((17, 29), 0.25), ((40, 12), 0.05), ((8, 8), 0.0)])
def test_the_broadcast_clip_gives_the_full_grids_values(shape, fraction):
    rng = np.random.default_rng(sum(shape))
    target = identity_positions(shape) + rng.normal(0, 6, (*shape, 2)).astype(np.float32)
    # the reference: each coordinate's whole (H, W) grid, as the clip was first written
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float32)
    bound = np.float32(fraction * max(shape))
    expected = np.stack([np.clip(target[..., 0], cols - bound, cols + bound),
                         np.clip(target[..., 1], rows - bound, rows + bound)], axis=-1)
    got = clip_near_identity(target, fraction)
    assert got is target  # in place, as the optimizer uses it
    np.testing.assert_array_equal(got, expected)
    moved = np.abs(got - identity_positions(shape)).max()
    assert moved <= fraction * max(shape) + 1e-5


@pytest.mark.parametrize("blur, factor", [(64, 4), (36, 2), (5, 2), (1, 2), (0, 4)])
def test_the_level_blur_has_the_full_size_passes_variance(blur, factor):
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
    rng = np.random.default_rng(1)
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


@pytest.mark.parametrize("shape, finest, blur, factor", [
    ((2048, 2048), 512, 0, 4), ((1024, 1024), 512, 0, 2), ((512, 512), 512, 0, 1),
    ((600, 3000), 512, 0, 1), ((1200, 3000), 512, 0, 2),  # the shorter side counts
    ((1080, 1920), 512, 0, 2), ((520, 520), 512, 0, 1),  # never under finest_side nodes
    ((3840, 2160), 512, 0, 4),
    ((2048, 2048), 0, 0, 1),  # off: a node per pixel at the end
    ((2048, 2048), 512, 64, 16),  # coarser levels stay as the blur chooses them
    ((100, 100), 1, 0, 2),  # never under 32 nodes a side
])
def test_the_finest_mesh_keeps_finest_side_to_twice_as_many_nodes(shape, finest, blur, factor):
    assert level_factor(blur, shape, MultiscaleSettings(finest_side=finest)) == factor


def test_a_run_whose_finest_mesh_is_coarse_ends_at_full_size():
    rng = np.random.default_rng(5)
    image = cv2.GaussianBlur(rng.random((64, 64)), (0, 0), 3.0)
    image = (image - image.min()) / np.ptp(image)
    moved = np.roll(image, 1, axis=1)
    keys = {"multiscale.schedule": [8, 0], "prealign": "none", "stop.max_iterations": 20}
    coarse = jacreg.register(image, moved, {**keys, "multiscale.finest_side": 32})
    assert [c.downsample for c in coarse.cycles] == [2, 2]
    assert coarse.field.shape == (64, 64, 2) and coarse.det_final.shape == (64, 64)
    inner = coarse.field[8:-8, 8:-8, 0]
    assert abs(np.median(inner) - 1.0) < 0.1  # reference(x) = matching(x + 1), from /2
    assert resolve({}, {}).multiscale.finest_side == 512
    assert resolve({"preset": "thesis"}, {}).multiscale.finest_side == 0


def _interpolate_reference(values, shape):
    """The two triangles of each cell, corner by corner, in float64."""
    h, w = values.shape[:2]

    def coords(size, old):
        x = (np.arange(size, dtype=np.float64) + 0.5) * (old / size) - 0.5
        cell = np.clip(np.floor(x), 0, max(old - 2, 0)).astype(np.intp)
        return cell, x - cell

    rows, t = coords(shape[0], h)
    col, s = coords(shape[1], w)
    right, down = np.minimum(col + 1, w - 1), np.minimum(rows + 1, h - 1)
    v = values.astype(np.float64)
    a, b = v[rows[:, None], col], v[rows[:, None], right]
    c, e = v[down[:, None], right], v[down[:, None], col]
    s, t = s[None, :, None], t[:, None, None]
    return np.where(s >= t, a + s * (b - a) + t * (c - b), a + t * (e - a) + s * (c - e))


@pytest.mark.parametrize("coarse, fine", [
    ((5, 7), (20, 28)), ((6, 4), (48, 32)), ((2, 2), (4, 4)),  # whole passes (even factors)
    ((5, 7), (40, 50)), ((3, 5), (9, 15)), ((1, 4), (3, 8)),  # corner by corner
])
def test_the_mesh_interpolation_is_the_triangles_one(coarse, fine):
    rng = np.random.default_rng(coarse[0] * 7 + fine[1])
    values = (rng.standard_normal((*coarse, 2)) * 5).astype(np.float32)
    got = interpolate_on_mesh(values, fine)
    assert got.shape == (*fine, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got, _interpolate_reference(values, fine), rtol=0, atol=1e-4)


def test_the_first_states_pair_is_the_blur_passes_up_to_the_border():
    # one wide Gaussian stands in for B passes of the 3x3 kernel: with the border reflected
    # it matches them over the whole image, the border band included (replicated: 49 %)
    from jacreg.schedule import CyclePairs

    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.random((96, 80)), (0, 0), 1.0)
    pairs = CyclePairs((image, image), "both", on_level=True)
    for blur in (16, 64):
        quick = pairs.picture(None, blur)[0]
        exact = gaussian_blur(image, blur)
        assert np.abs(quick - exact).max() < 0.01 * np.ptp(exact)
