"""Fields of a batch: composing a ``previous`` chain, the ``registered.tif`` stack."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import ImageError
from ..io import read_raw_image
from .spec import Batch, _frame_paths


def compose(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The field of two maps in a row: ``first(x) + second(x + first(x))`` (bilinear).

    Parameters
    ----------
    first : ndarray, shape (H, W, 2)
        (dx, dy) of the reference to frame k-1: ``reference(x) = frame_{k-1}(x + first(x))``.
    second : ndarray, shape (H, W, 2)
        Frame k-1 to frame k: ``frame_{k-1}(x) = frame_k(x + second(x))``.

    Returns
    -------
    ndarray, shape (H, W, 2), float32
        ``reference(x) = frame_k(x + result(x))``; ``second`` is read at the border's value
        where ``x + first(x)`` leaves the image.
    """
    h, w = first.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    first = first.astype(np.float32)
    sampled = cv2.remap(second.astype(np.float32), gx + first[..., 0], gy + first[..., 1],
                        interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return first + sampled


def warp_frame(image: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """``image(x + displacement(x))`` as float32 (bilinear; the border's value outside)."""
    h, w = displacement.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(image.astype(np.float32), gx + displacement[..., 0].astype(np.float32),
                     gy + displacement[..., 1].astype(np.float32),
                     interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _run_field(run_folder: Path) -> np.ndarray:
    from ..apply import read_run_map

    return read_run_map(run_folder).field.astype(np.float32)


def batch_fields(batch: Batch, folder: Path, ids: Sequence[str],
                 outcomes: dict[str, dict[str, Any]]) -> dict[str, np.ndarray | str]:
    """The field carrying each frame to the reference, or why a frame has none.

    ``fixed``: each frame's own field. ``previous``: the fields of the chain composed with
    :func:`compose`; a frame after a failed one has none.
    """
    fields: dict[str, np.ndarray | str] = {}
    total = None
    for index, run_id in enumerate(ids):
        if outcomes[run_id]["status"] != "finished":
            fields[run_id] = "its registration failed"
            total = f"frame {index} of the chain failed" if batch.reference == "previous" \
                else total
            continue
        if isinstance(total, str):
            fields[run_id] = f"not composed: {total}"
            continue
        own = _run_field(folder / run_id)
        total = own if batch.reference == "fixed" or total is None else compose(total, own)
        fields[run_id] = total
    return fields


def _write_tiff(path: Path, pages: np.ndarray) -> None:
    """Write a (frames, H, W) float32 stack atomically (tifffile when installed, else OpenCV)."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp.tif")
    try:
        try:
            import tifffile
        except ImportError:
            if not cv2.imwritemulti(str(temporary), list(pages)):
                raise ImageError(f"cannot write {path}") from None
        else:
            tifffile.imwrite(temporary, pages, photometric="minisblack")
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_registered(batch: Batch, folder: Path, ids: Sequence[str],
                     fields: dict[str, np.ndarray | str]) -> dict[str, tuple[float, float]]:
    """``registered.tif`` and ``fields.npy``; return each frame's mean field (dx, dy)."""
    frames = _frame_paths(batch, folder)
    shape = next((f.shape for f in fields.values() if isinstance(f, np.ndarray)), None)
    if shape is None:
        return {}
    pages = np.full((len(ids), *shape[:2]), np.nan, np.float32)
    stack = np.full((len(ids), *shape), np.nan, np.float32)
    means = {}
    for index, run_id in enumerate(ids):
        displacement = fields[run_id]
        if not isinstance(displacement, np.ndarray):
            continue
        image = read_raw_image(frames[index], "matching", notify=False)
        pages[index] = warp_frame(image, displacement)
        stack[index] = displacement
        means[run_id] = tuple(float(v) for v in displacement.reshape(-1, 2).mean(axis=0))
    _write_tiff(folder / "registered.tif", pages)
    temporary = folder / f".fields.npy.{os.getpid()}.tmp"
    with temporary.open("wb") as handle:
        np.save(handle, stack)
    os.replace(temporary, folder / "fields.npy")
    return means

