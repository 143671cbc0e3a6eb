"""Masks (``reference_mask``, ``matching_mask``): what lies outside them leaves the inside alone."""

import json
import warnings

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

import jacreg
from jacreg.batch import frame_configs, load_batch
from jacreg.cli import main
from jacreg.core.masks import fill_outside, level_mask, restrict_reference
from jacreg.core.metrics import interior_mask, ncc
from jacreg.core.objectives import reference_fields
from jacreg.core.settings import StepSettings
from jacreg.core.similarity import CrossCorrelationState, hat_weights, joint_histogram
from jacreg.errors import ImageError, JacregWarning

from .conftest import SAMPLES, sample_paths

#: A 32 px run of a fraction of a second.
QUICK = {"preprocess.blur.count": 4, "multiscale.step": 2, "stop.max_iterations": 40}

y, x = np.mgrid[0:32, 0:32]
#: A disk of radius 11 px in the middle: the inside of both masks.
DISK = (x - 15.5) ** 2 + (y - 15.5) ** 2 < 11**2


def _pair(name: str = "elastic") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    folder = SAMPLES / "32" / name
    read = [cv2.imread(str(folder / f), cv2.IMREAD_GRAYSCALE) / 255.0
            for f in ("reference.png", "matching.png")]
    return read[0], read[1], np.load(folder / "field.npy")


def _stripes(phase: float) -> np.ndarray:
    """A strong pattern unrelated to the pair (diagonal stripes of full contrast)."""
    return 0.5 + 0.5 * np.sin(2 * np.pi * (x + y + phase) / 6.0)


def _corrupted(reference, matching):
    """The pair with its outside replaced by stripes in opposite phases (a false match)."""
    return np.where(DISK, reference, _stripes(0.0)), np.where(DISK, matching, _stripes(3.0))


def _register(reference, matching, config, **masks):
    with warnings.catch_warnings():  # an unmasked run on the corrupted pair may "diverge"
        warnings.simplefilter("ignore", JacregWarning)
        return jacreg.register(reference, matching, config, **masks)


def _noisy_outside(reference, matching):
    rng = np.random.default_rng(3)
    return [np.where(DISK, image, rng.random(image.shape)) for image in (reference, matching)]


def _inside_change(config, masks):
    """Largest change of the inside nodes and field when the outside pixels are replaced."""
    reference, matching, _ = _pair()
    clean = _register(reference, matching, config, **masks)
    changed = _register(*_noisy_outside(reference, matching), config, **masks)
    return (float(np.abs(clean.final - changed.final)[DISK].max()),
            float(np.abs(clean.field - changed.field)[DISK].max()))


BOTH = {"reference_mask": DISK, "matching_mask": DISK}
slow = pytest.mark.slow


@pytest.mark.parametrize("extra", [
    {},
    {"optimize.similarity": "mi"},
    pytest.param({"optimize.similarity": "ncc"}, marks=slow),
    pytest.param({"mode": "local-non-rigid"}, marks=slow),
    pytest.param({"optimize.objective": "normalized-determinant",
                  "optimize.intensity_weight": 0}, marks=slow),
    pytest.param({"preset": "thesis", "preprocess.blur.count": 4,
                  "stop.max_iterations": 20}, marks=slow),
    pytest.param({"prealign": "rigid"}, marks=slow),
    pytest.param({"method": "opencv-dis"}, marks=slow),
])
def test_changing_the_outside_leaves_the_inside_unchanged(extra):
    nodes, field = _inside_change({**QUICK, **extra}, BOTH)
    assert nodes <= 1e-6 and field <= 1e-6


def test_without_masks_the_outside_changes_the_inside():
    # the check above can fail: the same change moves an unmasked result
    nodes, field = _inside_change(QUICK, {})
    assert nodes > 1e-2 and field > 1e-2


