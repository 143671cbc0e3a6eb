"""Decomposition along the nullset and the two local modes (METHOD section 4)."""

import dataclasses

import numpy as np
import pytest
from scipy import ndimage

import jacreg
from jacreg.config import OptimizeConfig, StopConfig
from jacreg.core.mesh import identity_positions
from jacreg.core.nullset import count_crossings, crossing_points, decompose, label_regions
from jacreg.core.objectives import determinant_map, evaluate, node_features, reference_fields
from jacreg.core.optimizer import node_velocity, run_cycle
from jacreg.core.sampling import image_gradient
from jacreg.io import read_image

from .conftest import sample_paths


def _linear_det_pair(c=10.3, shape=(16, 24)):
    """R = a x and M = k (x - c) y, so d = R_x M_y = a k (x - c): zero on the line x = c."""
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    return 0.02 * x, 0.003 * (x - c) * y


def test_crossings_lie_on_the_analytic_zero_line():
    ref, mat = _linear_det_pair(c=10.3)
    det = determinant_map(image_gradient(ref), image_gradient(mat))
    points = crossing_points(decompose(det, identity_positions(ref.shape), 1e-12))
    assert len(points) > 0
    np.testing.assert_allclose(points[:, 0], 10.3, atol=1e-6)
    # horizontal and both diagonal connections are crossed on every row
    assert len(points) == 16 + 2 * 15


def test_near_zero_class_makes_no_crossings_from_noise():
    noise = np.random.default_rng(0).normal(0, 1e-9, (20, 20))
    assert count_crossings(decompose(noise, identity_positions(noise.shape), 0.0).classes) > 50
    assert count_crossings(decompose(noise, identity_positions(noise.shape), 1e-8).classes) == 0


def test_region_count_matches_scipy_label():
    classes = np.zeros((12, 12), dtype=np.int8)
    classes[1:4, 1:4] = 1
    classes[6:10, 2:5] = 1
    classes[2:5, 7:11] = -1
    classes[8, 8] = -1
    classes[9, 9] = -1  # diagonal neighbour of (8, 8): the same region under 8-connectivity
    labels, count = label_regions(classes)
    structure = np.ones((3, 3), bool)
    expected = sum(ndimage.label(classes == v, structure=structure)[1] for v in (-1, 0, 1))
    assert count == expected == 5
    assert len(np.unique(labels)) == count


def _sample_setup(config):
    paths = sample_paths("phantom_rot10")
    ref, mat = read_image(paths["reference"]), read_image(paths["matching"])
    ref, mat = (ndimage.gaussian_filter(a, 1.5) for a in (ref, mat))
    fields, nodes = reference_fields(ref, config), node_features(mat, config)
    return fields, nodes, image_gradient(ref)


def test_local_rigid_decouples_regions_and_global_does_not():
    """Change the matching gradients inside one region without changing its determinants.

    Adding a multiple of the reference gradient to ``gM_k`` keeps ``d_k`` (so the
    signs and crossings stay) but changes the node's own step. In the local
    modes no node outside the region may notice; in global mode its neighbours do.
    """
    # unit steps, as a local cycle settles the default step_scale: auto (the mesh-wide
    # percentile would couple the regions; the cycle-level test below runs the default)
    config = OptimizeConfig.model_validate({
        "objective": "determinant", "intensity_weight": 0.0, "fold_guard": False,
        "step_scale": "unit",
        "regularization": {"kind": "neighbour-average", "elastic_sigma": 0.0},
    })
    fields, nodes, (ref_x, ref_y) = _sample_setup(config)
    start = identity_positions(nodes.m_x.shape)
    current = evaluate(fields, nodes, start, config)
    decomposition = decompose(current.det, start, config.near_zero)
    labels, _ = label_regions(decomposition.classes)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    region = labels == np.argmax(np.where(np.arange(sizes.size) > 0, sizes, 0))
    changed = dataclasses.replace(
        nodes,
        m_x=np.where(region, nodes.m_x + 3.0 * ref_x, nodes.m_x).astype(np.float32),
        m_y=np.where(region, nodes.m_y + 3.0 * ref_y, nodes.m_y).astype(np.float32),
    )
    current_changed = evaluate(fields, changed, start, config)
    np.testing.assert_allclose(current_changed.det, current.det, atol=1e-7)
    for decomp, outside_equal in ((decomposition, True), (None, False)):
        before = node_velocity(fields, nodes, start, current, config, decomp)
        after = node_velocity(fields, changed, start, current_changed, config, decomp)
        assert not np.allclose(before[region], after[region])
        same_outside = np.array_equal(before[~region], after[~region])
        assert same_outside is outside_equal


