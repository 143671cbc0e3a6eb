"""``jacreg apply``: other images and points carried through a finished run."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from jacreg.apply import map_points, read_run_map, warp_image
from jacreg.cli import main
from jacreg.config import resolve
from jacreg.run import run_experiment

from .conftest import FAST, sample_paths


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A finished 32 px run of the bundled ``translation`` phantom pair."""
    paths = sample_paths("translation")
    config = resolve({**FAST, "reference": paths["reference"], "matching": paths["matching"],
                      "output": {"pictures": "none"}})
    folder, _ = run_experiment(config, tmp_path_factory.mktemp("apply") / "run",
                               progress=False)
    return folder


def _matching() -> np.ndarray:
    return cv2.imread(sample_paths("translation")["matching"], cv2.IMREAD_UNCHANGED)


def test_apply_to_the_matching_image_reproduces_warped_png(run_folder, tmp_path):
    result = CliRunner().invoke(main, ["apply", str(run_folder),
                                       sample_paths("translation")["matching"]])
    assert result.exit_code == 0, result.output
    out = run_folder / "applied" / "matching_warped.png"
    assert result.output.strip() == str(out)
    warped = cv2.imread(str(run_folder / "warped.png"), cv2.IMREAD_UNCHANGED)
    applied = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert applied.dtype == np.uint8
    # the run's own rasterisation: equal up to the rounding of 8-bit values
    assert np.abs(applied.astype(int) - warped).max() <= 1
    assert (applied != warped).mean() < 0.01


@pytest.mark.parametrize("method", ["opencv-dis", "simpleitk-demons"])
def test_apply_reproduces_a_baselines_warped_png(method, tmp_path):
    # a baseline's warped image is resampled along its field, not drawn by a mesh
    if method.startswith("simpleitk"):
        pytest.importorskip("SimpleITK")
    paths = sample_paths("elastic", 64)
    config = resolve({**FAST, "method": method, "reference": paths["reference"],
                      "matching": paths["matching"], "output": {"pictures": "none"}})
    folder, _ = run_experiment(config, tmp_path / "run", progress=False)
    run = read_run_map(folder)
    assert not run.by_mesh
    applied = warp_image(run, _read(paths["matching"]))
    warped = _read(str(folder / "warped.png"))
    assert np.abs(applied.astype(int) - warped).max() <= 1


def _read(path: str) -> np.ndarray:
    return cv2.imread(path, cv2.IMREAD_UNCHANGED)


