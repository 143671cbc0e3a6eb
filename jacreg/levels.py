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

from .config import MultiscaleConfig, OptimizeConfig, StopConfig
from .jacobian import row_bands
from .optimize import shift_by_identity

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
    pixel, grow by ``f`` (edge eps, plateau threshold). The raw determinant is a
    product of two gradients and grows by ``f^2``, so with that objective its
    damping, near-zero threshold and the weight of the intensity term beside it
    grow by ``f^2`` too; the edge-normalised objectives have no units. (The
    conversions use the nominal ``f``; when a side does not divide by ``f`` the
    grid's true ratio differs by less than ``f / side``.)
    """
    if factor == 1:
        return config
    reg = config.regularization
    regularization = reg.model_copy(update={
        "fluid_sigma": reg.fluid_sigma / factor, "elastic_sigma": reg.elastic_sigma / factor})
    update = {
        "step": config.step / factor,
        "edge_eps": config.edge_eps * factor,
        "plateau_threshold": config.plateau_threshold * factor,
        "regularization": regularization,
    }
    if config.objective == "determinant":
        update.update(damping=config.damping * factor**2,
                      near_zero=config.near_zero * factor**2,
                      intensity_weight=config.intensity_weight * factor**2)
    return config.model_copy(update=update)


def information_scale(config: OptimizeConfig, factor: int) -> float:
    """Factor that keeps the information weight ``|gM| / |d|`` in step with the distance weight.

    Both must scale as ``1 / length`` (``f`` at a level of factor ``f``). ``|gM|``
    grows by ``f``; the raw determinant by ``f^2`` (so the weight needs ``f^2``
    more), the edge-normalised objectives' cost not at all.
    """
    return float(factor**2) if config.objective == "determinant" else 1.0


def level_stop(stop: StopConfig, factor: int) -> StopConfig:
    """The ``stop`` section at a level: ``tol`` is a mean step in image pixels."""
    return stop if factor == 1 else stop.model_copy(update={"tol": stop.tol / factor})


def downsample(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``image`` area-averaged to ``shape`` (returned as is when it has that shape)."""
    if image.shape[:2] == tuple(shape):
        return image
    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def resample_displacement(displacement: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A ``(h, w, 2)`` displacement field (px of its grid) on a grid of ``shape``, in its px.

    Area averaging down (``cv2.resize``, pixel centres aligned); up, linear
    interpolation on the mesh's own triangles (:func:`interpolate_on_mesh`).
    The components are rescaled to the new pixel size.
    """
    old = displacement.shape[:2]
    if old == tuple(shape):
        return displacement
    field = np.ascontiguousarray(displacement, dtype=np.float32)
    if shape[0] < old[0]:
        resized = cv2.resize(field, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    else:
        resized = interpolate_on_mesh(field, shape)
    resized[..., 0] *= np.float32(shape[1] / old[1])
    resized[..., 1] *= np.float32(shape[0] / old[0])
    return resized


def interpolate_on_mesh(values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Per-node ``(h, w, C)`` values at the pixel centres of a finer grid of ``shape``.

    Linear on the two triangles of each cell (corners a = (i, j), b = (i, j+1),
    c = (i+1, j+1), e = (i+1, j); triangles (a, b, c) and (a, c, e), as the
    mesh and its fold guard use them), extended linearly beyond the outer
    nodes. Each coarse triangle is mapped affinely, so finer triangles inside
    one keep their orientation; bilinear interpolation of each cell instead
    folds the finer mesh wherever a coarse cell is not convex. (A finer
    triangle across two coarse ones can still flip where the mesh bends
    sharply: in local-mode runs 3 to 6 in 100 000 triangles, ten times fewer
    than with bilinear interpolation.) ``values`` is ``(h, w, C)``.
    """
    if values.ndim != 3:
        raise ValueError(f"expected (h, w, C) values, got shape {values.shape}")
    h, w = values.shape[:2]

    def coords(size: int, old: int) -> tuple[np.ndarray, np.ndarray]:
        # a fine pixel centre in the coarse grid's pixel units (centres aligned)
        x = (np.arange(size, dtype=np.float64) + 0.5) * (old / size) - 0.5
        cell = np.clip(np.floor(x), 0, max(old - 2, 0)).astype(np.intp)
        return cell, (x - cell).astype(np.float32)

    rows, t_all = coords(shape[0], h)
    col, s = coords(shape[1], w)
    right = np.minimum(col + 1, w - 1)
    s = s[None, :, None]
    out = np.empty((*shape, *values.shape[2:]), np.float32)
    for band in row_bands(shape):  # bands keep the temporaries small at any size
        row, t = rows[band, None], t_all[band, None, None]
        down = np.minimum(row + 1, h - 1)
        a, b = values[row, col[None, :]], values[row, right[None, :]]
        c, e = values[down, right[None, :]], values[down, col[None, :]]
        # in (a, b, c) where s >= t: a + s (b - a) + t (c - b); else in (a, c, e)
        out[band] = np.where(s >= t, a + s * (b - a) + t * (c - b), a + t * (e - a) + s * (c - e))
    return out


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
    # INTER_NEAREST_EXACT aligns pixel centres as the other resizes here do
    return cv2.resize(wide, (shape[1], shape[0]),
                      interpolation=cv2.INTER_NEAREST_EXACT).astype(labels.dtype)


def resample_positions(positions: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Node positions ``(h, w, 2)`` of one level as the positions of a mesh of ``shape``.

    The displacement from the level's own grid is resampled (see
    :func:`resample_displacement`), then added to the new grid.
    """
    old = positions.shape[:2]
    if old == tuple(shape):
        return positions
    # the identity is added and taken away in place, so no identity mesh is allocated
    displacement = shift_by_identity(np.array(positions, dtype=np.float32), -1)
    return shift_by_identity(resample_displacement(displacement, shape), 1)
