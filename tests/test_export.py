"""``jacreg export``: the run's field for ITK, ANTs, Slicer, Middlebury and numpy."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from jacreg.cli import main
from jacreg.config import resolve
from jacreg.export import FLO_MAGIC, export_field, read_flo, read_run_field
from jacreg.run import run_experiment

from .conftest import FAST

sitk = pytest.importorskip("SimpleITK")


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    """Two smooth 32 px 8-bit PNGs (Gaussian blobs), the matching shifted by (1.5, -1.0) px.

    Smooth, so that ITK's bilinear interpolation and the mesh's per-triangle linear
    interpolation of ``warped.png`` agree to rounding (on the thin skull of the phantom
    they differ by up to 22/255).
    """
    folder = tmp_path_factory.mktemp("pair")
    y, x = np.mgrid[0:32, 0:32].astype(float)

    def blobs(dx: float, dy: float) -> np.ndarray:
        image = (0.6 * np.exp(-((x - 12 - dx) ** 2 + (y - 14 - dy) ** 2) / 30.0)
                 + 0.4 * np.exp(-((x - 20 - dx) ** 2 + (y - 19 - dy) ** 2) / 18.0))
        return np.rint(image * 255).astype(np.uint8)

    paths = {"reference": folder / "reference.png", "matching": folder / "matching.png"}
    cv2.imwrite(str(paths["reference"]), blobs(0.0, 0.0))
    cv2.imwrite(str(paths["matching"]), blobs(1.5, -1.0))
    return paths


@pytest.fixture(scope="module")
def run_folder(pair_files, tmp_path_factory):
    """A finished 32 px run of :func:`pair_files`."""
    config = resolve({**FAST, "reference": str(pair_files["reference"]),
                      "matching": str(pair_files["matching"]), "output": {"pictures": "none"}})
    folder, _ = run_experiment(config, tmp_path_factory.mktemp("export") / "run",
                               progress=False)
    return folder


def _itk_warp(matching_path, field_path) -> np.ndarray:
    """ITK's linear resampler through the exported field, on the field's grid."""
    field = sitk.Cast(sitk.ReadImage(str(field_path)), sitk.sitkVectorFloat64)
    transform = sitk.DisplacementFieldTransform(field)
    moving = sitk.ReadImage(str(matching_path), sitk.sitkFloat32)
    return sitk.GetArrayFromImage(sitk.Resample(moving, moving, transform, sitk.sitkLinear, 0.0))


@pytest.mark.parametrize("name", ["field.nii.gz", "field.mha"])
def test_itk_round_trip_reproduces_the_run(run_folder, pair_files, tmp_path, name):
    path = export_field(run_folder, tmp_path / name)
    image = sitk.ReadImage(str(path))
    assert image.GetSize() == (32, 32) and image.GetNumberOfComponentsPerPixel() == 2
    assert image.GetSpacing() == (1.0, 1.0) and image.GetOrigin() == (0.0, 0.0)
    assert image.GetDirection() == (1.0, 0.0, 0.0, 1.0)
    field = read_run_field(run_folder)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image), field)
    matching_path = pair_files["matching"]
    itk = _itk_warp(matching_path, path)
    # sign and axis order: ITK's resample is exactly cv2.remap at x + u(x)
    matching = cv2.imread(matching_path, cv2.IMREAD_GRAYSCALE).astype(np.float32)
    gx, gy = np.meshgrid(np.arange(32, dtype=np.float32), np.arange(32, dtype=np.float32))
    remapped = cv2.remap(matching, gx + field[..., 0], gy + field[..., 1], cv2.INTER_LINEAR)
    inner = (slice(3, -3), slice(3, -3))
    assert np.abs(itk - remapped)[inner].max() <= 1e-3
    # against warped.png, on the covered pixels 3 px from the border
    warped = cv2.imread(str(run_folder / "warped.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    covered = np.load(run_folder / "nodes.npz")["covered"][inner]
    assert covered.mean() > 0.9
    assert np.abs(itk - warped)[inner][covered].max() <= 2.0
    # the test can fail: the field with the opposite sign is far off
    flipped = tmp_path / f"flipped_{name}"
    sitk.WriteImage(sitk.GetImageFromArray(-field, isVector=True), str(flipped))
    wrong = _itk_warp(matching_path, flipped)
    assert np.abs(wrong - warped)[inner][covered].max() > 10 * 2.0


def test_flo_and_npy_round_trip(run_folder, tmp_path):
    field = read_run_field(run_folder)
    flo = export_field(run_folder, tmp_path / "field.flo")
    raw = flo.read_bytes()
    assert np.frombuffer(raw[:4], "<f4")[0] == FLO_MAGIC
    assert tuple(np.frombuffer(raw[4:12], "<i4")) == (32, 32)
    assert len(raw) == 12 + 32 * 32 * 2 * 4
    np.testing.assert_array_equal(read_flo(flo), field)
    # (u, v) interleaved row by row: the second value is v of pixel (0, 0)
    assert np.frombuffer(raw[12:20], "<f4")[1] == field[0, 0, 1]
    npy = export_field(run_folder, tmp_path / "field.npy")
    np.testing.assert_array_equal(np.load(npy), field)


def test_export_cli_refuses_existing_file_and_unknown_suffix(run_folder, tmp_path):
    runner = CliRunner()
    target = tmp_path / "mine.npy"
    target.write_bytes(b"not ours")
    result = runner.invoke(main, ["export", str(run_folder), str(target)])
    assert result.exit_code == 2 and "exists; use --force" in result.output
    assert target.read_bytes() == b"not ours"
    result = runner.invoke(main, ["export", str(run_folder), str(tmp_path / "f.png")])
    assert result.exit_code == 2 and "must end in .nii.gz" in result.output
    result = runner.invoke(main, ["export", str(tmp_path), str(tmp_path / "f.npy")])
    assert result.exit_code == 2 and "no nodes.npz" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.npy"]  # no partial left


def test_missing_simpleitk_names_the_extra(run_folder, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "SimpleITK", None)  # import fails
    result = CliRunner().invoke(main, ["export", str(run_folder), str(tmp_path / "f.nii")])
    assert result.exit_code == 2
    assert "needs SimpleITK: pip install 'jacreg[io]'" in result.output
    assert not list(tmp_path.iterdir())


def test_nifti_header_is_an_ants_displacement_field(run_folder, tmp_path):
    # ANTs reads a 2D warp as a 5-D NIfTI: x, y, z = 1, t = 1, 2 vector components,
    # intent NIFTI_INTENT_VECTOR (1007), float32
    header = export_field(run_folder, tmp_path / "field.nii").read_bytes()[:348]
    assert list(np.frombuffer(header[40:56], "<i2")) == [5, 32, 32, 1, 1, 2, 1, 1]
    assert np.frombuffer(header[68:70], "<i2")[0] == 1007
    assert np.frombuffer(header[70:72], "<i2")[0] == 16  # DT_FLOAT32
