"""Bad and borderline values (issue 11): fixed points, ranges, scales, divergence, errors."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

import jacreg
from jacreg.cli import main
from jacreg.config import RunConfig, load_config, load_yaml, resolve
from jacreg.errors import ConfigError, ImageError, JacregNotice, JacregWarning, UsageError
from jacreg.io import check_pair, read_image, read_pair, unit_scale, write_json

from .conftest import FAST, sample_paths


@pytest.fixture
def runner():
    return CliRunner()

# ---------------------------------------------------------------------------
# identical images are a fixed point


@pytest.mark.parametrize("mode", ["global", "local-rigid", "local-non-rigid"])
@pytest.mark.parametrize("objective", ["determinant", "normalized-determinant", "ngf"])
@pytest.mark.parametrize("intensity", [0.0, 1000.0])
def test_identical_images_give_a_zero_field(mode, objective, intensity):
    image = read_image(sample_paths("elastic")["reference"], notify=False)
    result = jacreg.register(image, image, {
        "mode": mode, "optimize.objective": objective, "optimize.intensity_weight": intensity,
        "optimize.fold_guard": True, "optimize.regularization.fluid_sigma": 1.0,
        "preprocess.blur.count": 4, "multiscale.step": 2, "stop.max_iterations": 20,
    })
    # not a single node moves, so the warped image is the matching image itself
    assert np.array_equal(result.final, result.original)
    assert np.abs(result.field).max() == 0.0
    assert result.metrics["ncc_after"] == pytest.approx(1.0, abs=1e-12)


# ---------------------------------------------------------------------------
# finite ranges, non-finite positions, strict JSON (item 7)


def _float_keys() -> list[str]:
    """Every float leaf key of the run config (dotted)."""
    rows = []

    def walk(model, prefix):
        for name, info in model.model_fields.items():
            sub = info.annotation
            if isinstance(sub, type) and issubclass(sub, BaseModel):
                walk(sub, f"{prefix}{name}.")
            elif sub is float or sub == (float | None):
                rows.append(f"{prefix}{name}")

    walk(RunConfig, "")
    return rows


def test_every_float_key_has_a_finite_range():
    keys = _float_keys()
    assert "optimize.regularization.fluid_sigma" in keys and len(keys) >= 13
    for key in keys:
        for value in (float("inf"), float("-inf"), float("nan"), 1e300):
            with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
                resolve({}, {key: value})


def test_fluid_sigma_1e300_is_one_line_with_exit_2(runner, write_config):
    path = write_config({**sample_paths("elastic"), **FAST})
    result = runner.invoke(main, ["run", str(path), "--set",
                                  "optimize.regularization.fluid_sigma=1e300", "-q"])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        "jacreg: error: config key 'optimize.regularization.fluid_sigma': Input should be less "
        "than or equal to 500 (got '1e300')"]


def test_non_finite_positions_stop_the_run_with_exit_1(runner, write_config, tmp_path,
                                                       monkeypatch):
    import jacreg.core.optimizer as optimize

    real = optimize.node_velocity

    def poisoned(*args, **kwargs):  # a numerical blow-up at one node
        velocity = real(*args, **kwargs)
        velocity[3, 4, 0] = np.inf
        return velocity

    monkeypatch.setattr(optimize, "node_velocity", poisoned)
    out = tmp_path / "out"
    result = runner.invoke(main, ["run", str(write_config({**sample_paths("elastic"), **FAST})),
                                  "-o", str(out), "-q"])
    assert result.exit_code == 1
    assert result.stderr.startswith("jacreg: error: the node positions became non-finite")
    assert "at 1 node(s)" in result.stderr and len(result.stderr.splitlines()) == 1
    assert not out.exists()  # nothing that looks like a result


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def test_metrics_json_is_strict_with_non_finite_values_as_null(tmp_path):
    write_json(tmp_path / "m.json", {"a": float("nan"), "b": [np.float32(np.inf), 1.5],
                                     "c": {"d": np.float64(2.0), "e": -np.inf}, "f": True})
    assert _strict((tmp_path / "m.json").read_text()) == {
        "a": None, "b": [None, 1.5], "c": {"d": 2.0, "e": None}, "f": True}


# ---------------------------------------------------------------------------
# intensity scales (item 8)


def test_each_pixel_type_gets_its_documented_scale():
    ramp = np.arange(64).reshape(8, 8)
    assert unit_scale(ramp.astype(np.uint8))[0].max() == pytest.approx(63 / 255)
    assert unit_scale(ramp.astype(np.uint16))[0].max() == pytest.approx(63 / 65535)
    assert unit_scale(ramp > 31)[1] == "type"
    kept, how = unit_scale(ramp / 100.0)  # float on [0, 1]: kept as it is
    assert how == "type" and np.array_equal(kept, ramp / 100.0)
    for data in (ramp.astype(np.int32) * 50 + 7, ramp.astype(np.float32) * 4.0,
                 ramp.astype(np.int16) - 20):
        with pytest.warns(JacregNotice, match=r"scaled by their range"):
            scaled, how = unit_scale(data, "reference")
        assert how == "range" and scaled.min() == 0.0 and scaled.max() == 1.0
        np.testing.assert_allclose(scaled, ramp / 63.0, atol=1e-12)


def test_two_scales_in_one_pair_are_named_in_a_notice():
    image = read_image(sample_paths("elastic")["reference"], notify=False)
    as_uint8 = np.rint(image / image.max() * 255).astype(np.uint8)  # spans 0..255
    as_int32 = as_uint8.astype(np.int32)
    with pytest.warns(JacregNotice) as notes:
        ref, mat = check_pair(as_uint8, as_int32)
    texts = [str(note.message) for note in notes]
    assert any("reference (uint8) was scaled by its pixel type, matching (int32) by its "
               "data's range" in text for text in texts)
    np.testing.assert_array_equal(ref, mat)  # data spanning 0..255: both scales agree


def test_a_float_tiff_of_0_to_255_is_scaled_like_its_8_bit_pair(tmp_path):
    paths = sample_paths("elastic")
    matching = cv2.imread(paths["matching"], cv2.IMREAD_UNCHANGED)
    tiff = tmp_path / "matching.tiff"
    cv2.imwrite(str(tiff), matching.astype(np.float32))  # 0..255 as float: unscaled before
    with pytest.warns(JacregNotice) as notes:
        ref, mat = read_pair(paths["reference"], tiff)
    assert [str(note.message).split(":")[0] for note in notes] == [
        "matching image matching.tiff",  # float32 pixels scaled by their range 0..230 to 0..1
        "reference image reference.png (uint8) was scaled by its pixel type, matching image "
        "matching.tiff (float32) by its data's range"]
    low, high = matching.min(), matching.max()
    np.testing.assert_allclose(mat, (matching - low) / (high - low), atol=1e-12)
    assert 0.0 <= ref.min() and ref.max() <= 1.0


# ---------------------------------------------------------------------------
# divergence (item 10)


def test_a_run_worse_than_not_moving_warns_and_says_diverged(smooth_pair):
    reference, matching = smooth_pair
    settings = {"preprocess.blur.count": 2, "multiscale.step": 1, "stop.max_iterations": 20}
    result = jacreg.register(reference, matching, settings)
    assert result.metrics["diverged"] is False
    assert result.metrics["ncc_after"] >= result.metrics["ncc_before"]
    with pytest.warns(JacregWarning,
                      match=r"less similar than not moving \(mutual information \d\.\d\d -> "):
        # inverted contrast: the SSD intensity term (pinned: auto would not use it here)
        # drives the mesh off the blobs
        result = jacreg.register(reference, 1.0 - matching,
                                 {**settings, "optimize.similarity": "ssd"})
    assert result.metrics["diverged"] is True
    assert result.metrics["mi_image_after"] < 0.98 * result.metrics["mi_image_before"]


@pytest.mark.slow
def test_the_cli_shows_divergence_as_one_warning_line(runner, write_config, tmp_path):
    path = write_config({**sample_paths("elastic_inverted"), **FAST,
                         "optimize": {"similarity": "ssd"}})  # auto would not diverge
    result = runner.invoke(main, ["run", str(path), "-o", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 0, result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "jacreg: warning: the registration made the images less similar than not moving "
        "(mutual information ")
    metrics = _strict((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["diverged"] is True and "ncc_after" in metrics


# ---------------------------------------------------------------------------
# one line instead of a traceback


@pytest.mark.parametrize(("content", "message"), [
    ("npz", "is a .npz archive (arrays: field)"),
    ("string", "holds <U3 values; expected floats"),
    ("structured", "holds [('dx', '<f4'), ('dy', '<f4')] values"),
    ("object", "is not a numeric .npy array"),
    ("text", "is not a numeric .npy array"),
    ("shape", "has shape (4, 4, 2), expected (32, 32, 2)"),
])
def test_a_bad_ground_truth_is_one_line_with_exit_2(runner, write_config, tmp_path, content,
                                                     message):
    truth = tmp_path / "truth.npy"
    if content == "npz":
        np.savez(tmp_path / "truth.npz", field=np.zeros((32, 32, 2)))
        truth = tmp_path / "truth.npz"
    elif content == "string":
        np.save(truth, np.full((32, 32, 2), "abc"))
    elif content == "structured":
        np.save(truth, np.zeros((32, 32, 2), dtype=[("dx", "<f4"), ("dy", "<f4")]))
    elif content == "object":
        np.save(truth, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    elif content == "text":
        truth.write_text("not numpy\n")
    else:
        np.save(truth, np.zeros((4, 4, 2)))
    paths = {**sample_paths("elastic"), "ground_truth": str(truth)}
    result = runner.invoke(main, ["run", str(write_config({**paths, **FAST})), "-q",
                                  "-o", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert len(result.stderr.splitlines()) == 1 and message in result.stderr
    assert "allow_pickle" not in result.stderr  # no advice to load pickles


def test_the_python_api_refuses_a_path_and_a_wrong_field_with_usage_errors(smooth_pair):
    reference, matching = smooth_pair
    with pytest.raises(ConfigError, match=r"not the path 'cfg\.yaml'.*jacreg\.load_config"):
        jacreg.register(reference, matching, "cfg.yaml")
    with pytest.raises(ConfigError, match="not list"):
        jacreg.register(reference, matching, ["mode"])
    with pytest.raises(ImageError, match=r"has shape \(31, 32, 2\), expected \(32, 32, 2\)"):
        jacreg.register(reference, matching, {"stop.max_iterations": 1},
                        ground_truth=np.zeros((31, 32, 2)))
    assert issubclass(ImageError, UsageError) and issubclass(ConfigError, UsageError)


# ---------------------------------------------------------------------------
# the smaller ones


def test_a_directory_given_as_an_image_says_so(tmp_path):
    with pytest.raises(ImageError, match="is a directory, not an image file"):
        read_image(tmp_path, "reference")


def test_a_libpng_message_becomes_part_of_the_one_line(tmp_path, capfd):
    data = bytearray(open(sample_paths("elastic", 64)["reference"], "rb").read())
    data[200] ^= 0x55  # inside the compressed pixel data
    broken = tmp_path / "broken.png"
    broken.write_bytes(bytes(data))
    with pytest.raises(ImageError, match=r"cannot be read \(.*libpng error: .*\): "):
        read_image(broken, "reference")
    assert capfd.readouterr().err == ""  # libpng wrote nothing of its own


def test_duplicate_yaml_keys_are_refused_with_key_and_lines(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("mode: global\nstop:\n  tol: 0.1\n  patience: 3\n  tol: 0.2\n")
    with pytest.raises(ConfigError, match=r"c\.yaml: duplicate key 'tol' at line 5 "
                                          r"\(first at line 3\)"):
        load_config(path)
    path.write_text("base: &b {tol: 0.1}\nstop:\n  <<: *b\n  tol: 0.2\n")  # merges may override
    assert load_yaml(path)["stop"] == {"tol": 0.2}


def test_an_empty_schedule_gets_a_clear_message():
    with pytest.raises(ConfigError, match=r"^config key 'multiscale\.schedule': needs at least "
                                          r"one entry \(got \[\]\)$"):
        resolve({"multiscale": {"schedule": []}})


def _frames(tmp_path, suffix):
    from PIL import Image

    ramp = (np.arange(16 * 16).reshape(16, 16) % 256).astype(np.uint8)
    path = tmp_path / f"frames{suffix}"
    first, second = Image.fromarray(ramp), Image.fromarray(255 - ramp)
    first.save(path, save_all=True, append_images=[second])
    return path, ramp


@pytest.mark.parametrize("suffix", [".tif", ".gif"])
def test_a_multi_frame_file_says_which_frame_is_used(tmp_path, suffix):
    path, ramp = _frames(tmp_path, suffix)
    with pytest.warns(JacregNotice) as notes:  # a GIF is a palette image too
        image = read_image(path, "reference")
    assert any(str(note.message) == f"reference image {path.name} has 2 frames (pages); the "
               "first is used" for note in notes)
    assert np.corrcoef(image.ravel(), ramp.ravel())[0, 1] > 0.99  # the first, not the second


def test_gray_alpha_and_palette_files_are_named_as_such(tmp_path):
    from PIL import Image

    ramp = (np.arange(16 * 16).reshape(16, 16) % 256).astype(np.uint8)
    Image.fromarray(np.dstack([ramp, np.full_like(ramp, 255)]), "LA").save(tmp_path / "la.png")
    Image.fromarray(ramp).convert("P").save(tmp_path / "p.png")
    with pytest.warns(JacregNotice, match=r"la\.png is gray with an alpha channel; the alpha"):
        gray = read_image(tmp_path / "la.png", "reference")
    np.testing.assert_allclose(gray, ramp / 255.0)
    with pytest.warns(JacregNotice, match=r"p\.png is a palette \(indexed-colour\) image"):
        read_image(tmp_path / "p.png", "reference")


@pytest.mark.slow
def test_the_cli_shows_a_notice_as_one_note_line(runner, write_config, tmp_path):
    from PIL import Image

    paths = sample_paths("elastic")
    gray = cv2.imread(paths["reference"], cv2.IMREAD_UNCHANGED)
    Image.fromarray(np.dstack([gray, np.full_like(gray, 255)]), "LA").save(tmp_path / "la.png")
    path = write_config({**paths, **FAST, "reference": str(tmp_path / "la.png")})
    result = runner.invoke(main, ["run", str(path), "-o", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 0, result.stderr
    assert result.stderr == ("jacreg: note: reference image la.png is gray with an alpha "
                             "channel; the alpha channel is dropped\n")


def test_validate_checks_sweep_grid_points_and_image_files(runner, write_config, tmp_path):
    paths = sample_paths("elastic")
    sweep = write_config({**paths, "sweep": {"optimize.step": [0.5, 0.25]}}, "sweep.yaml")
    result = runner.invoke(main, ["validate", str(sweep)])
    assert result.exit_code == 0, result.stderr
    assert yaml.safe_load(result.stdout)["optimize"]["step"] == 0.3  # the base config
    assert result.stdout.rstrip().endswith("# sweep: 2 grid point(s) over optimize.step, "
                                           "each valid")
    bad = write_config({**paths, "sweep": {"optimize.step": [0.5, 20]}}, "bad.yaml")
    result = runner.invoke(main, ["validate", str(bad)])
    assert result.exit_code == 2 and result.stderr.startswith(
        "jacreg: error: grid point step-20: config key 'optimize.step': ")
    missing = write_config({**paths, "matching": str(tmp_path / "nope.png")}, "missing.yaml")
    result = runner.invoke(main, ["validate", str(missing)])
    assert result.exit_code == 2
    assert result.stderr == f"jacreg: error: matching image not found: {tmp_path / 'nope.png'}\n"
    result = runner.invoke(main, ["run", str(sweep), "-q"])
    assert result.exit_code == 2 and "is a sweep config (it has a 'sweep:' section); run it " \
        f"with 'jacreg sweep {sweep}'" in result.stderr


# ---------------------------------------------------------------------------
# property: whatever the numbers, one line or a result, and strict JSON


def _number_keys() -> list[str]:
    """Every int and float leaf key of the run config."""
    keys = []

    def walk(model, prefix):
        for name, info in model.model_fields.items():
            sub = info.annotation
            if isinstance(sub, type) and issubclass(sub, BaseModel):
                walk(sub, f"{prefix}{name}.")
            elif sub in (int, float) or sub in (int | None, float | None):
                keys.append(f"{prefix}{name}")

    walk(RunConfig, "")
    return keys


def _yaml_number(value) -> str:
    if isinstance(value, float) and math.isnan(value):
        return ".nan"
    if isinstance(value, float) and math.isinf(value):
        return ".inf" if value > 0 else "-.inf"
    return repr(value)


_NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),  # any float, 1e300 and inf included
    st.floats(min_value=0.0, max_value=20.0),  # mostly valid values, so that runs happen
    st.integers(min_value=-3, max_value=40),  # small: counts and iterations cost time
)


@settings(max_examples=25, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(_number_keys()), _NUMBERS), min_size=1, max_size=3,
                unique_by=lambda item: item[0]))
def test_any_number_in_any_key_gives_a_result_or_one_line(write_config, monkeypatch, changes):
    # the pictures are not under test here and would take most of the time
    monkeypatch.setattr("jacreg.report.folder.write_pictures",
                        lambda folder, result, *args, **kwargs: [])
    config = write_config({**sample_paths("elastic"), "preprocess": {"blur": {"count": 2}},
                           "multiscale": {"enabled": False}, "stop": {"max_iterations": 3}})
    overrides = [arg for key, value in changes for arg in ("--set", f"{key}={_yaml_number(value)}")]
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "out"
        result = CliRunner().invoke(main, ["run", str(config), "-o", str(out), "-q", *overrides])
        assert result.exit_code in (0, 1, 2), result.output
        assert "Traceback" not in result.output
        assert result.exception is None or isinstance(result.exception, SystemExit), \
            repr(result.exception)
        errors = [line for line in result.stderr.splitlines() if "error" in line]
        if result.exit_code:
            assert len(errors) == 1 and errors[0].startswith("jacreg: error: ")
            assert not out.exists()
        else:
            metrics = _strict((out / "metrics.json").read_text())
            assert isinstance(metrics["diverged"], bool)
