"""Downsampled cycles (``multiscale.downsample``, :mod:`jacreg.core.pyramid`)."""

import cv2
import numpy as np
import pytest

import jacreg
from jacreg.config import MultiscaleConfig, OptimizeConfig, StopConfig
from jacreg.core.mesh import (
    fold_fraction,
    full_size_labels,
    full_size_points,
    identity_positions,
    resample_displacement,
    resample_positions,
    triangle_areas,
)
from jacreg.core.objectives import evaluate, node_features, reference_fields
from jacreg.core.preprocess import gaussian_blur
from jacreg.core.pyramid import (
    downsample,
    information_scale,
    level_factor,
    level_settings,
    level_stop,
)


@pytest.mark.parametrize(("blur", "shape", "sigma", "expected"), [
    (64, (256, 256), 2.0, 2),   # sqrt(32) = 5.7 px: 2.8 coarse px at f = 2, 1.4 at f = 4
    (32, (256, 256), 2.0, 2),   # exactly 2 coarse px
    (28, (256, 256), 2.0, 1),
    (64, (256, 256), 1.0, 4),
    (200, (256, 256), 1.0, 8),  # sqrt(100) / 8 >= 1 and 256 / 8 = 32 nodes a side
    (800, (256, 256), 1.0, 8),  # 16 would leave a 16-node mesh
    (64, (32, 32), 2.0, 1),     # a 32 px image is never made smaller
    (0, (256, 256), 2.0, 1),
])
def test_level_factor(blur, shape, sigma, expected):
    config = MultiscaleConfig(downsample_sigma=sigma, first_downsample_sigma=sigma)
    assert level_factor(blur, shape, config) == expected


@pytest.mark.parametrize(("blur", "side", "expected"), [
    (28, 256, 2),   # sqrt(14) = 3.7 px: 1.87 half-size px, over 1.0 (under 2: full size before)
    (16, 256, 2),   # 1.41 half-size px
    (8, 256, 2),    # 1.0: the threshold itself
    (4, 256, 1),    # 0.71: full size
    (64, 256, 2),   # f = 4 still needs downsample_sigma: 1.41 quarter-size px is too few
    (28, 128, 2),
])
def test_the_first_halving_has_its_own_lower_threshold(blur, side, expected):
    config = MultiscaleConfig()
    assert (config.first_downsample_sigma, config.downsample_sigma) == (1.0, 2.0)
    assert level_factor(blur, (side, side), config) == expected


@pytest.mark.parametrize("side", [256, 512, 1024, 2048])
def test_the_first_threshold_only_moves_full_size_cycles_to_half_size(side):
    # the lower first threshold changes no level below the first halving: a cycle that
    # downsample_sigma alone puts at f >= 2 keeps its f (above 256 px the blur is scaled
    # with the side and finest_side keeps f >= side / 512, so from 1024 px nothing changes)
    new, old = MultiscaleConfig(), MultiscaleConfig(first_downsample_sigma=2.0)
    for blur in range(0, 65, 4):
        before, after = (level_factor(blur, (side, side), c) for c in (old, new))
        assert after == before or (before == 1 and after == 2)
    if side >= 1024:
        assert [level_factor(b, (side, side), new) for b in range(0, 65, 4)] == [
            level_factor(b, (side, side), old) for b in range(0, 65, 4)]


def test_level_factor_off():
    assert level_factor(64, (256, 256), MultiscaleConfig(downsample=False)) == 1


def test_thesis_preset_keeps_a_node_per_pixel():
    ref = np.random.default_rng(0).random((64, 64))
    result = jacreg.register(ref, ref, {"preset": "thesis", "preprocess.blur.count": 64,
                                        "stop.max_iterations": 2})
    assert {c["downsample"] for c in result.metrics["cycles"]} == {1}