@slow
def test_masks_hold_on_downsampled_levels():
    # 64 px with blur 32: the first cycles run on a 32 px mesh (multiscale.downsample)
    folder = SAMPLES / "64" / "elastic"
    reference, matching = (cv2.imread(str(folder / f), cv2.IMREAD_GRAYSCALE) / 255.0
                           for f in ("reference.png", "matching.png"))
    yy, xx = np.mgrid[0:64, 0:64]
    disk = (xx - 31.5) ** 2 + (yy - 31.5) ** 2 < 22**2
    config = {"preprocess.blur.count": 32, "multiscale.step": 8, "stop.max_iterations": 30}
    rng = np.random.default_rng(4)
    noisy = [np.where(disk, image, rng.random(image.shape)) for image in (reference, matching)]
    clean = _register(reference, matching, config, reference_mask=disk, matching_mask=disk)
    changed = _register(*noisy, config, reference_mask=disk, matching_mask=disk)
    assert max(c.downsample for c in clean.cycles) == 2
    assert np.abs(clean.field - changed.field)[disk].max() <= 1e-6


def test_a_mask_inside_everywhere_is_bit_identical_to_no_mask():
    reference, matching, truth = _pair()
    plain = jacreg.register(reference, matching, QUICK, ground_truth=truth)
    full = jacreg.register(reference, matching, QUICK, ground_truth=truth,
                           reference_mask=np.full((32, 32), 255, np.uint8),
                           matching_mask=np.ones((32, 32), bool))
    assert np.array_equal(plain.final, full.final)
    assert np.array_equal(plain.field, full.field)
    assert np.array_equal(plain.warped, full.warped)
    timing = {"wall_time_s", "optimize_time_s", "cycles"}
    assert {k: v for k, v in plain.metrics.items() if k not in timing} == \
        {k: v for k, v in full.metrics.items() if k not in timing}
    assert full.metrics["mask_fraction"] == 1.0


def test_metrics_are_taken_inside_the_reference_mask():
    reference, matching, truth = _pair()
    junk_ref, junk_mat = _corrupted(reference, matching)
    masked = _register(junk_ref, junk_mat, QUICK, reference_mask=DISK)
    plain = _register(junk_ref, junk_mat, QUICK)
    assert masked.metrics["mask_fraction"] == pytest.approx(DISK.mean())
    assert plain.metrics["mask_fraction"] == 1.0
    # the stripes in opposite phases anti-correlate outside: over the whole image NCC is low
    assert masked.metrics["ncc_before"] == pytest.approx(ncc(reference, matching, DISK))
    assert masked.metrics["ncc_before"] > plain.metrics["ncc_before"] + 0.5
    for key in ("mse_before", "mi_before", "mi_image_before"):
        assert masked.metrics[key] != pytest.approx(plain.metrics[key], rel=1e-3)


def test_a_masked_run_ignores_a_corrupted_outside():
    reference, matching, truth = _pair()
    junk_ref, junk_mat = _corrupted(reference, matching)
    # the SSD term for both: similarity auto would switch it off for the unmasked run, whose
    # stripes in opposite phases make the pair look like two contrasts (the masked run's
    # auto judges the inside only, tested below), and a strong one (the weight of 30 the
    # defaults use leaves the NGF cost more say, and the stripes mislead the unmasked run
    # less: masked 0.37 px, unmasked 0.50 px)
    config = {**QUICK, "optimize.similarity": "ssd", "optimize.intensity_weight": 30000.0}
    masked = _register(junk_ref, junk_mat, config, reference_mask=DISK, matching_mask=DISK)
    plain = _register(junk_ref, junk_mat, config)
    pixels = DISK & interior_mask(DISK.shape)

    def epe(result):
        return float(np.linalg.norm(result.field - truth, axis=-1)[pixels].mean())

    identity = float(np.linalg.norm(truth, axis=-1)[pixels].mean())
    # measured: masked 0.41 px, unmasked 1.02 px, identity 0.93 px
    assert epe(masked) < 0.6 * identity
    assert epe(masked) < 0.5 * epe(plain)


def test_masked_ground_truth_metrics_are_inside_the_mask():
    reference, matching, truth = _pair()
    result = _register(reference, matching, QUICK, ground_truth=truth, reference_mask=DISK)
    pixels = DISK & interior_mask(DISK.shape)
    expected = np.linalg.norm(result.field - truth, axis=-1)[pixels].mean()
    assert result.metrics["epe_mean"] == pytest.approx(expected)
    assert result.metrics["epe_identity"] == pytest.approx(
        np.linalg.norm(truth, axis=-1)[pixels].mean())


