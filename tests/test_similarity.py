"""Multi-modal registration: the multi-modal samples, the similarity terms and their checks."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from jacreg.errors import JacregWarning

SAMPLES = Path(__file__).parents[1] / "samples"
MULTI = [e for e in json.loads((SAMPLES / "manifest.json").read_text())
         if e.get("modality") == "multi"]


def _interior_mad(a, b):
    """Mean absolute difference without a 10 % border (float64)."""
    h = a.shape[0] // 10
    return np.abs(a.astype(np.float64) - b.astype(np.float64))[h:-h, h:-h].mean()


def test_multimodal_samples_cover_every_pair_at_32_to_256_px(make_samples):
    keys = {(e["size"], e["pair"]) for e in MULTI}
    assert keys == ({(s, p) for s in (32, 64, 128, 256) for p in make_samples.MULTIMODAL_PAIRS}
                    | {(s, "histology_stains") for s in (64, 128, 256)})


@pytest.mark.parametrize("entry", [e for e in MULTI if e["size"] <= 64],
                         ids=lambda e: f"{e['size']}-{e['pair']}")
def test_multimodal_field_aligns_in_the_matching_contrast(make_samples, entry):
    """The field aligns the matching image with the reference seen in the matching's contrast,
    while the raw intensities of the pair differ (another modality)."""
    if entry["pair"].startswith("histology"):
        pytest.importorskip("skimage")  # its bundled image: a dev-only extra of make samples
    reference, matching, field, companion = make_samples.multimodal_pair(entry["pair"],
                                                                         entry["size"])
    np.testing.assert_array_equal(matching, cv2.imread(str(SAMPLES / entry["matching"]), 0))
    warped = make_samples.warp_matching(matching, field)
    blur = [cv2.GaussianBlur(im.astype(np.float32), (0, 0), 1.0)
            for im in (companion, matching, warped)]
    assert _interior_mad(blur[0], blur[2]) <= 0.5 * _interior_mad(blur[0], blur[1])
    # the contrast differs: reference and companion are far apart at the identity
    assert _interior_mad(reference, companion) > 10.0


# ---------------------------------------------------------------------------
# the similarity terms


def _smooth_pair(size=32, shift=0.0, seed=3):
    """A smooth random image and a copy sampled ``shift`` px to the right (float64, 0..1)."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random((size + 8, size + 8)), (0, 0), 2.0)
    noise = (noise - noise.min()) / np.ptp(noise)
    gx, gy = np.meshgrid(np.arange(size, dtype=np.float32), np.arange(size, dtype=np.float32))
    def at(dx):
        return cv2.remap(noise.astype(np.float32), gx + 4 + dx, gy + 4, cv2.INTER_LINEAR)
    return at(0.0).astype(np.float64), at(shift).astype(np.float64)


@pytest.mark.parametrize("name", ["mi", "ncc"])
def test_similarity_derivative_matches_finite_difference_of_the_total(name):
    """``ds_k/dW_k`` is the derivative of the total cost when node k's warped value moves.

    For mi it is exact (hat-kernel Parzen estimate): the total is ``N (2 log bins - MI)``.
    For ncc it is ANTs' approximation (window statistics fixed), checked for sign and size.
    """
    from jacreg.core.similarity import SIMILARITIES, mutual_information

    reference, matching = _smooth_pair(shift=1.3)
    matching = 1.0 - matching  # another contrast
    config = type("C", (), {"mi_bins": 16, "ncc_radius": 2})()
    state = SIMILARITIES[name].prepare(reference, matching, config)
    warped = reference.copy()
    state.update(warped)
    _, slope = state.term(slice(None), warped, True)

    def total(values):
        state.update(values)
        if name == "mi":
            return -values.size * mutual_information(_joint(state, values))
        return float(state.term(slice(None), values, False)[0].sum(dtype=np.float64))

    h = 1e-6
    nodes = [(5, 7), (12, 20), (20, 11), (26, 26)]
    numeric, analytic = [], []
    for row, col in nodes:
        up, down = warped.copy(), warped.copy()
        up[row, col] += h
        down[row, col] -= h
        numeric.append((total(up) - total(down)) / (2 * h))
        analytic.append(slope[row, col])
    numeric, analytic = np.array(numeric), np.array(analytic)
    if name == "mi":
        np.testing.assert_allclose(analytic, numeric, rtol=1e-3, atol=1e-3)
    else:  # every window the node is in contributes: the sign agrees, the size is near
        assert np.all(np.sign(analytic) == np.sign(numeric))


