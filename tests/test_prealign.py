"""Pre-alignment numerics: estimating a global transform, resampling, composing."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from jacreg.core import prealign

from .conftest import SAMPLES


def _pair(name: str, size: int = 64):
    """A bundled pair; the large-rotation ones are in ``samples/prealign/``."""
    folder = SAMPLES / ("prealign" if "_scale" in name else "") / str(size) / name
    reference = cv2.imread(str(folder / "reference.png"), cv2.IMREAD_GRAYSCALE)
    matching = cv2.imread(str(folder / "matching.png"), cv2.IMREAD_GRAYSCALE)
    return reference, matching, np.load(folder / "field.npy")


def _moved(reference: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """The matching image of a known ``A``: ``M(A x) = R(x)``, i.e. ``M = R(A^-1 y)``."""
    h, w = reference.shape
    return cv2.warpAffine(reference.astype(np.float32), cv2.invertAffineTransform(matrix),
                          (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT)


def _interior_epe(matrix: np.ndarray, field: np.ndarray) -> float:
    border = field.shape[0] // 10
    error = np.hypot(*(prealign.affine_field(matrix, field.shape[:2]) - field).transpose(2, 0, 1))
    return float(error[border:-border, border:-border].mean())


@pytest.mark.parametrize("angle, scale", [(35.0, 0.93), (-28.0, 1.08), (44.0, 1.0)])
def test_recovers_a_known_similarity(angle, scale):
    reference, _, _ = _pair("photo_translation", 128)
    truth = prealign.similarity_matrix(angle, scale, (3.0, -2.0), reference.shape)
    matrix = prealign.estimate(reference, _moved(reference, truth), "similarity")
    found_angle, found_scale = prealign.angle_and_scale(matrix)
    assert abs(found_angle - angle) <= 0.5
    assert abs(found_scale / scale - 1) <= 0.01
    assert _interior_epe(matrix, prealign.affine_field(truth, reference.shape)) <= 0.3


def test_a_large_image_is_refined_on_levels_up_to_the_finest_side_only(monkeypatch):
    reference, _, _ = _pair("photo_translation", 128)
    reference = cv2.resize(reference.astype(np.float32), (1024, 1024),
                           interpolation=cv2.INTER_CUBIC)
    truth = prealign.similarity_matrix(4.0, 1.0, (6.0, -5.0), reference.shape)
    sides = []
    solve = prealign._ecc

    def recorded(ref, *args):
        sides.append(max(ref.shape))
        return solve(ref, *args)

    monkeypatch.setattr(prealign, "_ecc", recorded)
    matrix = prealign.estimate(reference, _moved(reference, truth), "rigid")
    assert max(sides) == prealign.ECC_FINEST_SIDE  # refined there, and on nothing larger
    # scaled up from the 256 px level, within 0.02 px at 1024 px (measured 0.005; refining
    # down to 128 px only gave 0.02, down to 32 px 0.7)
    assert _interior_epe(matrix, prealign.affine_field(truth, reference.shape)) <= 0.02


@pytest.mark.parametrize("name", ["phantom_rot30_scale095", "phantom_rot45_scale110",
                                  "photo_rot25_scale090", "photo_rot40_scale105"])
def test_large_rotation_samples_are_recovered(name):
    reference, matching, field = _pair(name)
    matrix = prealign.estimate(reference, matching, "similarity")
    angle, scale = (float(part.removeprefix("rot").removeprefix("scale"))
                    for part in name.split("_")[1:])
    found_angle, found_scale = prealign.angle_and_scale(matrix)
    # the samples carry a small elastic part on top, so the fit is near, not at, the truth
    assert abs(found_angle - angle) <= 1.0
    assert abs(found_scale / (scale / 100) - 1) <= 0.015
    exact = prealign.similarity_matrix(angle, scale / 100, (0, 0), reference.shape)
    identity_epe = _interior_epe(prealign.identity(), field)
    assert _interior_epe(matrix, field) <= _interior_epe(exact, field) + 0.15
    assert _interior_epe(matrix, field) <= 0.05 * identity_epe


def test_inverted_contrast_is_recovered_on_gradients_only():
    reference, matching, field = _pair("photo_rot40_scale105")
    inverted = 255 - matching
    on_gradient = prealign.estimate(reference, inverted, "similarity")
    assert _interior_epe(on_gradient, field) <= 0.5
    on_intensity = prealign.estimate(reference, inverted, "similarity", on="intensity")
    assert _interior_epe(on_intensity, field) > 5.0  # why the default compares gradients


def test_translation_of_the_photo_pair():
    reference, matching, _ = _pair("photo_translation")
    matrix = prealign.estimate(reference, matching, "translation")
    np.testing.assert_array_equal(matrix[:, :2], np.eye(2))
    np.testing.assert_allclose(matrix[:, 2], [3.0, -2.0], atol=0.1)  # (1.5, -1) px at 32


def test_rigid_has_no_scale_and_affine_finds_a_shear():
    reference, _, _ = _pair("photo_translation", 128)
    rotation = prealign.similarity_matrix(20.0, 1.0, (1.0, 2.0), reference.shape)
    rigid = prealign.estimate(reference, _moved(reference, rotation), "rigid")
    angle, scale = prealign.angle_and_scale(rigid)
    assert abs(angle - 20.0) <= 0.5 and abs(scale - 1.0) <= 1e-9
    linear = rotation[:, :2] @ np.array([[1.0, 0.08], [0.0, 0.95]])
    centre = np.array([63.5, 63.5])  # the shear about the centre, then the same shift
    sheared = np.column_stack([linear, centre - linear @ centre + [1.0, 2.0]])
    affine = prealign.estimate(reference, _moved(reference, sheared), "affine")
    field = prealign.affine_field(sheared, reference.shape)
    assert _interior_epe(affine, field) <= 0.2
    # a similarity cannot follow the shear: the affine fit is the better one
    similarity = prealign.estimate(reference, _moved(reference, sheared), "similarity")
    assert _interior_epe(similarity, field) > 3 * _interior_epe(affine, field)


def test_none_is_the_identity_and_bad_arguments_say_so():
    image = np.random.default_rng(0).random((32, 32))
    np.testing.assert_array_equal(prealign.estimate(image, image, "none"), np.eye(2, 3))
    with pytest.raises(ValueError, match="kind='shear' is not one of none, translation"):
        prealign.estimate(image, image, "shear")
    with pytest.raises(ValueError, match="one size"):
        prealign.estimate(image, image[:16], "rigid")


def test_resample_is_the_matching_image_at_a_x():
    matching = np.arange(20 * 24, dtype=np.float32).reshape(20, 24)
    matrix = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 1.0]])  # A x = x + (2, 1)
    resampled = prealign.resample(matching, matrix)
    np.testing.assert_array_equal(resampled[:-1, :-2], matching[1:, 2:])
    np.testing.assert_array_equal(resampled[-1, :-2], matching[-1, 2:])  # border replicate


def test_compose_equals_the_analytic_map():
    h, w = 12, 16
    matrix = np.array([[0.9, -0.2, 3.0], [0.15, 1.1, -2.0]])
    shift = np.array([0.75, -1.25])
    field = np.broadcast_to(shift.astype(np.float32), (h, w, 2))
    composed = prealign.compose(matrix, field)
    gy, gx = np.mgrid[0:h, 0:w].astype(float)
    points = np.stack([gx, gy], axis=-1)
    analytic = points @ matrix[:, :2].T + matrix[:, :2] @ shift + matrix[:, 2] - points
    np.testing.assert_allclose(composed, analytic, atol=1e-5)
    np.testing.assert_array_equal(prealign.compose(np.eye(2, 3), field), field)


def test_compose_carries_the_matching_image_like_resample_then_field():
    y, x = np.mgrid[0:48, 0:48].astype(np.float32)
    matching = np.exp(-((x - 22) ** 2 + (y - 25) ** 2) / 60.0).astype(np.float32)
    matrix = prealign.similarity_matrix(25.0, 1.1, (1.5, -0.5), matching.shape)
    field = np.stack([2.0 * np.sin(y / 9), 1.5 * np.cos(x / 7)], axis=-1).astype(np.float32)

    def remap(image, u):
        return cv2.remap(image, x + u[..., 0], y + u[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)

    two_steps = remap(prealign.resample(matching, matrix), field)
    one_step = remap(matching, prealign.compose(matrix, field))
    # equal up to the second interpolation of the two-step path (mean 7e-4 of a peak of 1)
    assert np.abs(two_steps - one_step)[6:-6, 6:-6].mean() <= 1e-3
    # the check can fail: adding the field to A x - x (instead of A (x + u) - x) is off
    added = remap(matching, prealign.affine_field(matrix, matching.shape) + field)
    assert np.abs(added - one_step)[6:-6, 6:-6].mean() > 5e-3


PREALIGN_MANIFEST = json.loads((SAMPLES / "prealign" / "manifest.json").read_text())


def test_prealign_samples_are_the_generators_and_follow_the_convention(make_samples):
    assert {(e["size"], e["pair"]) for e in PREALIGN_MANIFEST} == {
        (size, pair) for size in (32, 64, 128) for pair in make_samples.SIMILARITY_PAIRS}
    for entry in (e for e in PREALIGN_MANIFEST if e["size"] == 32):
        reference, matching, field = _pair(entry["pair"], 32)
        made = make_samples.make_pair(entry["pair"], 32)
        np.testing.assert_array_equal(made[0], reference)
        np.testing.assert_array_equal(made[1], matching)
        np.testing.assert_allclose(made[2], field, atol=1e-5)
        # reference(x) = matching(x + u(x)), on the smoothed interior
        h, w = reference.shape
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        warped = cv2.remap(matching.astype(np.float32), gx + field[..., 0], gy + field[..., 1],
                           cv2.INTER_LINEAR)
        smooth = [cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)[4:-4, 4:-4]
                  for image in (reference, matching, warped)]
        assert np.abs(smooth[0] - smooth[2]).mean() <= 0.15 * np.abs(smooth[0] - smooth[1]).mean()


@pytest.mark.slow
def test_prealign_key_registers_a_large_rotation_and_every_output_is_of_the_composed_map(
        tmp_path):
    import jacreg
    from jacreg.apply import read_run_map, warp_image
    from jacreg.run import run_experiment

    reference, matching, truth = _pair("phantom_rot30_scale095", 32)
    fast = {"preprocess.blur.count": 8, "multiscale.step": 4}
    plain = jacreg.register(reference, matching, {**fast, "prealign": "none"}, ground_truth=truth)
    aligned = jacreg.register(reference, matching, {**fast, "prealign": "similarity"},
                              ground_truth=truth)
    assert aligned.metrics["epe_ratio"] < 0.25 * plain.metrics["epe_ratio"]
    angle, scale = prealign.angle_and_scale(np.asarray(aligned.metrics["prealign_matrix"]))
    assert abs(abs(angle) - 30) < 1.5 and abs(scale - 0.95) < 0.02
    assert plain.metrics["prealign_matrix"] == np.eye(2, 3).tolist()
    # ncc_before is the unaligned pair's; warp() and `jacreg apply` carry the original image
    from jacreg.core.metrics import ncc

    covered = aligned.rendering.covered
    assert aligned.metrics["ncc_before"] == pytest.approx(
        ncc(aligned.reference, aligned.matching, covered))
    np.testing.assert_allclose(aligned.warp(aligned.matching)[covered],
                               aligned.warped[covered], atol=1e-6)
    config = tmp_path / "c.yaml"
    folder = SAMPLES / "prealign" / "32" / "phantom_rot30_scale095"
    config.write_text(f"reference: {folder / 'reference.png'}\nmatching: {folder / 'matching.png'}"
                      "\nprealign: similarity\npreprocess: {blur: {count: 8}}\n"
                      "multiscale: {step: 4}\noutput: {pictures: none}\n")
    out, result = run_experiment(config, tmp_path / "out", progress=False)
    applied = warp_image(read_run_map(out), matching)
    written = cv2.imread(str(out / "warped.png"), cv2.IMREAD_GRAYSCALE)
    assert np.abs(applied.astype(int) - written.astype(int))[result.rendering.covered].max() <= 1


# --- the guard: a model is kept only where it makes the pair measurably more alike ---------


def _gray(name: str, size: int = 32):
    """A bundled pair as float images on [0, 1]."""
    reference, matching, field = _pair(name, size)
    return reference / 255.0, matching / 255.0, field


def test_guard_rejects_the_spurious_scale_of_a_purely_elastic_pair():
    reference, matching, _ = _gray("elastic")
    # unguarded, the similarity fit explains part of the elastic field by a zoom
    _, scale = prealign.angle_and_scale(prealign.estimate(reference, matching, "similarity"))
    assert abs(scale - 1) > 0.015
    for kind in ("similarity", "auto"):
        guarded = prealign.guarded_estimate(reference, matching, kind)
        assert guarded.kept in ("none", "translation", "rigid")
        assert abs(prealign.angle_and_scale(guarded.matrix)[1] - 1) < 1e-9
        assert guarded.rejected == (kind != "auto")


@pytest.mark.parametrize("invert", [False, True], ids=["same", "inverted"])
def test_guard_keeps_a_true_rotation_also_on_an_inverted_pair(invert):
    reference, _, _ = _gray("photo_translation", 64)
    truth = prealign.similarity_matrix(30.0, 1.0, (1.0, -2.0), reference.shape)
    matching = _moved(reference, truth)
    if invert:
        matching = 1.0 - matching  # another contrast: edges kept, their sign flipped
    guarded = prealign.guarded_estimate(reference, matching, "auto")
    assert guarded.kept in ("rigid", "similarity")
    angle, scale = prealign.angle_and_scale(guarded.matrix)
    assert abs(angle - 30.0) <= 0.5 and abs(scale - 1) <= 0.01
    assert not guarded.rejected
    assert prealign.guarded_estimate(reference, matching, "rigid").kept == "rigid"


def test_guard_settles_on_the_simplest_model_that_explains_a_translation():
    reference, matching, _ = _gray("photo_translation")
    guarded = prealign.guarded_estimate(reference, matching, "similarity")
    # rigid and similarity add nothing to the shift: the translation is what is kept
    assert guarded.kept == "translation" and guarded.rejected
    np.testing.assert_allclose(guarded.matrix[:, 2], [1.5, -1.0], atol=0.1)


def test_guard_dissimilarity_is_sign_invariant_and_falls_with_alignment():
    reference, _, _ = _gray("photo_translation", 64)
    truth = prealign.similarity_matrix(20.0, 1.0, (0, 0), reference.shape)
    matching = _moved(reference, truth)
    same = prealign.gradient_dissimilarities(reference, matching, [np.eye(2, 3), truth])
    inverted = prealign.gradient_dissimilarities(reference, 1 - matching, [np.eye(2, 3), truth])
    np.testing.assert_allclose(same, inverted, atol=1e-6)
    assert same[1] < 0.6 * same[0]


def test_guard_checks_its_kind():
    image = np.zeros((32, 32))
    with pytest.raises(ValueError, match="auto"):
        prealign.guarded_estimate(image, image, "shear")
    assert prealign.guarded_estimate(image, image, "none").kept == "none"


def test_prealign_kept_and_the_warning_of_a_rejected_request(tmp_path):
    import jacreg
    from jacreg.errors import JacregWarning
    from jacreg.run import run_experiment

    reference, matching, _ = _gray("elastic")
    fast = {"preprocess.blur.count": 4, "multiscale.step": 2, "stop.max_iterations": 30}
    with pytest.warns(JacregWarning, match="prealign: similarity .* kept none"):
        rejected = jacreg.register(reference, matching, {**fast, "prealign": "similarity"})
    plain = jacreg.register(reference, matching, {**fast, "prealign": "none"})
    assert rejected.metrics["prealign_kept"] == "none" == plain.metrics["prealign_kept"]
    assert rejected.metrics["prealign_matrix"] == np.eye(2, 3).tolist()
    np.testing.assert_array_equal(rejected.field, plain.field)  # kept none: the plain run
    folder = SAMPLES / "prealign" / "32" / "phantom_rot30_scale095"
    config = tmp_path / "c.yaml"
    config.write_text(f"reference: {folder / 'reference.png'}\nmatching: {folder / 'matching.png'}"
                      "\nprealign: auto\npreprocess: {blur: {count: 4}}\n"
                      "multiscale: {step: 2}\nstop: {max_iterations: 30}\n"
                      "output: {pictures: none}\n")
    out, _ = run_experiment(config, tmp_path / "out", progress=False)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["prealign_kept"] == "similarity"
    angle, scale = prealign.angle_and_scale(np.asarray(metrics["prealign_matrix"]))
    assert abs(angle - 30) < 1.5 and abs(scale - 0.95) < 0.02


def test_explicit_prealign_none_never_runs_ecc(monkeypatch):
    import jacreg

    def refuse(*args, **kwargs):
        raise AssertionError("ECC ran although prealign is none")

    monkeypatch.setattr(prealign.cv2, "findTransformECC", refuse)
    reference, matching, _ = _gray("elastic")
    result = jacreg.register(reference, matching, {"prealign": "none", "preprocess.blur.count": 4,
                                                   "stop.max_iterations": 10})
    assert result.metrics["prealign_kept"] == "none"
    with pytest.raises(AssertionError, match="ECC ran"):  # the patch does bite when asked
        jacreg.register(reference, matching, {"prealign": "rigid", "preprocess.blur.count": 4,
                                              "stop.max_iterations": 10})


def test_the_cli_shows_a_rejected_request_as_one_warning_line(tmp_path):
    from click.testing import CliRunner

    from jacreg.cli import main

    folder = SAMPLES / "32" / "elastic"
    config = tmp_path / "c.yaml"
    config.write_text(f"reference: {folder / 'reference.png'}\nmatching: {folder / 'matching.png'}"
                      "\nprealign: similarity\npreprocess: {blur: {count: 4}}\n"
                      "multiscale: {step: 2}\nstop: {max_iterations: 20}\n"
                      "output: {pictures: none}\n")
    result = CliRunner().invoke(main, ["run", str(config), "-o", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 0, result.output
    assert result.stderr.splitlines() == [
        "jacreg: warning: prealign: similarity did not make the pair more alike than not "
        "moving; kept none (metrics.json prealign_kept)"]
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["prealign_kept"] == "none"


def test_guard_rejects_a_fit_that_slides_the_image_away():
    # the two-stain pair: ECC's rigid fit turns 29 degrees and shifts 82 px, leaving 0.46 of
    # the reference covered; over that overlap the similarities improved by chance
    reference, matching = _pair("histology_stains", 128)[:2]
    fit = prealign.estimate(reference, matching, "rigid")
    assert prealign._covered(fit, reference.shape).mean() < prealign.GUARD_MIN_COVERAGE
    assert prealign.guarded_estimate(reference, matching, "rigid").kept == "none"


@pytest.mark.parametrize(("name", "models"), [("elastic", "auto"), ("phantom_rot10", "auto"),
                                              ("elastic_t2bias", "rigid"),
                                              ("elastic_nonmonotone", "rigid")])
def test_auto_tries_a_scale_only_on_a_pair_of_one_intensity_distribution(name, models):
    from jacreg.core.modality import check_modality
    from jacreg.methods import _prealign_models

    check = check_modality(*_pair(name, 64)[:2])
    assert _prealign_models("auto", check) == models
    assert _prealign_models("similarity", check) == "similarity"


@pytest.mark.parametrize("name", ["phantom_rot10_nonmonotone", "phantom_rot10_t2bias"])
def test_guard_keeps_a_true_rotation_across_a_non_monotone_contrast(name):
    # NGF gains only 3-4 % there (under the 4.5 % margin); the mutual information rises 10-20 %
    reference, matching, truth = _pair(name, 128)
    kept = prealign.guarded_estimate(reference, matching, "rigid")
    assert kept.kept == "rigid"
    assert abs(prealign.angle_and_scale(kept.matrix)[0] - 10.0) < 1.0
    # and the elastic pairs' spurious fits stay out, whatever the contrast
    for elastic in ("elastic", "elastic_nonmonotone", "elastic_t2bias"):
        reference, matching, _ = _pair(elastic, 128)
        assert prealign.guarded_estimate(reference, matching, "rigid").kept == "none"


def test_the_contrast_map_lets_the_guard_keep_the_rotation_of_a_small_non_monotone_pair():
    # at 32 px the non-monotone contrast scrambles the edges the guard and ECC compare: on
    # the pair itself no rigid fit passes; on the matching image mapped to the reference's
    # contrast the 10 degree rotation is found and kept
    import jacreg
    from jacreg.core.modality import check_modality
    from jacreg.methods import _contrast_judged

    reference, matching, truth = _pair("phantom_rot10_nonmonotone", 32)
    pair = reference / 255.0, matching / 255.0
    assert prealign.guarded_estimate(*pair, "rigid").kept == "none"
    judged = _contrast_judged(*pair, None, None, check_modality(*pair))
    kept = prealign.guarded_estimate(*judged, "rigid")
    assert kept.kept == "rigid"
    assert abs(prealign.angle_and_scale(kept.matrix)[0] - 10.0) < 2.0
    # through register: the elastic stage starts from it (EPE ratio 0.76 without the map)
    with_map = jacreg.register(reference, matching, ground_truth=truth).metrics
    without = jacreg.register(reference, matching, {"prealign_contrast_map": False},
                              ground_truth=truth).metrics
    assert (with_map["prealign_kept"], without["prealign_kept"]) == ("rigid", "none")
    assert (with_map["prealign_contrast_mapped"], without["prealign_contrast_mapped"]) == (
        True, False)
    assert with_map["epe_ratio"] < 0.3 < 0.6 < without["epe_ratio"]


def test_the_contrast_map_leaves_a_pair_of_one_contrast_and_the_two_stains_alone():
    from jacreg.core.modality import check_modality
    from jacreg.methods import _contrast_judged

    for name in ("phantom_rot10", "histology_stains"):  # one contrast; a map that explains little
        reference, matching = (image / 255.0 for image in _pair(name, 64)[:2])
        judged = _contrast_judged(reference, matching, None, None,
                                  check_modality(reference, matching))
        assert judged[0] is reference and judged[1] is matching
    import jacreg

    metrics = jacreg.register(reference, matching, {"stop.max_iterations": 5}).metrics
    assert metrics["prealign_contrast_mapped"] is False  # the two stains: the map was refused


@pytest.mark.parametrize("kind", ["auto", "rigid"])
def test_run_log_says_when_the_pre_alignment_was_estimated_on_the_mapped_image(kind, tmp_path):
    from jacreg.config import resolve
    from jacreg.run import run_experiment

    folder = SAMPLES / "32" / "phantom_rot10_nonmonotone"
    config = resolve({"reference": str(folder / "reference.png"),
                      "matching": str(folder / "matching.png"), "prealign": kind,
                      "stop.max_iterations": 3, "output.pictures": "none"})
    out, result = run_experiment(config, tmp_path / "run", progress=False)
    assert result.prealign_contrast_mapped
    lines = [line for line in (out / "run.log").read_text().splitlines()
             if "mapped to the reference's contrast" in line]
    assert len(lines) == 1 and f"prealign {kind}: kept rigid" in lines[0]
