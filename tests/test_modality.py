"""optimize.similarity: auto: the pair decides whether the SSD intensity term applies."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import jacreg
from jacreg.core import prealign
from jacreg.core.modality import MISMATCH_LIMIT, check_modality, intensity_mismatch

SAMPLES = Path(__file__).parents[1] / "samples"
ENTRIES = [e for e in json.loads((SAMPLES / "manifest.json").read_text()) if e.get("field")]

#: Short runs: a few cycles of few iterations (the pairs move by ~2 px).
QUICK = {"preprocess.blur.count": 4, "multiscale.step": 2, "stop.max_iterations": 60}


def _pair(entry):
    """``(reference, matching)`` of a manifest entry on [0, 1] (float64)."""
    return tuple(cv2.imread(str(SAMPLES / entry[k]), 0) / 255.0 for k in ("reference", "matching"))


def _sample(size, pair):
    entry = next(e for e in ENTRIES if e["size"] == size and e["pair"] == pair)
    return (*_pair(entry), np.load(SAMPLES / entry["field"]))


@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_every_mono_pair_keeps_ssd_and_every_multi_pair_goes_intensity_free(noise):
    """On every sample, also with Gaussian noise of 0.05 on both images."""
    rng = np.random.default_rng(7)
    wrong = []
    for entry in ENTRIES:
        reference, matching = (im + noise * rng.standard_normal(im.shape) for im in _pair(entry))
        check = check_modality(reference, matching)
        if check.same_contrast != (entry["modality"] == "mono"):
            wrong.append((entry["size"], entry["pair"], check))
    assert not wrong
    assert {e["modality"] for e in ENTRIES} == {"mono", "multi"}


@pytest.mark.parametrize("pair", ["phantom_rot10", "elastic_inverted", "photo_channels"])
def test_the_choice_is_the_same_after_a_prealignment(pair):
    """A rotated + scaled matching (as prealign resamples it) keeps its intensity distribution."""
    reference, matching, _ = _sample(64, pair)
    moved = prealign.resample(matching, prealign.similarity_matrix(20.0, 1.1, (2.0, -1.0),
                                                                   matching.shape))
    assert check_modality(reference, moved).same_contrast == check_modality(
        reference, matching).same_contrast


def test_mismatch_is_zero_for_one_distribution_and_large_for_an_inversion():
    reference, matching, _ = _sample(32, "photo_translation")
    assert intensity_mismatch(reference, reference) == 0.0
    assert intensity_mismatch(reference, matching) < 0.25 * MISMATCH_LIMIT
    assert intensity_mismatch(reference, 1.0 - matching) > 2 * MISMATCH_LIMIT


def test_a_symmetric_histogram_inverted_is_not_taken_for_the_same_contrast():
    """The distributions of I and 1 - I agree when I's is symmetric; the rank sign does not."""
    y, x = np.mgrid[0:32, 0:32]
    image = 0.5 + 0.4 * np.sin(x / 3.0) * np.cos(y / 4.0)
    check = check_modality(image, 1.0 - image)
    assert check.mismatch < MISMATCH_LIMIT and check.correlation < -0.9
    assert not check.same_contrast


@pytest.mark.parametrize("size", [32, 64])
def test_the_defaults_register_an_inverted_pair(size):
    """The defaults (auto) on an inverted pair: auto's two-contrast setting, EPE ratio < 0.5."""
    reference, matching, field = _sample(size, "photo_translation")
    result = jacreg.register(reference, 1.0 - matching, QUICK, ground_truth=field)
    assert result.metrics["similarity_used"] == "mi"  # auto's TWO_CONTRASTS
    assert result.metrics["intensity_mismatch"] > MISMATCH_LIMIT
    assert result.metrics["epe_ratio"] < 0.5
    assert result.metrics["diverged"] is False


def test_the_defaults_keep_ssd_on_a_mono_pair_as_an_explicit_ssd_run():
    reference, matching, field = _sample(32, "elastic")
    auto = jacreg.register(reference, matching, QUICK, ground_truth=field)
    ssd = jacreg.register(reference, matching, {**QUICK, "optimize.similarity": "ssd"},
                          ground_truth=field)
    assert auto.metrics["similarity_used"] == ssd.metrics["similarity_used"] == "ssd"
    assert "intensity_mismatch" not in ssd.metrics  # only auto decides
    np.testing.assert_array_equal(auto.final, ssd.final)


def test_the_choice_is_made_on_the_prealigned_pair_and_reported():
    reference, matching, field = _sample(32, "photo_translation")
    result = jacreg.register(reference, 1.0 - matching, {**QUICK, "prealign": "translation"},
                             ground_truth=field)
    assert result.metrics["similarity_used"] == "mi"
    assert result.metrics["epe_ratio"] < 0.5


