"""Reading images and writing single output files (folders: :mod:`jacreg.outputs`)."""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .errors import ImageError, JacregNotice

MIN_SIDE = 4


#: How :func:`unit_scale` put an image on [0, 1]: by its pixel type, or by its data's range.
BY_TYPE, BY_RANGE = "type", "range"


def _notice(message: str) -> None:
    """A note about how an input was read; the CLI shows it as ``jacreg: note: ...``."""
    warnings.warn(message, JacregNotice, stacklevel=3)


def unit_scale(image: np.ndarray, name: str = "image",
               notify: bool = True) -> tuple[np.ndarray, str]:
    """Scale an image array to float64 on [0, 1] and say how (README, "Intensity scales").

    uint8 is divided by 255, uint16 by 65535, bool is 0/1, float already on
    [0, 1] is kept: scaled by the type (:data:`BY_TYPE`). Other integer types
    and float data outside [0, 1] are mapped from their min..max to 0..1, with a
    notice (:data:`BY_RANGE`). NaN or infinite pixels are refused.

    Returns
    -------
    (ndarray, str)
        The float64 image and :data:`BY_TYPE` or :data:`BY_RANGE`.
    """
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image.astype(np.float64) / 255.0, BY_TYPE
    if image.dtype == np.uint16:
        return image.astype(np.float64) / 65535.0, BY_TYPE
    if image.dtype == bool:
        return image.astype(np.float64), BY_TYPE
    if not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
        raise ImageError(f"{name}: unsupported pixel type {image.dtype}; "
                         "expected a gray integer or float image")
    out = image.astype(np.float64)
    if not np.all(np.isfinite(out)):
        bad = int(np.count_nonzero(~np.isfinite(out)))
        raise ImageError(f"{name}: {bad} NaN or infinite pixel(s); clean the image first")
    low, high = (float(out.min()), float(out.max())) if out.size else (0.0, 0.0)
    if np.issubdtype(image.dtype, np.floating) and 0.0 <= low and high <= 1.0:
        return out, BY_TYPE
    if high > low:  # a constant image is left as it is, for check_gray to refuse
        out -= low
        out /= high - low
    if notify:
        _notice(f"{name}: {image.dtype} pixels scaled by their range {low:g}..{high:g} to 0..1")
    return out, BY_RANGE


def to_unit_float(image: np.ndarray, name: str = "image", notify: bool = True) -> np.ndarray:
    """Scale an image array to float64 on [0, 1] (see :func:`unit_scale`)."""
    return unit_scale(image, name, notify)[0]


def _check_shape(image: np.ndarray, name: str) -> None:
    if image.ndim != 2:
        raise ImageError(f"{name}: expected a 2D grayscale array, got shape {image.shape}")
    if min(image.shape) < MIN_SIDE:
        raise ImageError(f"{name}: image is {image.shape[1]}x{image.shape[0]}, at least 4x4 needed")


def _check_informative(image: np.ndarray, name: str) -> None:
    if np.ptp(image) == 0:
        raise ImageError(f"{name}: image is constant (value {image.flat[0]:g}); "
                         "nothing to register")


def check_gray(image: np.ndarray, name: str = "image", notify: bool = True) -> np.ndarray:
    """Validate one image array for registration and return it as float on [0, 1].

    Raises
    ------
    ImageError
        If the image is not 2D, smaller than 4x4, holds NaN/inf pixels, or is constant.
    """
    image = np.asarray(image)
    _check_shape(image, name)
    out = to_unit_float(image, name, notify)
    _check_informative(out, name)
    return out


def check_pair(reference: np.ndarray, matching: np.ndarray, names: tuple[str, str] = (
        "reference", "matching"), notify: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Validate a reference/matching pair: both gray, same shape, informative, on [0, 1].

    When one image is scaled by its pixel type and the other by its data's
    range (:func:`unit_scale`), a notice names both: their intensities may
    then not correspond.
    """
    scaled = []
    for image, name in zip((reference, matching), names, strict=True):
        image = np.asarray(image)
        _check_shape(image, name)
        scaled.append((*unit_scale(image, name, notify), image.dtype))
    (ref, ref_how, ref_type), (mat, mat_how, mat_type) = scaled
    for image, name in zip((ref, mat), names, strict=True):
        _check_informative(image, name)
    if ref.shape != mat.shape:
        raise ImageError(
            f"images differ in size: {names[0]} is {ref.shape[1]}x{ref.shape[0]}, "
            f"{names[1]} is {mat.shape[1]}x{mat.shape[0]}; resample one to the other's size"
        )
    if notify and ref_how != mat_how:
        how = {BY_TYPE: "by its pixel type", BY_RANGE: "by its data's range"}
        _notice(f"{names[0]} ({ref_type}) was scaled {how[ref_how]}, {names[1]} ({mat_type}) "
                f"{how[mat_how]}: their intensities may not correspond; save both alike")
    return ref, mat


def _image_file(path: Path, name: str) -> None:
    """Refuse a path that is not an existing regular file, saying what it is instead."""
    if path.is_dir():
        raise ImageError(f"{name} image {path} is a directory, not an image file")
    if not path.is_file():
        raise ImageError(f"{name} image not found: {path}")


def check_input_files(reference: str | None, matching: str | None,
                      ground_truth: str | None = None, reference_mask: str | None = None,
                      matching_mask: str | None = None) -> None:
    """Refuse image (ground-truth, mask) paths that do not name existing files (None: not set)."""
    for path, name in ((reference, "reference"), (matching, "matching"),
                       (reference_mask, "reference mask"), (matching_mask, "matching mask")):
        if path is not None:
            _image_file(Path(path), name)
    if ground_truth is not None and not Path(ground_truth).is_file():
        raise ImageError(f"ground-truth field not found: {ground_truth}")


@contextlib.contextmanager
def _native_stderr(lines: list[str]) -> Iterator[None]:
    """Collect what native code (libpng, libtiff) writes to file descriptor 2 into ``lines``.

    Such decoders print their own messages; jacreg turns them into its one line.
    """
    try:
        saved = os.dup(2)
    except OSError:  # no usable stderr: nothing to collect
        yield
        return
    with tempfile.TemporaryFile() as sink:
        sys.stderr.flush()
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode("utf-8", errors="replace")
            lines.extend(line.strip() for line in text.splitlines() if line.strip())


#: PNG colour types (byte 25 of the file, in the IHDR chunk).
_PNG_COLOUR = {0: "gray", 2: "colour", 3: "palette", 4: "gray+alpha", 6: "colour+alpha"}


def _stored_layout(path: Path) -> str | None:
    """How a PNG or GIF file stores its pixels (see :data:`_PNG_COLOUR`), else None."""
    try:
        with path.open("rb") as handle:
            head = handle.read(26)
    except OSError:
        return None
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) == 26:
        return _PNG_COLOUR.get(head[25])
    if head[:6] in (b"GIF87a", b"GIF89a"):
        return "palette"
    return None


def _frame_count(path: Path) -> int:
    try:
        return int(cv2.imcount(str(path)))
    except (cv2.error, AttributeError):  # not a format OpenCV counts pages of
        return 1


def _to_gray(data: np.ndarray, path: Path, name: str, notify: bool) -> np.ndarray:
    """One gray plane of a decoded image, with a notice saying how it was made."""
    channels = data.shape[2]
    if channels == 1:
        return data[..., 0]
    layout = _stored_layout(path)
    if layout == "gray+alpha":  # OpenCV decodes it as BGRA with B = G = R
        what = "gray with an alpha channel; the alpha channel is dropped"
    elif layout == "palette":
        what = "a palette (indexed-colour) image; its colours are converted to gray"
    elif channels == 4:
        what = "4 channels (colour and alpha); converted to gray, the alpha channel dropped"
    else:
        what = f"{channels} channels; converted to gray"
    if notify:
        _notice(f"{name} image {path.name} is {what}" if layout in ("gray+alpha", "palette")
                else f"{name} image {path.name} has {what}")
    code = cv2.COLOR_BGRA2GRAY if channels == 4 else cv2.COLOR_BGR2GRAY
    return cv2.cvtColor(data, code)


def read_raw_image(path: str | Path, name: str = "image", notify: bool = True) -> np.ndarray:
    """Decode an image file to one gray plane of its own pixel type (not yet scaled).

    Colour images are converted to gray (ITU-R BT.601 weights, as OpenCV does),
    an alpha channel is dropped, and of a multi-page TIFF or an animated GIF the
    first frame is used, each with a notice.
    """
    path = Path(path)
    _image_file(path, name)
    messages: list[str] = []
    with _native_stderr(messages):
        data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        why = f" ({messages[-1]})" if messages else ""
        raise ImageError(f"{name} image cannot be read (not an image OpenCV can decode{why}): "
                         f"{path}")
    frames = _frame_count(path)
    if frames > 1 and notify:
        _notice(f"{name} image {path.name} has {frames} frames (pages); the first is used")
    if data.ndim == 3:
        data = _to_gray(data, path, name, notify)
    return data


def read_image(path: str | Path, name: str = "image", notify: bool = True) -> np.ndarray:
    """Read a PNG, TIFF (8/16-bit, other integers or float), JPEG or GIF as float on [0, 1].

    See :func:`read_raw_image` for the conversion to gray and :func:`unit_scale`
    for the intensity scale; notices go through :mod:`warnings` (``notify``).
    """
    path = Path(path)
    return check_gray(read_raw_image(path, name, notify), f"{name} image {path.name}", notify)


def read_pair(reference: str | Path, matching: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read the reference and matching image files as one checked pair (:func:`check_pair`)."""
    paths = Path(reference), Path(matching)
    raw = [read_raw_image(path, name) for path, name in zip(paths, ("reference", "matching"),
                                                              strict=True)]
    return check_pair(*raw, names=(f"reference image {paths[0].name}",
                                   f"matching image {paths[1].name}"))


def check_mask(mask: Any, shape: tuple[int, int], name: str = "mask",
               image: str = "its image") -> np.ndarray:
    """Validate a mask array of an image of ``shape``: nonzero = inside; return it as bool.

    Raises
    ------
    ImageError
        If it is not a 2D numeric array of the image's size, holds NaN or infinite
        values, or has no inside pixel.
    """
    mask = np.asarray(mask)
    if not (np.issubdtype(mask.dtype, np.number) or mask.dtype == np.bool_):
        raise ImageError(f"{name} holds {mask.dtype} values; expected a gray image or array")
    if mask.shape != tuple(shape):
        size = (f"{mask.shape[1]}x{mask.shape[0]}" if mask.ndim == 2
                else f"of shape {mask.shape}")
        raise ImageError(f"{name} is {size}, {image} is {shape[1]}x{shape[0]}; "
                         "a mask must have its image's size")
    if np.issubdtype(mask.dtype, np.floating) and not np.all(np.isfinite(mask)):
        raise ImageError(f"{name} holds NaN or infinite values")
    inside = mask != 0
    if not inside.any():
        raise ImageError(f"{name} is empty (no nonzero pixel): nothing inside to register")
    return inside


def read_mask(path: str | Path, shape: tuple[int, int], name: str = "reference mask",
              image: str = "the reference image") -> np.ndarray:
    """Read a mask image (nonzero = inside) as bool and check it against ``shape``."""
    path = Path(path)
    raw = read_raw_image(path, name)
    return check_mask(raw, shape, f"{name} {path.name}", image)


def check_field(field: Any, shape: tuple[int, int], name: str = "ground truth") -> np.ndarray:
    """Validate a displacement field ``(H, W, 2)`` of real numbers and return it as float64."""
    if not isinstance(field, np.ndarray):
        raise ImageError(f"{name} must be a numpy array (H, W, 2), got {type(field).__name__}")
    if field.dtype.fields is not None or not (np.issubdtype(field.dtype, np.integer)
                                              or np.issubdtype(field.dtype, np.floating)):
        raise ImageError(f"{name} holds {field.dtype} values; expected floats (dx, dy) in px")
    if field.shape != (*shape, 2):
        raise ImageError(f"{name} has shape {field.shape}, expected {(*shape, 2)} "
                         "(the images' height and width, then dx and dy)")
    if not np.all(np.isfinite(field)):
        raise ImageError(f"{name} holds NaN or infinite values")
    return field.astype(np.float64)


def read_field(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """Read a ground-truth displacement field ``(H, W, 2)`` from a ``.npy`` file."""
    path = Path(path)
    if path.is_dir():
        raise ImageError(f"ground-truth field {path} is a directory, not a .npy file")
    if not path.is_file():
        raise ImageError(f"ground-truth field not found: {path}")
    try:
        field = np.load(path, allow_pickle=False)
    except ValueError:  # numpy's own text suggests allow_pickle, which would run code
        raise ImageError(f"ground-truth field {path.name} is not a numeric .npy array (it holds "
                         "Python objects or is no numpy file); write the field with "
                         "numpy.save(path, field) of a float array (H, W, 2)") from None
    except (OSError, EOFError) as exc:
        raise ImageError(f"ground-truth field cannot be read: {path}: {exc}") from None
    if isinstance(field, np.lib.npyio.NpzFile):
        names = ", ".join(field.files) or "none"
        field.close()
        raise ImageError(f"ground-truth field {path.name} is a .npz archive (arrays: {names}); "
                         "save the one field with numpy.save as a .npy file")
    return check_field(field, shape, f"ground-truth field {path.name}")


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Clip a [0, 1] float image and convert it to 8-bit for PNG files."""
    return np.clip(np.rint(np.asarray(image) * 255.0), 0, 255).astype(np.uint8)


def write_png(path: Path, image: np.ndarray) -> None:
    """Write a gray [0, 1] float image (or an 8-bit/BGR array) as PNG."""
    data = image if image.dtype == np.uint8 else to_uint8(image)
    if not cv2.imwrite(str(path), data):
        raise OSError(f"cannot write {path}")


def finite_json(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, inf) replaced by None, recursively.

    Python's ``json`` would write them as ``NaN`` / ``Infinity``, which strict
    JSON readers refuse; numpy scalars become plain Python numbers.
    """
    if isinstance(value, dict):
        return {key: finite_json(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write strict JSON (non-finite numbers as null), indented, keys in their given order."""
    text = json.dumps(finite_json(data), indent=2, allow_nan=False)
    path.write_text(text + "\n", encoding="utf-8")