def test_colour_16_bit_and_float_keep_type_and_channels(run_folder):
    run = read_run_map(run_folder)
    gray = _matching()
    gray_warped = warp_image(run, gray)
    colour = np.dstack([gray, 255 - gray, gray // 2])
    colour_warped = warp_image(run, colour)
    assert colour_warped.shape == (32, 32, 3) and colour_warped.dtype == np.uint8
    np.testing.assert_array_equal(colour_warped[..., 0], gray_warped)
    np.testing.assert_array_equal(colour_warped[..., 2], warp_image(run, gray // 2))
    deep = warp_image(run, gray.astype(np.uint16) * 257)
    assert deep.dtype == np.uint16
    assert np.abs(deep.astype(float) - gray_warped.astype(float) * 257).max() <= 257
    real = warp_image(run, gray.astype(np.float32) / 255)
    assert real.dtype == np.float32
    assert np.abs(real * 255 - gray_warped).max() <= 0.5 + 1e-4


def test_labels_keep_only_the_label_values(run_folder, tmp_path):
    labels = np.full((32, 32), 3, np.uint8)
    labels[8:20, 6:18] = 7
    labels[14:28, 16:30] = 200
    path = tmp_path / "labels.png"
    cv2.imwrite(str(path), labels)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["apply", str(run_folder), str(path), "--labels",
                                       "-o", str(out)])
    assert result.exit_code == 0, result.output
    warped = cv2.imread(str(out / "labels_warped.png"), cv2.IMREAD_UNCHANGED)
    assert warped.dtype == np.uint8
    assert set(np.unique(warped)) == {3, 7, 200}
    # linear interpolation would have mixed values at the region edges
    assert set(np.unique(warp_image(read_run_map(run_folder), labels))) - {0, 3, 7, 200}


def test_labels_move_with_an_integer_translation(tmp_path):
    run = read_run_map(_constant_run(tmp_path / "run", (2.0, -1.0)))
    labels = (np.arange(24 * 32).reshape(24, 32) % 251).astype(np.uint16)
    warped = warp_image(run, labels, labels=True)
    assert warped.dtype == np.uint16
    # warped(x) = labels(x + u): rows 1.., columns ..-2 are exact, the rest border-replicated
    np.testing.assert_array_equal(warped[1:, :-2], labels[:-1, 2:])
    np.testing.assert_array_equal(warped[0, :-2], labels[0, 2:])


def _constant_run(folder, shift):
    """A synthetic run folder whose field is the constant ``shift`` (dx, dy)."""
    folder.mkdir()
    gy, gx = np.mgrid[0:24, 0:32].astype(np.float32)
    identity = np.stack([gx, gy], axis=-1)
    field = np.broadcast_to(np.float32(shift), identity.shape).copy()
    np.savez_compressed(folder / "nodes.npz", final=identity - field, field=field)
    return folder


def test_points_round_trip_through_a_known_translation(tmp_path):
    run = _constant_run(tmp_path / "run", (2.25, -1.5))
    points = tmp_path / "points.csv"
    points.write_text("x,y,name\n0,0,a\n10.5,7.25,b\n31,23,c\n", encoding="utf-8")
    result = CliRunner().invoke(main, ["apply", str(run), "--points", str(points)])
    assert result.exit_code == 0, result.output
    with (run / "applied" / "points_mapped.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["x", "y", "x_matching", "y_matching"]
    mapped = np.array([[float(r[k]) for k in ("x", "y", "x_matching", "y_matching")]
                       for r in rows])
    np.testing.assert_allclose(mapped[:, 2:] - mapped[:, :2], [[2.25, -1.5]] * 3, atol=1e-6)


def test_map_points_interpolates_bilinearly():
    gy, gx = np.mgrid[0:8, 0:8].astype(np.float32)
    field = np.stack([0.5 * gx, -0.25 * gy], axis=-1)  # linear: bilinear is exact
    points = np.array([[2.5, 3.75], [6.2, 0.4]])
    expected = points + points * [0.5, -0.25]
    np.testing.assert_allclose(map_points(field, points), expected, atol=1e-6)


def test_refusals_are_one_line_and_write_nothing(run_folder, tmp_path):
    runner = CliRunner()
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((16, 16), np.uint8))
    out = tmp_path / "out"
    result = runner.invoke(main, ["apply", str(run_folder), str(small), "-o", str(out)])
    assert result.exit_code == 2
    assert result.output.strip().count("\n") == 0
    assert "16x16 px but the run's images are 32x32" in result.output
    assert not out.exists()
    points = tmp_path / "p.csv"
    points.write_text("x,y\n40,3\n", encoding="utf-8")
    result = runner.invoke(main, ["apply", str(run_folder), "--points", str(points),
                                  "-o", str(out)])
    assert result.exit_code == 2 and "row 1: (40.0, 3.0) lies outside" in result.output
    # an existing file is kept unless --force, and with --force only ours are replaced
    out.mkdir()
    mine = out / "matching_warped.png"
    mine.write_bytes(b"mine")
    other = out / "notes.txt"
    other.write_text("keep", encoding="utf-8")
    args = ["apply", str(run_folder), sample_paths("translation")["matching"], "-o", str(out)]
    result = runner.invoke(main, args)
    assert result.exit_code == 2 and "exists; use --force" in result.output
    assert mine.read_bytes() == b"mine"
    assert runner.invoke(main, [*args, "--force"]).exit_code == 0
    assert cv2.imread(str(mine)) is not None and other.read_text(encoding="utf-8") == "keep"
    assert sorted(p.name for p in out.iterdir()) == ["matching_warped.png", "notes.txt"]


def test_cli_keeps_float_tiff_and_16_bit_png(run_folder, tmp_path):
    gray = _matching()
    cv2.imwrite(str(tmp_path / "real.tif"), gray.astype(np.float32) / 255)
    cv2.imwrite(str(tmp_path / "deep.png"), gray.astype(np.uint16) * 257)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["apply", str(run_folder), str(tmp_path / "real.tif"),
                                       str(tmp_path / "deep.png"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    real = cv2.imread(str(out / "real_warped.tif"), cv2.IMREAD_UNCHANGED)
    deep = cv2.imread(str(out / "deep_warped.png"), cv2.IMREAD_UNCHANGED)
    assert real.dtype == np.float32 and deep.dtype == np.uint16
    warped = cv2.imread(str(run_folder / "warped.png"), cv2.IMREAD_UNCHANGED).astype(float)
    assert np.abs(real * 255 - warped).max() <= 0.5 + 1e-4
    assert np.abs(deep / 257 - warped).max() <= 1.0
