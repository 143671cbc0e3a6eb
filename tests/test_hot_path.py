"""The vectorised hot path against plain float64 formulas, and its helpers.

``jacobian.evaluate`` works on complex-number views of interleaved samples and
``optimize`` reuses connection weights and checks folds sparsely; these tests
pin each to the straightforward computation it replaces.
"""

import numpy as np
import pytest
from scipy import ndimage

from jacreg.config import OptimizeConfig
from jacreg.core.mesh import fold_guard, identity_positions, triangle_areas
from jacreg.core.nullset import count_regions, label_regions
from jacreg.core.objectives import NGF_DELTA, evaluate, node_features, reference_fields
from jacreg.core.regularizers import neighbour_term
from jacreg.core.sampling import image_gradient
from jacreg.schedule import spilled


def _smooth_images(shape=(24, 28), seed=0):
    rng = np.random.default_rng(seed)
    ref, mat = (ndimage.gaussian_filter(rng.random(shape), 2.5) for _ in range(2))
    return ref / ref.max(), mat / mat.max()


def _jittered_mesh(shape, seed, jitter=0.2):
    """Node positions near the identity and random own steps, both (H, W, 2) float32."""
    rng = np.random.default_rng(seed)
    positions = identity_positions(shape) + rng.normal(0, jitter, (*shape, 2)).astype(np.float32)
    return positions, rng.normal(0, 0.5, (*shape, 2)).astype(np.float32)


def _mesh_neighbours(i, j, shape):
    """The 8-neighbours of node (i, j) that lie in a mesh of ``shape`` (slow references)."""
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            n_i, n_j = i + di, j + dj
            if (di, dj) != (0, 0) and 0 <= n_i < shape[0] and 0 <= n_j < shape[1]:
                yield n_i, n_j


def _at(plane, positions):
    """Bilinear samples of a float64 plane at (x, y) positions, border replicated."""
    coords = [positions[..., 1].astype(np.float64), positions[..., 0].astype(np.float64)]
    return ndimage.map_coordinates(plane, coords, order=1, mode="nearest")


def _expected(ref, mat, positions, config):
    """Cost and unit descent direction from the formulas of METHOD sections 2 and 9."""
    ref_x, ref_y = image_gradient(ref)
    if config.objective == "determinant":  # raw gradients; else edge-normalised ones
        g_x, g_y = ref_x, ref_y
        scale = np.ones_like(ref)
        m_x, m_y = image_gradient(mat)
    else:
        eps2 = config.edge_eps ** 2
        norm = np.sqrt(ref_x ** 2 + ref_y ** 2 + eps2)
        g_x, g_y = ref_x / norm, ref_y / norm
        scale = norm  # grad R = scale * G: jacreg samples G and the scale, not grad R
        mat_x, mat_y = image_gradient(mat)
        mat_norm = np.sqrt(mat_x ** 2 + mat_y ** 2 + eps2)
        m_x, m_y = mat_x / mat_norm, mat_y / mat_norm
    gxy, gxx = np.gradient(g_x)
    gyy, gyx = np.gradient(g_y)
    s = {name: _at(plane, positions) for name, plane in
         dict(gx=g_x, gy=g_y, gxx=gxx, gxy=gxy, gyx=gyx, gyy=gyy, r=ref, s=scale).items()}
    det = s["gx"] * m_y - s["gy"] * m_x
    if config.objective != "ngf":
        cost = np.abs(det)
        grad_x = np.sign(det) * (s["gxx"] * m_y - s["gyx"] * m_x)
        grad_y = np.sign(det) * (s["gxy"] * m_y - s["gyy"] * m_x)
    else:
        # |G - m|^2 |G + m|^2 / (|G|^2 + |m|^2 + delta)^2, differentiated term by term
        u_x, u_y, w_x, w_y = s["gx"] - m_x, s["gy"] - m_y, s["gx"] + m_x, s["gy"] + m_y
        uu, ww = u_x ** 2 + u_y ** 2, w_x ** 2 + w_y ** 2
        n = s["gx"] ** 2 + s["gy"] ** 2 + m_x ** 2 + m_y ** 2 + float(NGF_DELTA)
        cost = uu * ww / n ** 2
        a = 2 * (ww * u_x + uu * w_x) / n ** 2 - 4 * cost * s["gx"] / n
        b = 2 * (ww * u_y + uu * w_y) / n ** 2 - 4 * cost * s["gy"] / n
        grad_x = a * s["gxx"] + b * s["gyx"]
        grad_y = a * s["gxy"] + b * s["gyy"]
    w = config.intensity_weight
    residual = s["r"] - mat
    cost = cost + w * residual ** 2
    grad_x = grad_x + 2 * w * residual * s["s"] * s["gx"]
    grad_y = grad_y + 2 * w * residual * s["s"] * s["gy"]
    norm = np.hypot(grad_x, grad_y)
    direction = -np.stack([grad_x, grad_y], axis=-1) / norm[..., None]
    return det, cost, direction