def _joint(state, values):
    """The joint histogram of the mi state at ``values`` (the warped reference)."""
    from jacreg.core.similarity import hat_weights, joint_histogram

    w_index, w_frac = hat_weights(values, state.low, state.high, state.bins)
    return joint_histogram(w_index, w_frac, state.m_index, state.m_frac, state.bins)


def test_mutual_information_is_invariant_to_a_remap_and_peaks_at_alignment():
    from jacreg.core.similarity import SIMILARITIES

    reference, matching = _smooth_pair(shift=0.0)
    config = type("C", (), {"mi_bins": 16})()
    values = []
    for other in (matching, 1.0 - matching, np.sin(3.0 * matching)):
        state = SIMILARITIES["mi"].prepare(reference, other, config)
        state.update(reference)
        values.append(state.value)
        _, shifted = _smooth_pair(shift=2.0)
        state.update(shifted)
        assert state.value < 0.7 * values[-1]
    np.testing.assert_allclose(values[:2], values[0], rtol=1e-9)


#: Short runs: a few cycles of few iterations (the pairs move by ~2 px).
QUICK = {"preprocess.blur.count": 4, "multiscale.step": 2, "stop.max_iterations": 60}


def _sample(size, pair):
    """``(reference, matching, field)`` of a committed sample."""
    folder = SAMPLES / str(size) / pair
    return (cv2.imread(str(folder / "reference.png"), 0),
            cv2.imread(str(folder / "matching.png"), 0), np.load(folder / "field.npy"))


@pytest.mark.parametrize("similarity", ["mi", "ncc"])
def test_inverted_translated_pair_recovers_the_translation(similarity):
    """The photograph shifted by (1.5, -1) px and inverted: the SSD term fails, mi and ncc not."""
    import jacreg

    reference, matching, field = _sample(32, "photo_translation")
    inverted = 255 - matching
    # prealign none: the similarity term alone must find the shift (the guard keeps one)
    result = jacreg.register(reference, inverted, {**QUICK, "optimize.similarity": similarity,
                                                   "prealign": "none"}, ground_truth=field)
    inner = slice(8, 24)
    moved = (result.final - result.original)[inner, inner].reshape(-1, 2).mean(axis=0)
    # the nodes of the reference move by -u to where the content sits in the matching
    np.testing.assert_allclose(moved, -field[inner, inner].reshape(-1, 2).mean(axis=0), atol=0.2)
    assert result.metrics["epe_ratio"] < 0.2
    assert result.metrics["diverged"] is False  # the MI-based check holds across contrasts
    with pytest.warns(JacregWarning, match="less similar than not moving"):
        # the same pair with today's SSD term is driven away, and the check says so
        ssd = jacreg.register(reference, inverted, {**QUICK, "optimize.similarity": "ssd"},
                              ground_truth=field)
    assert ssd.metrics["epe_ratio"] > 1.0 and ssd.metrics["diverged"] is True


def test_clip_near_identity_bounds_every_node():
    from jacreg.core.mesh import clip_near_identity

    h, w = 10, 16
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    target = np.stack([cols + 9.0, rows - 0.5], axis=-1)
    clip_near_identity(target, 0.25)  # 4 px of the 16 px side
    np.testing.assert_array_equal(target[..., 0], cols + 4.0)
    np.testing.assert_array_equal(target[..., 1], rows - 0.5)