def test_auto_sets_exactly_the_intensity_free_keys_on_a_pair_of_two_contrasts():
    """Valid optimize keys (model_copy does not validate), set there and nowhere else."""
    from jacreg.core.modality import TWO_CONTRASTS, TWO_CONTRASTS_BLUR
    from jacreg.methods import as_config
    from jacreg.methods.jacobian import resolve_similarity
    from jacreg.schema import OptimizeConfig

    config = as_config({})
    assert set(TWO_CONTRASTS) <= set(OptimizeConfig.model_fields)
    reference, matching, _ = _sample(32, "elastic_inverted")
    chosen, check = resolve_similarity(reference, matching, config)
    assert not check.same_contrast
    values = chosen.optimize.model_dump()
    OptimizeConfig.model_validate(values)
    assert {key: values[key] for key in TWO_CONTRASTS} == TWO_CONTRASTS
    default = config.optimize.model_dump()
    assert {k: v for k, v in values.items() if k not in TWO_CONTRASTS} == {
        k: v for k, v in default.items() if k not in TWO_CONTRASTS}
    # besides the optimize keys only the blur count, which the config left unset
    assert chosen.preprocess.blur.count == TWO_CONTRASTS_BLUR != config.preprocess.blur.count
    assert chosen.preprocess.model_dump() == {
        **config.preprocess.model_dump(),
        "blur": {**config.preprocess.blur.model_dump(), "count": TWO_CONTRASTS_BLUR}}
    assert chosen.multiscale == config.multiscale
    reference, matching, _ = _sample(32, "elastic")
    mono, _ = resolve_similarity(reference, matching, config)
    assert mono.optimize.model_dump() == {**default, "similarity": "ssd"}
    assert mono.preprocess == config.preprocess


def test_auto_keeps_a_blur_count_that_the_config_sets():
    from jacreg.methods import as_config
    from jacreg.methods.jacobian import resolve_similarity

    reference, matching, _ = _sample(32, "elastic_inverted")
    for count in (64, 40):  # the default value set explicitly stays too
        config = as_config({"preprocess": {"blur": {"count": count}}})
        chosen, check = resolve_similarity(reference, matching, config)
        assert not check.same_contrast and chosen.optimize.similarity == "mi"
        assert chosen.preprocess.blur.count == count


@pytest.mark.slow
def test_the_mi_term_of_auto_lowers_the_error_of_the_intensity_free_cost_alone():
    """auto (light MI, percentile steps) beats NGF alone on a non-monotone elastic pair."""
    reference, matching, field = _sample(64, "elastic_nonmonotone")
    auto = jacreg.register(reference, matching, QUICK, ground_truth=field)
    alone = jacreg.register(reference, matching,
                            {**QUICK, "optimize.similarity": "ssd", "optimize.intensity_weight": 0,
                             "optimize.objective": "ngf-relative", "optimize.damping": 0.2},
                            ground_truth=field)
    assert auto.metrics["similarity_used"] == "mi"
    assert auto.metrics["epe_ratio"] < alone.metrics["epe_ratio"] - 0.02


@pytest.mark.filterwarnings("ignore::jacreg.errors.JacregWarning")  # the thesis may diverge
def test_the_thesis_preset_pins_the_intensity_term_off():
    from jacreg.methods import as_config

    thesis = as_config({"preset": "thesis"})
    assert thesis.optimize.similarity == "ssd" and thesis.optimize.intensity_weight == 0.0
    reference, matching, _ = _sample(32, "phantom_rot10_inverted")
    result = jacreg.register(reference, matching,
                             {"preset": "thesis", "preprocess.blur.count": 2,
                              "preprocess.perona_malik.iterations": 0,
                              "stop.max_iterations": 5})
    assert result.metrics["similarity_used"] == "none"
    assert "intensity_mismatch" not in result.metrics


# ---------------------------------------------------------------------------
# divergence on unrelated images (the edge alignment)


def test_edge_alignment_is_invariant_to_the_contrast_and_drops_with_a_shift():
    from jacreg.core.modality import edge_agreement

    def edge_alignment(reference, other):
        return edge_agreement(reference, other)[0]

    reference, matching, _ = _sample(64, "photo_translation")
    value = edge_alignment(reference, reference)
    assert value == pytest.approx(1.0)
    for remap in (1.0 - reference, 0.3 * reference + 0.5, -2.0 * reference):
        assert edge_alignment(reference, remap) == pytest.approx(value, rel=1e-5)
    assert edge_alignment(reference, np.roll(reference, 6, axis=1)) < 0.8
    assert np.isnan(edge_alignment(reference, np.full_like(reference, 0.5)))


