"""Image gradients, bilinear sampling and the row bands of the hot path.

Gradients are central differences (``numpy.gradient``) in per-pixel units, or
forward differences with ``optimize.gradient: forward`` (the thesis preset).
Interpolation is ``cv2.remap`` (bilinear, border replicated) of four-channel
stacks: for 1, 3 and 4 channels OpenCV interpolates float maps in floating point
(for 2 or 6 channels it would round the sub-pixel weights to 1/32 px).
2-vectors are complex numbers ``x + iy`` (:func:`as_complex`), so that a vector
operation is one pass over contiguous memory.
"""

from __future__ import annotations

import cv2
import numpy as np


def image_gradient(image: np.ndarray, scheme: str = "central") -> tuple[np.ndarray, np.ndarray]:
    """Gradient ``(I_x, I_y)`` in intensity per pixel.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Gray image.
    scheme : {'central', 'forward'}
        ``'central'``: central differences, one-sided at the border (``numpy.gradient``).
        ``'forward'``: ``I(x + 1) - I(x)``, zero on the last column (``I_x``) and the
        last row (``I_y``), where the forward neighbour is missing; the thesis's
        gradients, which reach ``255 sqrt(2)`` on 8-bit images (METHOD section 2).

    Returns
    -------
    grad_x, grad_y : ndarray, shape (H, W), float64
    """
    image = np.asarray(image, dtype=np.float64)
    if scheme == "forward":
        grad_x, grad_y = np.zeros_like(image), np.zeros_like(image)
        np.subtract(image[:, 1:], image[:, :-1], out=grad_x[:, :-1])
        np.subtract(image[1:], image[:-1], out=grad_y[:-1])
        return grad_x, grad_y
    grad_y, grad_x = np.gradient(image)
    return grad_x, grad_y


def edge_normalize(
    grad_x: np.ndarray, grad_y: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    """Edge-normalised gradient ``g / sqrt(|g|^2 + eps^2)`` (length < 1, ~0 on plateaus)."""
    norm = np.sqrt(grad_x * grad_x + grad_y * grad_y + eps * eps)
    return grad_x / norm, grad_y / norm


#: ``optimize.outside``: how :func:`sample` reads a field beyond the image.
BORDERS = {"replicate": cv2.BORDER_REPLICATE, "zero": cv2.BORDER_CONSTANT}


def sample(fields: np.ndarray, positions: np.ndarray, outside: str = "replicate") -> np.ndarray:
    """Bilinear samples of a ``(H, W, C)`` field at ``(H, W, 2)`` positions (x, y).

    ``outside`` is ``'replicate'`` (the border's values continue) or ``'zero'``
    (the field is 0 beyond the image, blended bilinearly across the last pixel).
    """
    # a two-channel float map is what remap reads natively: no copies of x and y
    return cv2.remap(
        fields,
        np.ascontiguousarray(positions, dtype=np.float32),
        None,
        interpolation=cv2.INTER_LINEAR,
        borderMode=BORDERS[outside],
        borderValue=0,
    )


def as_complex(vectors: np.ndarray) -> np.ndarray:
    """View ``(H, W, 2)`` float32 (x, y) as ``(H, W)`` complex64 ``x + iy`` (no copy)."""
    if vectors.dtype != np.float32 or vectors.shape[-1:] != (2,):
        # a view reinterprets bytes: any other dtype or layout would give garbage
        raise TypeError(f"expected (..., 2) float32 vectors, got {vectors.dtype} "
                        f"{vectors.shape}")
    return vectors.view(np.complex64)[..., 0]


def as_vectors(values: np.ndarray) -> np.ndarray:
    """View an ``(H, W)`` complex64 array as ``(H, W, 2)`` float32 (x, y) (no copy)."""
    return values[..., None].view(np.float32)


#: Nodes per band of the banded evaluation: a band's temporaries (about 100 bytes
#: per node) then stay in the core's cache instead of streaming through memory.
BAND_NODES = 1 << 15


def row_bands(shape: tuple[int, int]) -> list[slice]:
    """Consecutive row slices of about :data:`BAND_NODES` nodes covering ``shape``."""
    rows = max(1, BAND_NODES // max(1, shape[1]))
    return [slice(start, min(start + rows, shape[0])) for start in range(0, shape[0], rows)]


def resample_along(image: np.ndarray, field: np.ndarray, order: int = 1) -> np.ndarray:
    """``image`` read at ``x + field(x)`` on its own pixel grid, border replicated (float64).

    How the baselines make their warped image, and how a dense field carries any image
    of the matching frame: bilinear (``order`` 1) or nearest neighbour (0).
    """
    h, w = field.shape[:2]
    map_x = np.arange(w, dtype=np.float32)[None, :] + field[..., 0].astype(np.float32)
    map_y = np.arange(h, dtype=np.float32)[:, None] + field[..., 1].astype(np.float32)
    interpolation = cv2.INTER_LINEAR if order == 1 else cv2.INTER_NEAREST
    return cv2.remap(np.asarray(image, dtype=np.float64), map_x, map_y,
                     interpolation=interpolation, borderMode=cv2.BORDER_REPLICATE)