@pytest.mark.parametrize(("objective", "intensity"), [
    ("determinant", 0.0), ("ngf", 0.0), ("ngf", 1000.0), ("normalized-determinant", 50.0)])
def test_evaluate_matches_the_formulas_in_float64(objective, intensity):
    ref, mat = _smooth_images()
    config = OptimizeConfig(objective=objective, intensity_weight=intensity)
    # offsets that are multiples of 1/32 px, where OpenCV's bilinear weights are exact
    positions = identity_positions(ref.shape) + np.array([0.5, 0.25], np.float32)
    ev = evaluate(reference_fields(ref, config), node_features(mat, config), positions, config)
    det, cost, direction = _expected(ref, mat, positions, config)
    np.testing.assert_allclose(ev.det, det, atol=2e-5 * np.abs(det).max())
    np.testing.assert_allclose(ev.cost, cost, rtol=1e-3, atol=1e-5 * cost.max())
    np.testing.assert_allclose(ev.direction, direction, atol=2e-3)
    assert np.allclose(np.linalg.norm(ev.direction, axis=-1), 1, atol=1e-5)


def test_direction_only_gives_the_same_direction():
    ref, mat = _smooth_images()
    config = OptimizeConfig()
    fields, nodes = reference_fields(ref, config), node_features(mat, config)
    positions = identity_positions(ref.shape) + np.float32(0.3)
    full = evaluate(fields, nodes, positions, config)
    lean = evaluate(fields, nodes, positions, config, direction_only=True)
    np.testing.assert_array_equal(full.direction, lean.direction)
    assert lean.cost is None


def test_neighbour_average_matches_a_direct_loop_over_neighbours():
    """The symmetric distance weights give the METHOD's weighted neighbour mean."""
    shape = (7, 9)
    positions, step = _jittered_mesh(shape, seed=3)
    config = OptimizeConfig.model_validate(
        {"regularization": {"distance": True, "information": False}})
    term = neighbour_term(step, positions, None, None, config, None)
    expected = np.zeros_like(term)
    for i, j in np.ndindex(shape):  # the slow reference, on purpose
        num, den = np.zeros(2), 0.0
        for n_i, n_j in _mesh_neighbours(i, j, shape):
            weight = 1 / max(np.linalg.norm(positions[n_i, n_j] - positions[i, j]), 1e-3)
            num += weight * step[n_i, n_j]
            den += weight
        expected[i, j] = num / den
    np.testing.assert_allclose(term, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("frozen_shift", [0.0, 0.3])  # non-rigid (frozen = current), rigid
def test_local_neighbour_average_matches_a_direct_loop_with_boundary_nodes(frozen_shift):
    """METHOD section 4, node by node: same-class neighbours pull; a neighbour of another
    class is replaced by its boundary node (zero velocity, distance weight only)."""
    from types import SimpleNamespace

    from jacreg.core.nullset import Decomposition, crossing_fraction

    shape = (9, 11)
    rng = np.random.default_rng(8)
    positions, step = _jittered_mesh(shape, seed=6)
    frozen = positions + np.float32(frozen_shift) * rng.normal(size=positions.shape).astype(
        np.float32)
    det = rng.normal(size=shape).astype(np.float32)
    classes = np.sign(det).astype(np.int8)
    classes[rng.random(shape) < 0.15] = 0  # some near-zero nodes
    cost = np.abs(det) + np.float32(0.01)
    grad_norm = rng.random(shape).astype(np.float32)
    current = SimpleNamespace(cost=cost, free=None)
    nodes = SimpleNamespace(grad_norm=grad_norm, information_scale=1.0)
    config = OptimizeConfig()
    term = neighbour_term(step, positions, current, nodes, config,
                          Decomposition(classes, det, frozen))
    info = grad_norm / np.maximum(cost, max(config.damping, 1e-12))
    expected = np.zeros_like(term)
    for i, j in np.ndindex(shape):  # the slow reference, on purpose
        num, den = np.zeros(2), 0.0
        for n_i, n_j in _mesh_neighbours(i, j, shape):
            if classes[n_i, n_j] == classes[i, j]:
                gap = np.linalg.norm(positions[n_i, n_j] - positions[i, j])
                weight = 1 / max(gap, 1e-3) + info[n_i, n_j]
                num += weight * step[n_i, n_j]
                den += weight
            elif classes[i, j] != 0:  # the boundary node between the two
                t = (1.0 if classes[n_i, n_j] == 0
                     else crossing_fraction(det[i, j], det[n_i, n_j]))
                point = frozen[i, j] + t * (frozen[n_i, n_j] - frozen[i, j])
                den += 1 / max(np.linalg.norm(point - positions[i, j]), 1e-3)
        expected[i, j] = num / den if den > 0 else 0.0
    np.testing.assert_allclose(term, expected, rtol=2e-5, atol=1e-6)


def test_fold_guard_leaves_no_flipped_triangle_under_a_violent_step():
    rng = np.random.default_rng(5)
    positions = identity_positions((40, 50))
    velocity = rng.normal(0, 0.8, positions.shape).astype(np.float32)
    assert min(a.min() for a in triangle_areas(positions + velocity)) <= 0
    guarded = fold_guard(positions, velocity)
    assert min(a.min() for a in triangle_areas(positions + guarded)) > 0
    # steps are only ever shortened, by powers of two or to zero
    ratio = np.divide(guarded, velocity, out=np.ones_like(velocity), where=velocity != 0)
    assert set(np.unique(np.round(ratio, 6))) <= {0.0, 0.0625, 0.125, 0.25, 0.5, 1.0}
    assert np.mean(np.all(guarded == velocity, axis=-1)) > 0.05


def test_region_count_of_opencv_equals_scipy_labels():
    rng = np.random.default_rng(7)
    for _ in range(5):
        field = ndimage.gaussian_filter(rng.normal(size=(60, 45)), 2.0)
        classes = np.sign(field).astype(np.int8)
        classes[np.abs(field) < 0.02] = 0
        assert count_regions(classes) == label_regions(classes)[1]


def test_spilled_arrays_equal_their_source_and_small_ones_stay(monkeypatch):
    import jacreg.schedule as schedule

    small = np.arange(12, dtype=np.float32).reshape(2, 3, 2)
    assert spilled(small) is small
    monkeypatch.setattr(schedule, "SPILL_BYTES", 0)
    mapped = spilled(small)
    assert mapped is not small and not mapped.flags.writeable
    np.testing.assert_array_equal(mapped, small)


@pytest.mark.parametrize("kind", ["neighbour-average", "spring"])
@pytest.mark.parametrize("local", [False, True])
def test_row_bands_do_not_change_any_result(monkeypatch, kind, local):
    """Bands of one or two rows give the same steps as a single band over the mesh."""
    import jacreg.core.sampling as jacobian
    from jacreg.core.nullset import decompose
    from jacreg.core.optimizer import gradient_step, node_velocity

    ref, mat = _smooth_images((23, 17), seed=2)
    config = OptimizeConfig.model_validate({
        "objective": "determinant" if local else "ngf",
        "regularization": {"kind": kind, "elastic_sigma": 1.0}})
    fields, nodes = reference_fields(ref, config), node_features(mat, config)
    positions, _ = _jittered_mesh(ref.shape, seed=4, jitter=0.3)

    def everything():
        current = evaluate(fields, nodes, positions, config)
        decomposition = decompose(current.det, positions, 1e-9) if local else None
        step = gradient_step(fields, nodes, positions, current, config)
        term = neighbour_term(step, positions, current, nodes, config, decomposition)
        velocity = node_velocity(fields, nodes, positions, current, config, decomposition,
                                 step=step)
        return current.direction, current.cost, step, term, velocity

    whole = everything()
    for band_nodes in (17, 40):  # one row, two rows per band
        monkeypatch.setattr(jacobian, "BAND_NODES", band_nodes)
        for banded, single in zip(everything(), whole, strict=True):
            np.testing.assert_allclose(banded, single, rtol=1e-6, atol=1e-7)


def test_spilling_falls_back_to_memory_without_a_usable_temporary_directory(
        monkeypatch, tmp_path):
    import tempfile

    import jacreg.schedule as schedule

    monkeypatch.setattr(schedule, "SPILL_BYTES", 0)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "missing"))
    array = np.ones((3, 4, 2), np.float32)
    assert spilled(array) is array


