"""The writers' fast paths keep their files: nodes.npz members, the segment artist, PNG level."""

from __future__ import annotations

import zipfile

import numpy as np
from matplotlib.collections import LineCollection

from jacreg.report import images
from jacreg.report.csp import segments_artist
from jacreg.report.folder import _compresses, _savez_fast


def test_nodes_npz_stores_what_does_not_compress_and_loads_the_same(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {
        "positions": rng.normal(size=(256, 256, 2)).astype(np.float32),  # noise: incompressible
        "labels": np.repeat(np.arange(4, dtype=np.int32), 4096).reshape(128, 128),
        "tiny": np.array([3, 5], dtype=np.int32),
    }
    path = tmp_path / "nodes.npz"
    _savez_fast(path, **arrays)
    with zipfile.ZipFile(path) as npz:
        kinds = {info.filename: info.compress_type for info in npz.infolist()}
        labels_size = npz.getinfo("labels.npy")
        assert labels_size.compress_size < labels_size.file_size / 10
    assert kinds == {"positions.npy": zipfile.ZIP_STORED, "labels.npy": zipfile.ZIP_DEFLATED,
                     "tiny.npy": zipfile.ZIP_DEFLATED}
    with np.load(path) as loaded:
        assert sorted(loaded.files) == sorted(arrays)
        for name, array in arrays.items():
            assert loaded[name].dtype == array.dtype
            np.testing.assert_array_equal(loaded[name], array)


def test_compresses_judges_by_the_sample():
    assert _compresses(np.zeros(1 << 18, dtype=np.float32))
    noise = np.random.default_rng(1).integers(0, 256, size=1 << 18, dtype=np.uint8)
    assert not _compresses(noise)


def _drawn(artist_for) -> np.ndarray:
    fig = images.new_figure((2, 2), dpi=50)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 10)
    ax.axis("off")
    artist_for(ax)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(float)


def test_segments_artist_draws_what_a_line_collection_draws():
    rng = np.random.default_rng(2)
    starts = rng.uniform(1, 9, size=(40, 2))
    segments = np.stack([starts, starts + rng.normal(scale=0.8, size=(40, 2))], axis=1)
    artist = segments_artist(segments, "#00d000", 0.8)
    assert len(artist.get_path().vertices) == 80
    ours = _drawn(lambda ax: ax.add_artist(artist))
    theirs = _drawn(lambda ax: ax.add_collection(
        LineCollection(segments, colors="#00d000", linewidths=0.8)))
    inked = (theirs < 250).any(axis=2)
    assert inked.sum() > 200  # the lines are there
    assert ((ours < 250).any(axis=2) == inked).mean() > 0.97
    assert np.abs(ours - theirs).mean() < 2.0


def test_pictures_are_written_at_the_fast_png_level(tmp_path):
    fig = images.new_figure((2, 2))
    fig.add_subplot().imshow(np.random.default_rng(3).uniform(size=(32, 32)))
    images.save_figure(fig, tmp_path / "a.png")
    with open(tmp_path / "a.png", "rb") as handle:
        data = handle.read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    # zlib's header byte of the first IDAT chunk names the level class: 0x01 = fastest
    idat = data.index(b"IDAT")
    assert data[idat + 4] == 0x78 and data[idat + 5] == 0x01


def _line_figure(spill: bool):
    fig = images.new_figure((2.4, 2))
    ax = fig.add_subplot()
    ax.plot(np.sin(np.linspace(0, 6, 50)))
    ax.set_title("a title")
    if spill:  # a label beyond the canvas's right edge
        ax.text(1.4, 0.5, "outside", transform=ax.transAxes)
    return fig


def _read(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_COLOR).astype(float)


def test_save_figure_crops_what_savefig_tight_writes(tmp_path):
    import cv2

    images.save_figure(_line_figure(False), tmp_path / "ours.png")
    _line_figure(False).savefig(tmp_path / "tight.png", dpi=images.DPI, bbox_inches="tight",
                                pad_inches=images.PAD_INCHES)
    ours, tight = _read(tmp_path / "ours.png"), _read(tmp_path / "tight.png")
    assert ours.shape == tight.shape
    # the same picture, up to a sub-pixel shift: equal once blurred by a pixel
    blurred = [cv2.GaussianBlur(im, (0, 0), 1.0) for im in (ours, tight)]
    assert np.abs(blurred[0] - blurred[1]).mean() < 2.0
    assert (ours < 128).any(axis=2).sum() > 500  # the line, the ticks and the title are there


def test_save_figure_of_content_beyond_the_canvas_is_savefigs(tmp_path):
    images.save_figure(_line_figure(True), tmp_path / "ours.png")
    _line_figure(True).savefig(tmp_path / "tight.png", dpi=images.DPI, bbox_inches="tight",
                               pad_inches=images.PAD_INCHES)
    ours, tight = _read(tmp_path / "ours.png"), _read(tmp_path / "tight.png")
    assert ours.shape == tight.shape and ours.shape[1] > 2.4 * images.DPI  # wider than the canvas
    np.testing.assert_array_equal(ours, tight)
