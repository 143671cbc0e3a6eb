"""Reading and validating images."""

import cv2
import numpy as np
import pytest

from jacreg.errors import ImageError, JacregNotice
from jacreg.io import check_pair, read_image
from jacreg.outputs import staged_folder


def test_8_and_16_bit_and_float_scale_to_unit(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.array([[0, 255], [128, 64]], np.uint8).repeat(4, 0)
                .repeat(4, 1))
    cv2.imwrite(str(tmp_path / "b.png"), np.array([[0, 65535], [1000, 7]], np.uint16).repeat(4, 0)
                .repeat(4, 1))
    cv2.imwrite(str(tmp_path / "c.tiff"), np.array([[0.0, 0.5], [0.25, 1.0]], np.float32)
                .repeat(4, 0).repeat(4, 1))
    assert read_image(tmp_path / "a.png").max() == 1.0
    assert read_image(tmp_path / "b.png").max() == 1.0
    assert read_image(tmp_path / "c.tiff")[0, 4] == 0.5


def test_colour_is_converted_with_a_notice(tmp_path):
    rgb = np.zeros((8, 8, 3), np.uint8)
    rgb[:, 4:, 2] = 200
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    with pytest.warns(JacregNotice, match="converted to gray"):  # the library prints nothing
        gray = read_image(tmp_path / "rgb.png")
    assert gray.shape == (8, 8)


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.full((8, 8), 0.5), "constant"),
        (np.zeros((3, 8)) + np.arange(8), "at least 4x4"),
        (np.where(np.eye(8) > 0, np.nan, 0.5), "NaN or infinite"),
    ],
)
def test_bad_arrays_are_refused(array, message):
    with pytest.raises(ImageError, match=message):
        check_pair(array, array)


def test_mismatched_sizes_are_refused():
    with pytest.raises(ImageError, match="differ in size"):
        rng = np.random.default_rng(0)
        check_pair(rng.random((8, 8)), rng.random((8, 9)))


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ImageError, match="not found"):
        read_image(tmp_path / "nope.png")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ImageError, match="cannot be read"):
        read_image(tmp_path / "junk.png")


def test_staged_folder_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(RuntimeError), staged_folder(target) as staging:
        (staging / "metrics.json").write_text("{}")
        raise RuntimeError("boom")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []
