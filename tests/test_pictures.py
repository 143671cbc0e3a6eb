"""Pictures of a run: bounded sizes, shared scales, the field pictures, guarded writing."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tracemalloc
import warnings

import numpy as np
import pytest
from PIL import Image

from jacreg.core.mesh import Rendering, identity_positions
from jacreg.core.nullset import decompose, sign_classes
from jacreg.errors import JacregNotice, JacregWarning
from jacreg.methods import as_config
from jacreg.report import curves, images, mesh
from jacreg.report import field as field_pictures
from jacreg.report import folder as folder_writer
from jacreg.report import pictures as picture_jobs
from jacreg.report.folder import write_pictures
from jacreg.report.montage import MAX_WIDTH, Axis, Cell, plot_montage, table_bands
from jacreg.result import CycleSummary, Registration
from jacreg.run import run_experiment
from jacreg.sizing import estimate_run, warn_if_slow

from .conftest import FAST, sample_paths

PICTURES_ALL = {
    "difference_before.png", "difference.png", "grid.png", "sad.png", "checkerboard.png",
    "field.png", "map_jacobian.png", "jacobian.png", "regions.png", "csp.png",
}
DATA_PNGS = {"warped.png", "reference.png", "matching.png"}


def synthetic_result(n: int, pictures: str = "all") -> Registration:
    """A plausible result of an ``n`` px run, made without registering (for picture tests)."""
    y, x = np.mgrid[0:n, 0:n] / n
    reference = 0.5 + 0.4 * np.sin(9 * x) * np.cos(7 * y)
    matching = 0.5 + 0.4 * np.sin(9 * x + 0.2) * np.cos(7 * y)
    original = identity_positions((n, n))
    shift = np.stack([1.5 * np.sin(3 * y), 0.8 * np.cos(2 * x)], axis=-1)
    final = original + shift
    det = (reference - 0.5) * (matching - 0.45)
    classes = sign_classes(det, 1e-3)
    decomposition = decompose(det, original, 1e-3)
    crossings = np.random.default_rng(0).uniform(0, n - 1, size=(5000, 2))
    history = [{"cycle": c, "blur": 4 - 2 * c, "iteration": i, "total_iteration": 6 * c + i,
                "sad": 10.0 / (1 + 6 * c + i), "md": 1e-44, "mad": 0.01, "cost": 5.0 - i,
                "mean_step": 0.1, "regions": 3, "crossings": 10, "downsample": 2 - c}
               for c in range(2) for i in range(7)]
    return Registration(
        config=as_config({"output.pictures": pictures}),
        reference=reference, matching=matching, reference_pre=reference, matching_pre=matching,
        original=original, final=final, cycle_positions=[final],
        cycles=[CycleSummary(4, 6, "patience", 0.1, 2), CycleSummary(2, 6, "patience", 0.1)],
        history=history,
        rendering=Rendering(warped=matching, field=(-shift).astype(np.float32),
                            covered=np.ones((n, n), dtype=bool)),
        det_initial=det, det_final=det, decomposition_first=decomposition,
        decomposition_last=decomposition, cycle_classes=[classes, classes],
        cycle_crossings=[crossings, crossings], metrics={"iterations": 12},
    )


def png_size(path) -> tuple[int, int]:
    with Image.open(path) as image:
        return image.size


# --- display sizes -------------------------------------------------------------------------


def test_display_scale_enlarges_small_and_bounds_large_images():
    assert images.display_scale((32, 32)) == 8.0  # 256 px shown
    assert images.display_scale((200, 100)) == 2.0
    assert images.display_scale((512, 512)) == 1.0
    assert images.display_scale((4096, 2048)) * 4096 == pytest.approx(images.DISPLAY_MAX)
    image = np.arange(16.0).reshape(4, 4)
    big = images.display_image(image, 3.0)
    assert big.shape == (12, 12) and np.array_equal(big[::3, ::3], image)  # nearest blocks
    small = images.display_image(np.kron(np.eye(2), np.ones((4, 4))), 0.25)
    assert np.allclose(small, np.eye(2))  # area means of the blocks


def test_mesh_lines_are_subsampled_but_keep_their_ends():
    positions = identity_positions((2000, 3000))
    rows, cols = mesh.mesh_lines(positions, stride=100, points=512)
    # every 100th line and the border (row 1999, column 2999)
    assert rows.shape[0] == 21 and cols.shape[0] == 31
    assert rows.shape[1] <= 520 and cols.shape[1] <= 520
    assert rows[0, -1, 0] == 2999 and cols[0, -1, 1] == 1999
    assert np.all(rows[-1, :, 1] == 1999) and np.all(cols[-1, :, 0] == 2999)


def _drawn_lines(positions, reference_shape):
    """The polylines plot_grid's mesh puts on an axes, and the picture's title."""
    fig = images.new_figure((5, 5))
    ax = fig.add_subplot()
    mesh.draw_mesh(ax, positions, mesh.grid_lines_every(reference_shape))
    return [segment for collection in ax.collections for segment in collection.get_segments()]


def test_a_large_mesh_picture_draws_at_most_49_lines_a_side_and_its_border():
    h, w = 1000, 700
    positions = identity_positions((h, w)) + 0.25  # off the integer grid: no accidental ties
    lines = _drawn_lines(positions, (h, w))
    horizontal = [s for s in lines if np.ptp(s[:, 1]) == 0]
    vertical = [s for s in lines if np.ptp(s[:, 0]) == 0]
    assert len(horizontal) + len(vertical) == len(lines)
    assert len(horizontal) <= 49 and len(vertical) <= 49
    assert len(horizontal) >= 40  # and not too few: about 48 over the longer side
    # the outer border: first and last row, first and last column, each from end to end
    ys = sorted(s[0, 1] for s in horizontal)
    xs = sorted(s[0, 0] for s in vertical)
    assert ys[0] == 0.25 and ys[-1] == h - 1 + 0.25
    assert xs[0] == 0.25 and xs[-1] == w - 1 + 0.25
    assert all(s[0, 0] == 0.25 and s[-1, 0] == w - 1 + 0.25 for s in horizontal)


def test_a_subsampled_grid_picture_says_so_in_its_title(tmp_path, monkeypatch):
    titles = []
    monkeypatch.setattr(mesh, "save_figure", lambda fig, path: titles.append(
        fig.axes[0].get_title()))
    mesh.plot_grid(tmp_path / "small.png", np.zeros((32, 32)), identity_positions((32, 32)))
    mesh.plot_grid(tmp_path / "large.png", np.zeros((300, 200)), identity_positions((300, 200)))
    assert "drawn" not in titles[0]
    assert "one mesh line in 7 drawn" in titles[1] and "200 x 300" in titles[1]


def test_node_raster_tiles_an_undeformed_enlarged_mesh():
    classes = np.array([[0, 1], [2, 0]])
    raster = mesh.node_raster(identity_positions((2, 2)), classes, (2, 2), 4.0, fill=-1)
    assert raster.shape == (8, 8) and (raster >= 0).all()
    assert raster[0, 0] == 0 and raster[0, 7] == 1 and raster[7, 0] == 2


# --- the difference pair -------------------------------------------------------------------


def test_shared_vmax_covers_both_differences():
    before = np.linspace(0, 0.8, 1000)
    after = np.linspace(0, 0.2, 1000)
    vmax = images.shared_vmax(before, after)
    assert vmax == pytest.approx(np.percentile(before, 99.5))
    assert images.shared_vmax(np.zeros(10), np.zeros(10)) == pytest.approx(1 / 255)


def test_difference_pictures_are_drawn_on_one_scale(tmp_path, monkeypatch):
    drawn = {}

    def record(path, difference, vmax, title, covered=None):
        drawn[path.name] = vmax

    monkeypatch.setattr(picture_jobs, "plot_difference", record)
    write_pictures(tmp_path, synthetic_result(48, "basic"))
    assert set(drawn) == {"difference_before.png", "difference.png"}
    assert drawn["difference_before.png"] == drawn["difference.png"] > 1 / 255


# --- the field pictures --------------------------------------------------------------------


def test_field_colour_of_a_translation_is_uniform():
    field = np.broadcast_to(np.array([1.0, 1.0], np.float32), (16, 16, 2))
    hsv, vmax = field_pictures.field_hsv(field)
    assert vmax == pytest.approx(np.sqrt(2))
    assert np.allclose(hsv[..., 0], 1 / 8)  # down-right in image coordinates: 45 degrees
    assert np.allclose(hsv[..., 2], 1.0)
    left, _ = field_pictures.field_hsv(np.broadcast_to(np.array([-1.0, 0.0]), (4, 4, 2)))
    assert np.allclose(left[..., 0], 0.5)


def test_map_jacobian_of_an_affine_map_is_its_determinant():
    y, x = np.mgrid[0:40, 0:30].astype(np.float64)
    a = np.array([[0.2, -0.3], [0.1, 0.4]])  # u = A (x, y)
    field = np.stack([a[0, 0] * x + a[0, 1] * y, a[1, 0] * x + a[1, 1] * y], axis=-1)
    det = field_pictures.map_jacobian(field, band=7)  # bands must give the whole array's numbers
    assert np.allclose(det, np.linalg.det(np.eye(2) + a), atol=1e-5)


def test_a_fold_is_marked_even_when_the_picture_is_averaged_down():
    n = 2048
    field = np.zeros((n, n, 2), np.float32)
    field[1000, 1000:1003, 0] = [0.0, -3.0, -6.0]  # x -> x - 3 per pixel: folds
    det = field_pictures.map_jacobian(field)
    assert (det <= 0).sum() >= 1
    folds = field_pictures.fold_display(det)
    assert folds.shape == (1024, 1024) and folds[500, 500:502].any() and folds.sum() <= 4


# --- curves and snapshots ------------------------------------------------------------------


def test_curve_values_drop_float_residue_and_labels_do_not_overlap():
    assert np.array_equal(curves._clean([1e-44, 0.5, -2e-40]), [0.0, 0.5, 0.0])
    starts = [0, 1, 2, 50]
    rows = curves.label_rows(starts, ["b=64"] * 4, (0, 100))
    assert rows[:3] == [0, 1, 2] and rows[3] == 0
    assert curves.label_rows([0, 0, 0, 0], ["b=1"] * 4, (0, 100))[3] is None


def test_snapshot_frames_have_cycle_titles_no_boundary_duplicate_and_the_end():
    pos = np.zeros((2, 2, 2))
    # cycle 0: 20 iterations, snapshots every 10 (its end is 20); cycle 1 starts at 20 again
    snaps = [(0, pos), (10, pos), (20, pos), (20, pos + 1), (30, pos)]
    frames = mesh.snapshot_frames(snaps, [(4, 20), (0, 15)], final=pos + 2)
    titles = [t for t, _ in frames]
    assert titles == ["cycle 0, blur 4, iteration 0", "cycle 0, blur 4, iteration 10",
                      "cycle 0, blur 4, iteration 20", "cycle 1, blur 0, iteration 10",
                      "cycle 1, blur 0, iteration 15 (end)"]
    assert np.array_equal(frames[-1][1], pos + 2)


# --- writing -------------------------------------------------------------------------------


def _fast_config(write_config, pictures: str | None = None):
    data = {**sample_paths("phantom_rot05"), **FAST}
    if pictures:
        data["output"] = {"pictures": pictures}
    return write_config(data)


@pytest.mark.slow
def test_a_failing_picture_is_skipped_and_the_numbers_are_written(write_config, tmp_path,
                                                                  monkeypatch):
    def no_memory(*args, **kwargs):
        raise MemoryError("picture too big")

    monkeypatch.setattr(picture_jobs, "plot_field", no_memory)
    with pytest.warns(JacregWarning, match="field.png skipped: MemoryError"):
        folder, _ = run_experiment(_fast_config(write_config), tmp_path / "out", progress=False)
    names = {p.name for p in folder.iterdir()}
    assert "field.png" not in names
    assert {"nodes.npz", "sad.csv", "config.yaml", "metrics.json", "map_jacobian.png"} <= names
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["pictures_skipped"] == ["field.png"]
    assert "field.png skipped" in (folder / "run.log").read_text()


def test_pictures_none_and_basic(write_config, tmp_path):
    folder, _ = run_experiment(_fast_config(write_config, "none"), tmp_path / "none",
                               progress=False)
    assert {p.name for p in folder.glob("*.png")} == {"warped.png"}
    assert json.loads((folder / "metrics.json").read_text())["pictures_skipped"] == []
    folder, _ = run_experiment(_fast_config(write_config, "basic"), tmp_path / "basic",
                               progress=False)
    page = {"outline.png", "epe.png"}  # the report page's own (output.report)
    assert ({p.name for p in folder.glob("*.png")}
            == DATA_PNGS | set(folder_writer.BASIC_PICTURES) | page)


@pytest.mark.slow
def test_all_pictures_of_a_small_run_are_enlarged(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no picture may be skipped
        assert write_pictures(tmp_path, synthetic_result(32)) == []
    assert PICTURES_ALL | DATA_PNGS <= {p.name for p in tmp_path.glob("*.png")}
    assert png_size(tmp_path / "warped.png") == (32, 32)  # data stays raw size
    assert png_size(tmp_path / "checkerboard.png") == (256, 256)  # a picture is enlarged


@pytest.mark.slow
def test_picture_stage_of_a_2048_px_run_stays_within_a_memory_bound(tmp_path):
    result = synthetic_result(2048)
    tracemalloc.start()
    try:
        skipped = write_pictures(tmp_path, result)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert skipped == []
    # the registration itself needs about 270 bytes per node (benchmarks/results.md)
    assert peak / 2048**2 < 60, f"{peak / 2048**2:.0f} bytes per pixel"
    assert max(png_size(tmp_path / "difference.png")) < 1600
    assert png_size(tmp_path / "warped.png") == (2048, 2048)


# --- montage and sizing --------------------------------------------------------------------


def test_montage_of_a_100_point_grid_wraps_into_bounded_bands(tmp_path):
    columns = Axis(("step",), tuple((f"{v / 100:.2f}",) for v in range(100)))
    rows = Axis((), ())
    bands = table_bands(rows, columns, side=0, title=True)
    assert len(bands) > 1
    assert max(b.width for b in bands) <= MAX_WIDTH
    assert sum(len(b.columns) for b in bands) == 100
    path = tmp_path / "m.png"
    plot_montage(path, rows, columns, {(0, i): Cell("failed") for i in range(100)}, title="t")
    width, height = png_size(path)
    assert width <= MAX_WIDTH * 100 + 1 and height < width * 2


def test_estimate_grows_with_the_pixels_and_warns_once_for_a_large_pair():
    config = as_config({})
    small, large = estimate_run((256, 256), config), estimate_run((1024, 1024), config)
    # 16x the pixels, but above 256 px most cycles run on meshes scaled with the image
    assert small.node_iterations < large.node_iterations < 16 * small.node_iterations
    assert small.seconds < large.seconds <= large.seconds_at_most
    assert warn_if_slow((64, 64), config) is None
    with pytest.warns(JacregNotice, match="will take about") as caught:
        assert warn_if_slow((4096, 4096), config).seconds > 60
    assert len(caught) == 1


@pytest.mark.slow  # a fresh process or a sweep: kept out of make test-fast
def test_importing_jacreg_leaves_the_pyplot_backend_alone():
    code = ("import sys, jacreg, jacreg.run, jacreg.report.montage, jacreg.report.csp, "
            "jacreg.sweep; print('matplotlib.pyplot' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_mesh_frames_reuse_one_figure_without_leftovers():
    # the frames share one figure: the second frame must show only its own mesh and title
    reference = np.linspace(0, 1, 32 * 32).reshape(32, 32)
    yy, xx = np.mgrid[0:32, 0:32].astype(float)
    still = np.stack([xx, yy], axis=-1)
    moved = still + np.array([3.0, -2.0])
    both = mesh.mesh_frames(reference, [("a", still), ("b", moved)])
    alone = mesh.mesh_frames(reference, [("b", moved)])
    np.testing.assert_array_equal(both[1], alone[0])
    assert np.abs(both[0].astype(int) - both[1].astype(int)).sum() > 0


def test_the_scatterplot_is_drawn_from_the_pair_averaged_down_to_128_px(tmp_path, monkeypatch):
    import jacreg.report.csp as csp
    from jacreg.report.pictures import _plot_csp

    drawn = {}
    monkeypatch.setattr(csp, "plot_csp", lambda path, ref, mat: drawn.update(ref=ref, mat=mat))
    noise = np.random.default_rng(0).random((300, 300)).astype(np.float32)
    result = dataclasses.replace(synthetic_result(300), reference_pre=noise)
    _plot_csp(tmp_path / "csp.png", result)
    assert drawn["ref"].shape == drawn["mat"].shape == (128, 128)
    # averaged, not subsampled: about 5.5 pixels per value, so the noise's spread falls by
    # about 2.3x (picking pixels would keep it), and its mean is kept
    assert drawn["ref"].std() < 0.6 * noise.std()
    assert abs(drawn["ref"].mean() - noise.mean()) < 1e-2
    _plot_csp(tmp_path / "csp.png", synthetic_result(64))
    assert drawn["ref"].shape == (64, 64)  # a small pair as it is