def test_edge_counterparts_do_not_depend_on_the_contrast_and_are_few_for_unrelated_images():
    from jacreg.core.modality import edge_agreement
    from jacreg.result import EDGES_SHARED

    reference, matching, _ = _sample(64, "photo_translation")
    alignment, counterpart = edge_agreement(reference, reference)
    assert alignment == pytest.approx(1.0) and EDGES_SHARED < counterpart < 1.0
    for remap in (1.0 - reference, 0.3 * reference + 0.5, -2.0 * reference):
        assert edge_agreement(reference, remap)[1] == pytest.approx(counterpart, rel=1e-5)
    phantom, _, _ = _sample(64, "elastic")
    assert edge_agreement(phantom, matching)[1] < 0.5 * EDGES_SHARED
    assert np.isnan(edge_agreement(reference, np.full_like(reference, 0.5))[1])


@pytest.mark.parametrize(("reference", "matching"), [
    ("elastic", "photo_channels"), ("photo_translation", "elastic")])
def test_registering_two_unrelated_images_is_flagged_diverged(reference, matching):
    """The registration raises the pair's mutual information, but cannot align the edges."""
    from jacreg.errors import JacregWarning
    from jacreg.result import EDGES_ALIGNED, EDGES_SHARED

    fixed, _, _ = _sample(32, reference)
    _, moving, _ = _sample(32, matching)
    with pytest.warns(JacregWarning, match="did not align the images' edges"):
        result = jacreg.register(fixed, moving, QUICK)
    assert result.metrics["mi_image_after"] > 0.98 * result.metrics["mi_image_before"]
    assert result.metrics["edge_alignment_after"] < EDGES_ALIGNED
    assert result.metrics["edge_counterpart_after"] < EDGES_SHARED
    assert result.metrics["diverged"] is True


def test_a_well_registered_pair_whose_remap_folds_edges_is_not_flagged(make_samples):
    """A 40 degree rotation + scale of the photograph in the T2-like contrast, 64 px.

    The registration is close to the truth, but the remap (non-monotone, times a bias field)
    leaves the edges aligned at about 0.9 only, below :data:`EDGES_ALIGNED`, which alone
    flagged the run: most edges keep their counterpart, which unrelated images lack.
    """
    import warnings

    from jacreg.errors import JacregWarning
    from jacreg.result import EDGES_ALIGNED, EDGES_SHARED

    pair, size = "photo_rot40_scale105", 64
    folder = SAMPLES / "prealign" / str(size) / pair
    reference = cv2.imread(str(folder / "reference.png"), 0)
    image, (_, inverse) = make_samples.pair_definition(pair, size)
    other = make_samples.remapped_image(image, "t2bias")
    matching = make_samples.quantize(make_samples.bias_field(size)
                                     * make_samples.render(other, size, inverse))
    with warnings.catch_warnings():
        warnings.simplefilter("error", JacregWarning)
        result = jacreg.register(reference, matching, ground_truth=np.load(folder / "field.npy"))
    metrics = result.metrics
    assert metrics["epe_ratio"] < 0.1
    assert metrics["edge_alignment_after"] < EDGES_ALIGNED  # the edge alignment alone: flagged
    assert metrics["edge_counterpart_after"] > EDGES_SHARED + 0.03
    assert metrics["diverged"] is False


@pytest.mark.parametrize("pair", ["phantom_rot10_t2bias", "photo_channels", "elastic"])
def test_a_good_registration_is_not_flagged(pair):
    reference, matching, field = _sample(32, pair)
    result = jacreg.register(reference, matching, QUICK, ground_truth=field)
    assert result.metrics["epe_ratio"] < 1.0
    assert result.metrics["edge_alignment_after"] > 0.95
    assert result.metrics["diverged"] is False


@pytest.mark.slow
def test_the_short_blur_schedule_of_two_contrasts_keeps_the_small_motions_of_an_elastic_pair():
    """T2-like + bias field, 128 px: auto's blur count finds what blur 16 loses.

    ``preprocess.blur.count: 16`` (auto's count before) ends at an EPE ratio of 0.526 on
    this pair (one run costs as much as this test); auto's 5 at 0.424.
    """
    from jacreg.core.modality import TWO_CONTRASTS_BLUR

    reference, matching, field = _sample(128, "elastic_t2bias")
    auto = jacreg.register(reference, matching, ground_truth=field)
    assert auto.metrics["similarity_used"] == "mi"
    assert auto.metrics["cycles"][0]["blur"] == TWO_CONTRASTS_BLUR < 16
    assert auto.metrics["epe_ratio"] < 0.45
    assert not auto.metrics["diverged"]


