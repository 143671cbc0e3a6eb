"""Coarse cycles on a downsampled mesh (``multiscale.downsample``).

A cycle at blur count ``B`` sees images smoothed by a Gaussian of variance
``B / 2`` px^2: finer detail than that is gone, so a mesh with one node per
pixel spends most of its work on nodes that carry the same information as
their neighbours. With ``downsample`` on, such a cycle runs on the pair
reduced by a power of two ``f`` (area averaging), one node per coarse pixel,
as long as at least ``downsample_sigma`` coarse pixels of blur remain. The node
state passes between levels as a displacement field, resampled and rescaled;
every length and unit of the objective is converted, so that a coarse cycle
optimizes the same cost as the full-size one, with steps of the same length in
pixels of the image.

This is not in the thesis (whose mesh always has a node per pixel): the
``thesis`` preset switches it off.
"""

from __future__ import annotations

import cv2
import numpy as np

from .config import MultiscaleConfig, OptimizeConfig
from .optimize import identity_positions

#: A coarse mesh keeps at least this many nodes along its shorter side.
MIN_LEVEL_SIZE = 32


def level_factor(blur: int, shape: tuple[int, int], multiscale: MultiscaleConfig) -> int:
    """Downsampling factor (a power of two, 1 = full size) of a cycle at blur count ``blur``.

    The largest ``f`` with ``sqrt(blur / 2) / f >= downsample_sigma`` and a
    coarse mesh of at least :data:`MIN_LEVEL_SIZE` nodes per side.
    """
    if not multiscale.downsample:
        return 1
    sigma = np.sqrt(blur / 2.0)
    factor = 1
    while (sigma / (2 * factor) >= multiscale.downsample_sigma
           and min(shape) // (2 * factor) >= MIN_LEVEL_SIZE):
        factor *= 2
    return factor


def level_shape(shape: tuple[int, int], factor: int) -> tuple[int, int]:
    """Mesh shape ``(H // f, W // f)`` of a level."""
    return shape[0] // factor, shape[1] // factor


def level_settings(config: OptimizeConfig, factor: int) -> OptimizeConfig:
    """The ``optimize`` section converted to the pixels of a level downsampled by ``factor``.

    Lengths shrink by ``f`` (step, smoothing sigmas); gradients, measured per
    pixel, grow by ``f`` (edge eps, plateau threshold); determinants, products of
    two gradients, by ``f^2`` (damping, near-zero class).
    """
    if factor == 1:
        return config
    reg = config.regularization
    regularization = reg.model_copy(update={
        "fluid_sigma": reg.fluid_sigma / factor, "elastic_sigma": reg.elastic_sigma / factor})
    return config.model_copy(update={
        "step": config.step / factor,
        "edge_eps": config.edge_eps * factor,
        "plateau_threshold": config.plateau_threshold * factor,
        "damping": config.damping * factor**2,
        "near_zero": config.near_zero * factor**2,
        "regularization": regularization,
    })


def downsample(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``image`` area-averaged to ``shape`` (returned as is when it has that shape)."""
    if image.shape[:2] == tuple(shape):
        return image
    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def resample_displacement(displacement: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A ``(h, w, 2)`` displacement field (px of its grid) on a grid of ``shape``, in its px.

    Area averaging down, bilinear up (both with pixel centres aligned, as
    ``cv2.resize`` does), and the components rescaled to the new pixel size.
    """
    old = displacement.shape[:2]
    if old == tuple(shape):
        return displacement
    smaller = shape[0] < old[0]
    resized = cv2.resize(np.ascontiguousarray(displacement, dtype=np.float32),
                         (shape[1], shape[0]),
                         interpolation=cv2.INTER_AREA if smaller else cv2.INTER_LINEAR)
    resized[..., 0] *= np.float32(shape[1] / old[1])
    resized[..., 1] *= np.float32(shape[0] / old[0])
    return resized


def full_size_points(points: np.ndarray, level: tuple[int, int],
                     shape: tuple[int, int]) -> np.ndarray:
    """``(N, 2)`` points (x, y) in a level's pixels, in full-size pixels (centres aligned)."""
    if tuple(level) == tuple(shape):
        return points
    scale = np.array([shape[1] / level[1], shape[0] / level[0]], dtype=np.float64)
    return ((np.asarray(points, dtype=np.float64) + 0.5) * scale - 0.5).astype(points.dtype)


def full_size_labels(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Per-node labels (sign classes) of a level on the full-size grid (nearest node)."""
    if labels.shape == tuple(shape):
        return labels
    wide = labels.astype(np.int16, copy=False)  # cv2.resize takes no int8
    return cv2.resize(wide, (shape[1], shape[0]),
                      interpolation=cv2.INTER_NEAREST).astype(labels.dtype)


def resample_positions(positions: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Node positions ``(h, w, 2)`` of one level as the positions of a mesh of ``shape``.

    The displacement from the level's own grid is resampled (see
    :func:`resample_displacement`), then added to the new grid.
    """
    old = positions.shape[:2]
    if old == tuple(shape):
        return positions
    displacement = positions - identity_positions(old)
    moved = resample_displacement(displacement, shape)
    moved += identity_positions(shape)
    return moved