def test_complex_views_refuse_what_they_would_misread():
    from jacreg.core.sampling import as_complex

    with pytest.raises(TypeError, match="float32"):
        as_complex(np.zeros((3, 4, 2)))
    with pytest.raises(TypeError):
        as_complex(np.zeros((3, 4, 3), np.float32))


def test_class_smoothing_is_accurate_at_thin_classes():
    """Each class is blurred on its own, so isolated nodes keep float32 accuracy."""
    import cv2

    from jacreg.core.regularizers import smooth_field

    rng = np.random.default_rng(11)
    classes = np.full((120, 120), -1, np.int8)
    classes[rng.random(classes.shape) < 0.3] = 0
    classes[rng.random(classes.shape) < 0.002] = 1
    vectors = (20 + rng.normal(0, 1, (*classes.shape, 2))).astype(np.float32)
    sigma = 6.2
    smoothed = smooth_field(vectors, sigma, classes)
    expected = np.empty(vectors.shape)
    for value in (-1, 0, 1):
        mask = (classes == value).astype(np.float64)
        blur = lambda a: cv2.GaussianBlur(a, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)  # noqa: E731
        inside = classes == value
        total = blur(vectors.astype(np.float64) * mask[..., None])
        expected[inside] = total[inside] / blur(mask)[inside][:, None]
    assert np.abs(smoothed - expected)[classes == 1].max() < 1e-4


def test_neighbour_term_with_both_weights_off_is_zero():
    """Distance and information weights may both be switched off: no neighbour then pulls."""
    positions, step = _jittered_mesh((5, 7), seed=8)
    config = OptimizeConfig.model_validate(
        {"regularization": {"distance": False, "information": False}})
    assert not neighbour_term(step, positions, None, None, config, None).any()
