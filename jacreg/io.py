"""Reading images and writing single output files (folders: :mod:`jacreg.outputs`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .errors import ImageError

MIN_SIDE = 4


def to_unit_float(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Scale an image array to float64 on [0, 1] (METHOD "Terms").

    8-bit images are divided by 255, 16-bit by 65535; float images are kept as
    they are. NaN or infinite pixels are refused.
    """
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image.astype(np.float64) / 255.0
    if image.dtype == np.uint16:
        return image.astype(np.float64) / 65535.0
    if np.issubdtype(image.dtype, np.integer) or image.dtype == bool:
        return image.astype(np.float64)
    if not np.issubdtype(image.dtype, np.floating):
        raise ImageError(f"{name}: unsupported pixel type {image.dtype}")
    out = image.astype(np.float64)
    if not np.all(np.isfinite(out)):
        bad = int(np.count_nonzero(~np.isfinite(out)))
        raise ImageError(f"{name}: {bad} NaN or infinite pixel(s); clean the image first")
    return out


def check_gray(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Validate one image array for registration and return it as float on [0, 1].

    Raises
    ------
    ImageError
        If the image is not 2D, smaller than 4x4, holds NaN/inf pixels, or is constant.
    """
    image = np.asarray(image)
    if image.ndim != 2:
        raise ImageError(f"{name}: expected a 2D grayscale array, got shape {image.shape}")
    if min(image.shape) < MIN_SIDE:
        raise ImageError(f"{name}: image is {image.shape[1]}x{image.shape[0]}, at least 4x4 needed")
    out = to_unit_float(image, name)
    if np.ptp(out) == 0:
        raise ImageError(f"{name}: image is constant (value {out.flat[0]:g}); nothing to register")
    return out


def check_pair(reference: np.ndarray, matching: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a reference/matching pair: both gray, same shape, informative."""
    ref = check_gray(reference, "reference")
    mat = check_gray(matching, "matching")
    if ref.shape != mat.shape:
        raise ImageError(
            f"images differ in size: reference is {ref.shape[1]}x{ref.shape[0]}, "
            f"matching is {mat.shape[1]}x{mat.shape[0]}; resample one to the other's size"
        )
    return ref, mat


def read_image(path: str | Path, name: str = "image", notify: bool = True) -> np.ndarray:
    """Read a PNG, TIFF (8/16-bit or float) or JPEG as float on [0, 1].

    Colour images are converted to gray (ITU-R BT.601 weights, as OpenCV does)
    with a notice on stderr; an alpha channel is dropped.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{name} image not found: {path}")
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise ImageError(f"{name} image cannot be read (not an image OpenCV can decode): {path}")
    if data.ndim == 3:
        channels = data.shape[2]
        if channels == 1:
            data = data[..., 0]
        else:
            if notify:
                print(f"jacreg: note: {name} image {path.name} has {channels} channels; "
                      "converted to gray", file=sys.stderr)
            code = cv2.COLOR_BGRA2GRAY if channels == 4 else cv2.COLOR_BGR2GRAY
            data = cv2.cvtColor(data, code)
    return check_gray(data, f"{name} image {path.name}")


def read_field(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """Read a ground-truth displacement field ``(H, W, 2)`` from ``.npy``."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"ground-truth field not found: {path}")
    try:
        field = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ImageError(f"ground-truth field cannot be read: {path}: {exc}") from None
    if field.shape != (*shape, 2):
        raise ImageError(f"ground-truth field {path.name} has shape {field.shape}, "
                         f"expected {(*shape, 2)}")
    if not np.all(np.isfinite(field)):
        raise ImageError(f"ground-truth field {path.name} holds NaN or infinite values")
    return field.astype(np.float64)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Clip a [0, 1] float image and convert it to 8-bit for PNG files."""
    return np.clip(np.rint(np.asarray(image) * 255.0), 0, 255).astype(np.uint8)


def write_png(path: Path, image: np.ndarray) -> None:
    """Write a gray [0, 1] float image (or an 8-bit/BGR array) as PNG."""
    data = image if image.dtype == np.uint8 else to_uint8(image)
    if not cv2.imwrite(str(path), data):
        raise OSError(f"cannot write {path}")


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write JSON with sorted-free, indented layout."""
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