@pytest.mark.parametrize("objective", ["determinant", "normalized-determinant", "ngf"])
def test_level_settings_convert_every_unit(objective):
    config = OptimizeConfig(objective=objective, plateau_threshold=0.01,
                            regularization={"fluid_sigma": 1.0})
    coarse = level_settings(config, 4)
    assert coarse.step == pytest.approx(config.step / 4)
    assert coarse.regularization.elastic_sigma == pytest.approx(
        config.regularization.elastic_sigma / 4)
    assert coarse.regularization.fluid_sigma == pytest.approx(0.25)
    assert coarse.edge_eps == pytest.approx(config.edge_eps * 4)
    assert coarse.plateau_threshold == pytest.approx(0.04)
    # the raw determinant is a product of two gradients; the normalised costs have no units
    power = 2 if objective == "determinant" else 0
    assert coarse.damping == pytest.approx(config.damping * 4**power)
    assert coarse.near_zero == pytest.approx(config.near_zero * 4**power)
    assert coarse.intensity_weight == pytest.approx(config.intensity_weight * 4**power)
    assert information_scale(config, 4) == 4**power
    assert level_settings(config, 1) is config


def test_stop_tolerance_is_in_image_pixels():
    stop = StopConfig(tol=1e-3)
    assert level_stop(stop, 2).tol == pytest.approx(5e-4)
    assert level_stop(stop, 1) is stop