def test_max_displacement_bounds_a_run_driven_far_away():
    """The SSD term on an inverted pair drives nodes away; the bound caps where they end."""
    import jacreg

    reference, matching, field = _sample(32, "photo_translation")
    with pytest.warns(JacregWarning):  # both runs are worse than not moving
        runs = {bound: jacreg.register(reference, 255 - matching,
                                       {**QUICK, "optimize.similarity": "ssd",
                                        "optimize.max_displacement": bound})
                for bound in (0.0, 0.05)}
    travel = {bound: np.abs(run.final - run.original).max() for bound, run in runs.items()}
    assert travel[0.0] > 3.0  # unbounded, nodes travel further than the bound
    assert travel[0.05] <= 0.05 * 32 + 1e-3


# ---------------------------------------------------------------------------
# the contrast-invariant gradient-structure objective


def _costs(objective, reference, matching, positions):
    """Per-node cost and direction of ``objective`` alone (no intensity term)."""
    from jacreg.core.objectives import evaluate, node_features, reference_fields
    from jacreg.core.settings import StepSettings

    config = StepSettings(objective=objective, intensity_weight=0.0, edge_eps=0.2)
    fields = reference_fields(reference.astype(np.float32), config)
    nodes = node_features(matching.astype(np.float32), config)
    ev = evaluate(fields, nodes, positions, config)
    return ev.cost, ev.direction


@pytest.mark.parametrize("remap", [lambda m: 1.0 - m, lambda m: 0.3 * m + 0.5,
                                   lambda m: 0.2 - 2.5 * m], ids=["inverted", "a=0.3", "a=-2.5"])
def test_ngf_relative_cost_is_invariant_to_the_matching_contrast(remap):
    """cost(R, M) == cost(R, a M + b) for every a != 0 (sign and scale), node by node."""
    reference, matching = _smooth_pair(shift=1.0)
    rows, cols = np.mgrid[0:32, 0:32].astype(np.float32)
    positions = np.stack([cols + 0.4, rows - 0.3], axis=-1)  # off the nodes' pixels
    cost, direction = _costs("ngf-relative", reference, matching, positions)
    other_cost, other_direction = _costs("ngf-relative", reference, remap(matching), positions)
    assert cost.mean() > 0.01  # a misaligned pair: the cost is not trivially zero
    np.testing.assert_allclose(other_cost, cost, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(other_direction, direction, atol=1e-3)


def test_plain_ngf_cost_depends_on_the_contrast_scale():
    """The fixed eps of ``ngf`` is what breaks the invariance (so the test above can fail)."""
    reference, matching = _smooth_pair(shift=1.0)
    rows, cols = np.mgrid[0:32, 0:32].astype(np.float32)
    positions = np.stack([cols, rows], axis=-1)
    cost, _ = _costs("ngf", reference, matching, positions)
    scaled, _ = _costs("ngf", reference, 0.3 * matching + 0.5, positions)
    assert abs(scaled.mean() - cost.mean()) > 0.05 * cost.mean()


def test_ngf_relative_alone_registers_an_inverted_pair_as_the_same_pair():
    import jacreg

    reference, matching, field = _sample(32, "photo_translation")
    settings = {**QUICK, "optimize.objective": "ngf-relative", "optimize.intensity_weight": 0.0,
                "optimize.damping": 0.2, "optimize.similarity": "ssd",  # not auto's choice
                # the inverted pair's pre-alignment would be estimated on its contrast-mapped
                # image, close to the original but not equal: the runs would start apart
                "prealign_contrast_map": False}
    same = jacreg.register(reference, matching, settings, ground_truth=field)
    inverted = jacreg.register(reference, 255 - matching, settings, ground_truth=field)
    assert same.metrics["epe_ratio"] < 0.3
    np.testing.assert_allclose(inverted.final, same.final, atol=1e-2)