@pytest.mark.parametrize(("mask", "message"), [
    (np.ones((16, 32)), "reference_mask is 32x16, the reference image is 32x32"),
    (np.zeros((32, 32)), "reference_mask is empty"),
    (np.full((32, 32), np.nan), "NaN or infinite"),
])
def test_bad_mask_arrays_are_refused(mask, message):
    reference, matching, _ = _pair()
    with pytest.raises(ImageError, match=message):
        jacreg.register(reference, matching, QUICK, reference_mask=mask)


# ---------------------------------------------------------------------------
# the command line


@pytest.fixture
def masked_config(write_config, tmp_path):
    def write(mask: np.ndarray | None = None, name: str = "mask.png", **extra):
        if mask is not None:
            cv2.imwrite(str(tmp_path / name), mask)
        return write_config({**sample_paths("elastic"), **QUICK, "reference_mask": name,
                             "matching_mask": name, **extra})

    return write


def test_a_cli_run_with_masks_reports_the_mask(masked_config, tmp_path):
    config = masked_config(DISK.astype(np.uint8) * 255, **{"output.pictures": "none"})
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["run", str(config), "-o", str(out), "-q"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["mask_fraction"] == pytest.approx(DISK.mean())
    # the relative mask path was resolved against the config's folder
    written = (out / "config.yaml").read_text()
    assert f"reference_mask: {tmp_path / 'mask.png'}" in written


@pytest.mark.parametrize(("mask", "message"), [
    (np.full((16, 24), 255, np.uint8), "reference mask mask.png is 24x16, the reference image "
                                       "is 32x32"),
    (np.zeros((32, 32), np.uint8), "reference mask mask.png is empty"),
    (None, "reference mask image not found"),
])
def test_bad_masks_exit_2_with_one_line(masked_config, tmp_path, mask, message):
    config = masked_config(mask)
    result = CliRunner().invoke(main, ["run", str(config), "-o", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 2
    assert message in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_an_unreadable_mask_exits_2(masked_config, tmp_path):
    (tmp_path / "mask.png").write_bytes(b"not a png")
    result = CliRunner().invoke(main, ["run", str(masked_config()), "-o",
                                       str(tmp_path / "out"), "-q"])
    assert result.exit_code == 2
    assert "reference mask image cannot be read" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_a_batch_gives_every_frame_the_same_masks(write_config, tmp_path):
    paths = sample_paths("elastic")
    config = write_config({"reference": paths["reference"],
                           "matching": [paths["matching"], paths["reference"]],
                           "reference_mask": "r.png", "matching_mask": "m.png",
                           "batch": {"reference": "previous"}})
    configs = frame_configs(load_batch(config), tmp_path / "frames")
    assert [c["reference_mask"] for c in configs] == [str(tmp_path / "r.png")] * 2
    assert [c["matching_mask"] for c in configs] == [str(tmp_path / "m.png")] * 2


# ---------------------------------------------------------------------------
# the parts


def test_fill_outside_depends_on_the_inside_only():
    rng = np.random.default_rng(0)
    image = rng.random((32, 32))
    filled = fill_outside(image, DISK)
    assert np.array_equal(filled[DISK], image[DISK])
    other = np.where(DISK, image, rng.random((32, 32)))
    assert np.array_equal(fill_outside(other, DISK), filled)
    # each outside pixel holds an inside value: the nearest one
    assert np.isin(filled[~DISK], image[DISK]).all()
    assert fill_outside(image, None) is image


def test_level_masks_keep_half_covered_pixels_and_never_vanish():
    level = level_mask(DISK, (16, 16))
    assert level.shape == (16, 16)
    area = cv2.resize(DISK.astype(np.float32), (16, 16), interpolation=cv2.INTER_AREA)
    assert np.array_equal(level, area >= 0.5)
    speck = np.zeros((64, 64), bool)
    speck[10, 10] = True  # a quarter of a coarse pixel: kept rather than lost
    assert level_mask(speck, (32, 32)).sum() == 1


def test_reference_fields_exert_no_force_outside_the_mask():
    reference = _pair()[0]
    settings = StepSettings()
    fields = reference_fields(reference, settings, DISK)
    plain = reference_fields(reference, settings)
    for channel in (0, 1, 3):
        assert not fields.values[~DISK, channel].any()
    assert not fields.derivatives[~DISK].any()
    assert np.array_equal(fields.values[DISK], plain.values[DISK])
    assert np.array_equal(fields.values[..., 2], plain.values[..., 2])
    values, derivatives = plain.values.copy(), plain.derivatives.copy()
    restrict_reference(values, derivatives, None)
    assert np.array_equal(values, plain.values)


def test_weighted_statistics_equal_those_of_the_inside_nodes():
    rng = np.random.default_rng(1)
    warped, matching = rng.random((32, 32)), rng.random((32, 32))
    w = hat_weights(warped, 0, 1, 8)
    m = hat_weights(matching, 0, 1, 8)
    weighted = joint_histogram(*w, *m, 8, DISK.astype(float))
    subset = joint_histogram(w[0][DISK], w[1][DISK], m[0][DISK], m[1][DISK], 8)
    np.testing.assert_allclose(weighted, subset, atol=1e-12)
    # NCC windows: weights all one are the plain windows
    plain, ones = CrossCorrelationState(matching, 2), CrossCorrelationState(matching, 2,
                                                                             np.ones((32, 32)))
    plain.update(warped)
    ones.update(warped)
    np.testing.assert_allclose(ones.cost, plain.cost, atol=1e-6)


def test_the_pictures_outline_the_reference_mask(tmp_path):
    from jacreg.report.folder import picture_jobs

    reference, matching, _ = _pair()
    result = _register(reference, matching, QUICK, reference_mask=DISK)
    plain = _register(reference, matching, QUICK)
    for run, name in ((result, "masked"), (plain, "plain")):
        folder = tmp_path / name
        folder.mkdir()
        for names, draw in picture_jobs(run):
            if names == ("checkerboard.png",):
                draw(folder)
    board = cv2.imread(str(tmp_path / "masked" / "checkerboard.png"), cv2.IMREAD_COLOR)
    cyan = np.all(board == (255, 255, 0), axis=-1)
    # the outline runs around the disk: about its circumference (2 pi 11 px, 8x enlarged)
    assert 0.5 * 2 * np.pi * 11 * 8 < cyan.sum() < 2 * 2 * np.pi * 11 * 8
    plain_board = cv2.imread(str(tmp_path / "plain" / "checkerboard.png"), cv2.IMREAD_UNCHANGED)
    assert plain_board.ndim == 2  # no mask: the gray picture as before


def test_a_sweep_passes_the_mask_keys_through(write_config, tmp_path):
    from jacreg.sweep import grid_points, load_sweep, resolve_point

    config = write_config({**sample_paths("elastic"), "reference_mask": "r.png",
                           "sweep": {"matching_mask": ["a.png", "b.png"]}})
    sweep = load_sweep(config)
    resolved = [resolve_point(sweep, point, tmp_path / "out") for point in grid_points(sweep)]
    assert [c["matching_mask"] for c in resolved] == [str(tmp_path / "a.png"),
                                                      str(tmp_path / "b.png")]
    assert {c["reference_mask"] for c in resolved} == {str(tmp_path / "r.png")}


def test_validate_checks_that_the_masks_exist(masked_config):
    result = CliRunner().invoke(main, ["validate", str(masked_config())])
    assert result.exit_code == 2
    assert "reference mask image not found" in result.output


def test_similarity_auto_judges_the_inside_of_the_masks():
    reference, matching, _ = _pair()
    junk_ref, junk_mat = _corrupted(reference, matching)
    masked = _register(junk_ref, junk_mat, QUICK, reference_mask=DISK, matching_mask=DISK)
    plain = _register(junk_ref, junk_mat, QUICK)
    assert masked.metrics["similarity_used"] == "ssd"  # one contrast inside
    assert plain.metrics["similarity_used"] == "mi"  # the opposite-phase stripes outside