def test_the_contrast_map_undoes_a_non_monotone_remap_and_refuses_an_unrelated_image():
    from jacreg.core.modality import contrast_mapped

    y, x = np.mgrid[0:48, 0:48] / 47.0
    reference = 0.5 + 0.4 * np.sin(5 * x) * np.cos(4 * y)  # smooth, values 0.1 .. 0.9
    remapped = 0.5 + 0.5 * np.sin(1.5 * np.pi * reference)  # up, then down: not invertible
    mapped = contrast_mapped(reference, remapped)
    # where the remap is one-to-one (matching values under 0.6 come from the falling part
    # only) the map returns the reference; elsewhere it averages the two branches
    one_to_one = remapped < 0.6
    assert np.abs(mapped - reference)[one_to_one].mean() < 0.01
    assert np.abs(remapped - reference)[one_to_one].mean() > 0.4
    assert np.abs(mapped - reference).mean() < 0.1 < 0.4 < np.abs(remapped - reference).mean()
    assert np.corrcoef(mapped.ravel(), reference.ravel())[0, 1] > 0.8
    noise = np.random.default_rng(0).random(reference.shape)
    assert contrast_mapped(reference, noise) is None  # explains a few % of the variance
    assert contrast_mapped(reference, np.full_like(reference, 0.3)) is None  # flat
    # too few pixels for 16 bins: without the floor 18 of these 20 unrelated pairs would pass
    rng = np.random.default_rng(1)
    small = [contrast_mapped(rng.random((4, 4)), rng.random((4, 4))) for _ in range(20)]
    assert all(mapped is None for mapped in small)
    inside = np.zeros(reference.shape, bool)
    inside[10:20, 10:20] = True  # 100 pixels inside the mask
    assert contrast_mapped(reference, remapped, inside) is None
    assert contrast_mapped(reference, remapped, ~inside) is not None  # 2204 pixels


def test_the_thesis_preset_pins_the_contrast_map_off():
    from jacreg.methods import as_config

    assert as_config({"preset": "thesis"}).prealign_contrast_map is False
    assert as_config({}).prealign_contrast_map is True


def test_a_run_made_worse_is_flagged_by_its_edges_where_the_mutual_information_rose():
    """The two-stain pair at 64 px with noise of 0.05 (the bench's noisy pairs' seeds).

    The registration ends further from the truth than not moving, yet the mutual
    information rose a little; the edges neither align nor have counterparts.
    """
    import importlib.util

    from jacreg.errors import JacregWarning
    from jacreg.result import EDGES_ALIGNED, EDGES_SHARED

    path = SAMPLES.parent / "benchmarks" / "noisy_pairs.py"
    spec = importlib.util.spec_from_file_location("noisy_pairs", path)
    noisy_pairs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(noisy_pairs)
    reference, matching, field = _sample(64, "histology_stains")
    name = "64/histology_stains/0.05"
    with pytest.warns(JacregWarning, match="did not align the images' edges"):
        result = jacreg.register(noisy_pairs.noisy(reference, 0.05, name + "/reference"),
                                 noisy_pairs.noisy(matching, 0.05, name + "/matching"),
                                 ground_truth=field)
    metrics = result.metrics
    assert metrics["epe_ratio"] > 1.0  # worse than not moving
    assert metrics["mi_image_after"] > metrics["mi_image_before"]  # which MI does not tell
    assert metrics["edge_alignment_after"] < EDGES_ALIGNED
    assert metrics["edge_counterpart_after"] < EDGES_SHARED
    assert metrics["diverged"] is True


def test_the_edge_rule_judges_edges_that_never_meet_and_leaves_flat_images_alone():
    from jacreg.core.modality import edge_agreement
    from jacreg.result import EDGES_ALIGNED, EDGES_SHARED, edges_unaligned

    left, right = np.zeros((32, 32)), np.zeros((32, 32))
    left[:, 5:8] = 1.0  # a bar on the left ...
    right[:, 24:27] = 1.0  # ... and one on the right: edges in both, never at one place
    alignment, counterpart = edge_agreement(left, right)
    assert np.isnan(alignment) and counterpart < EDGES_SHARED
    assert edges_unaligned(alignment, counterpart)
    assert not edges_unaligned(*edge_agreement(left, np.zeros((32, 32))))  # no edges: not judged
    assert not edges_unaligned(*edge_agreement(left, left))  # one image: aligned
    assert edges_unaligned(EDGES_ALIGNED - 0.01, EDGES_SHARED - 0.01)
    assert not edges_unaligned(EDGES_ALIGNED - 0.01, EDGES_SHARED + 0.01)