@pytest.mark.parametrize("step_scale", ["auto", "percentile"])
def test_a_local_cycle_with_the_default_step_scale_keeps_regions_apart(step_scale):
    """One local-rigid iteration under the default ``step_scale: auto``: the nodes outside
    a region whose images changed move exactly as before. An explicit ``percentile``
    (one P over the whole mesh) couples them, which is why auto takes unit steps there."""
    config = OptimizeConfig.model_validate({
        "objective": "determinant", "intensity_weight": 0.0, "fold_guard": False,
        "step_scale": step_scale,
        "regularization": {"kind": "neighbour-average", "elastic_sigma": 0.0},
    })
    fields, nodes, (ref_x, ref_y) = _sample_setup(config)
    start = identity_positions(nodes.m_x.shape)
    current = evaluate(fields, nodes, start, config)
    labels, _ = label_regions(decompose(current.det, start, config.near_zero).classes)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    region = labels == np.argmax(sizes)
    changed = dataclasses.replace(
        nodes,
        m_x=np.where(region, nodes.m_x + 3.0 * ref_x, nodes.m_x).astype(np.float32),
        m_y=np.where(region, nodes.m_y + 3.0 * ref_y, nodes.m_y).astype(np.float32),
    )
    stop = StopConfig(max_iterations=1, patience=100, tol=0.0, net_tol=0.0)
    before = run_cycle(fields, nodes, start, config, stop, "local-rigid").positions
    after = run_cycle(fields, changed, start, config, stop, "local-rigid").positions
    assert not np.allclose(before[region], after[region])
    outside = np.abs(before[~region] - after[~region]).max()
    if step_scale == "auto":
        assert outside < 1e-6  # float32 rounding of one sum at most
    else:
        assert outside > 1e-3


@pytest.mark.parametrize(("mode", "frozen"), [("local-rigid", True), ("local-non-rigid", False)])
def test_rigid_freezes_crossings_and_non_rigid_moves_them(mode, frozen):
    config = OptimizeConfig(objective="determinant", intensity_weight=0.0)
    fields, nodes, _ = _sample_setup(config)
    cycle = run_cycle(fields, nodes, identity_positions(nodes.m_x.shape), config,
                      StopConfig(max_iterations=15, patience=1000, tol=0.0), mode)
    start = crossing_points(cycle.decomposition_initial)
    end = crossing_points(cycle.decomposition_final)
    same = start.shape == end.shape and np.allclose(start, end)
    assert same is frozen
    if frozen:
        assert len({r.regions for r in cycle.records}) == 1


def test_modes_differ_and_region_counts_are_logged():
    paths = sample_paths("elastic")
    ref, mat = read_image(paths["reference"]), read_image(paths["matching"])
    settings = {"preset": "thesis", "preprocess.blur.count": 4, "stop.max_iterations": 40}
    finals = {}
    for mode in ("global", "local-rigid", "local-non-rigid"):
        result = jacreg.register(ref, mat, {**settings, "mode": mode})
        finals[mode] = result.final
        assert all(row["regions"] > 0 for row in result.history)
    assert not np.allclose(finals["global"], finals["local-rigid"])
    assert not np.allclose(finals["local-rigid"], finals["local-non-rigid"])


def test_gaussian_smoothing_is_decoupled_by_sign_class():
    from jacreg.core.regularizers import smooth_field

    classes = np.ones((20, 20), dtype=np.int8)
    classes[:, 10:] = -1
    field = np.random.default_rng(0).normal(size=(20, 20, 2)).astype(np.float32)
    changed = field.copy()
    changed[:, :10] += 5.0  # only the positive class
    a = smooth_field(field, 2.0, classes)
    b = smooth_field(changed, 2.0, classes)
    np.testing.assert_array_equal(a[:, 10:], b[:, 10:])
    assert not np.allclose(a[:, :10], b[:, :10])
    # without classes the change leaks across
    assert not np.allclose(smooth_field(field, 2.0)[:, 10:], smooth_field(changed, 2.0)[:, 10:])