@pytest.mark.parametrize("objective", ["determinant", "ngf"])
def test_a_coarse_level_weighs_information_against_distance_as_full_size(objective):
    """The information weight |gM|/|d| must scale like the distance weight, 1/length."""
    rng = np.random.default_rng(4)
    ref = gaussian_blur(rng.random((128, 128)), 64)
    ref = (ref / ref.max()).astype(np.float32)
    mat = np.roll(ref, 2, axis=0)
    config = OptimizeConfig(objective=objective)
    ratios = {}
    for factor in (1, 2):
        level = (128 // factor, 128 // factor)
        settings = level_settings(config, factor)
        nodes = node_features(downsample(mat, level), settings,
                              information_scale(settings, factor))
        fields = reference_fields(downsample(ref, level), settings)
        ev = evaluate(fields, nodes, identity_positions(level), settings)
        info = nodes.grad_norm * nodes.information_scale / np.maximum(
            ev.cost, max(settings.damping, 1e-12))
        ratios[factor] = np.median(info) / factor  # the distance weight of a neighbour: f
    assert ratios[2] == pytest.approx(ratios[1], rel=0.3)


def test_constant_displacement_resamples_exactly():
    shift = np.empty((64, 48, 2), np.float32)
    shift[...] = (2.0, -1.5)
    down = resample_displacement(shift, (16, 12))
    np.testing.assert_allclose(down, np.broadcast_to([0.5, -0.375], down.shape), atol=1e-6)
    np.testing.assert_allclose(resample_displacement(down, (64, 48)), shift, atol=1e-6)


def test_identity_mesh_stays_identity_across_sizes():
    coarse = identity_positions((32, 24))
    np.testing.assert_allclose(resample_positions(coarse, (128, 96)),
                               identity_positions((128, 96)), atol=1e-5)
    np.testing.assert_allclose(resample_positions(identity_positions((128, 96)), (32, 24)),
                               coarse, atol=1e-5)


def test_affine_displacement_survives_the_round_trip_everywhere():
    # u(x) = A x + t: area averaging and linear interpolation on the mesh reproduce it,
    # out to the border (the outer cells' planes are extended)
    y, x = np.mgrid[0:64, 0:64].astype(np.float32)
    field = np.stack([0.05 * x - 0.02 * y + 1.0, 0.03 * x + 0.04 * y - 2.0], axis=-1)
    back = resample_displacement(resample_displacement(field, (32, 32)), (64, 64))
    np.testing.assert_allclose(back, field, atol=1e-4)


def test_upsampling_carries_no_fold_into_the_finer_mesh():
    # a coarse node pulled toward its upper-left neighbour: every triangle stays positive,
    # but the cells around it are not convex, and bilinear interpolation folds them
    coarse = identity_positions((8, 8))
    coarse[4, 4] -= np.float32(0.8)
    assert min(area.min() for area in triangle_areas(coarse)) > 0
    bilinear = identity_positions((32, 32)) + 4 * cv2.resize(
        coarse - identity_positions((8, 8)), (32, 32), interpolation=cv2.INTER_LINEAR)
    assert fold_fraction(bilinear) > 0
    assert fold_fraction(resample_positions(coarse, (32, 32))) == 0


def test_points_and_labels_map_to_full_size():
    # coarse pixel centre 0 covers full pixels 0 .. f-1: its centre is (f - 1) / 2
    points = np.array([[0.0, 0.0], [3.0, 1.0]], np.float32)
    np.testing.assert_allclose(full_size_points(points, (8, 8), (32, 32)),
                               [[1.5, 1.5], [13.5, 5.5]])
    labels = np.array([[1, -1], [0, 1]], np.int8)
    wide = full_size_labels(labels, (4, 4))
    assert wide.dtype == np.int8
    np.testing.assert_array_equal(wide, np.kron(labels, np.ones((2, 2), np.int8)))


def test_a_coarse_level_sees_the_same_descent_directions():
    # on a heavily blurred pair, the coarse objective (converted units) points where the
    # full-size one points at the same image locations
    rng = np.random.default_rng(3)
    ref = gaussian_blur(rng.random((128, 128)), 64)
    mat = np.roll(ref, 2, axis=1)
    ref, mat = (im / im.max() for im in (ref, mat))
    config = OptimizeConfig()
    directions = {}
    for factor in (1, 2):
        level = (128 // factor, 128 // factor)
        settings = level_settings(config, factor)
        fields = reference_fields(downsample(ref.astype(np.float32), level), settings)
        nodes = node_features(downsample(mat.astype(np.float32), level), settings)
        ev = evaluate(fields, nodes, identity_positions(level), settings)
        directions[factor] = ev.direction
    # the full-size directions averaged over each 2x2 block of pixels
    fine = downsample(directions[1], (64, 64))
    inner = (slice(8, -8), slice(8, -8))
    cosine = (fine[inner] * directions[2][inner]).sum(-1) / (
        np.linalg.norm(fine[inner], axis=-1) * np.linalg.norm(directions[2][inner], axis=-1)
        + 1e-12)
    assert np.median(cosine) > 0.98


def test_downsampled_run_recovers_a_translation_and_reports_full_size(smooth_pair):
    reference, matching = (np.kron(im, np.ones((2, 2))) for im in smooth_pair)  # 64 px
    truth = np.empty((*reference.shape, 2))
    truth[...] = (2.0, 1.0)  # reference(x) = matching(x + (2, 1)) in the 64 px frame
    outcome = {}
    for downsampled in (True, False):
        result = jacreg.register(reference, matching, {
            "multiscale.downsample": downsampled, "preprocess.blur.count": 48,
            "multiscale.step": 8, "multiscale.skip_quiet": 0,
            "multiscale.first_downsample_sigma": 1.5}, ground_truth=truth)
        outcome[downsampled] = result
    on = outcome[True]
    assert [c["downsample"] for c in on.metrics["cycles"]] == [2, 2, 2, 2, 1, 1, 1]  # 48 .. 24
    assert on.metrics["epe_ratio"] < 0.3
    assert on.metrics["epe_ratio"] < outcome[False].metrics["epe_ratio"] + 0.05
    shape = reference.shape
    assert all(p.shape == (*shape, 2) for p in on.cycle_positions)
    assert all(c.shape == shape for c in on.cycle_classes)
    assert on.det_initial.shape == shape and on.decomposition_first.classes.shape == shape


def test_a_schedule_ending_blurred_gives_full_size_figures(smooth_pair):
    reference, matching = (np.kron(im, np.ones((2, 2))) for im in smooth_pair)
    result = jacreg.register(reference, matching, {"multiscale.schedule": [48, 40],
                                                   "stop.max_iterations": 5})
    assert [c["downsample"] for c in result.metrics["cycles"]] == [2, 2]
    assert result.det_final.shape == reference.shape
    assert result.decomposition_last.classes.shape == reference.shape
    assert np.isfinite(result.metrics["sad_final"])
