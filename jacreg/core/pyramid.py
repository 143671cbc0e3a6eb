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

from dataclasses import replace

import cv2
import numpy as np

from .objectives import objective_of
from .preprocess import gaussian_blur
from .settings import MultiscaleSettings, StepSettings, StopSettings

#: A coarse mesh keeps at least this many nodes along its shorter side.
MIN_LEVEL_SIZE = 32

#: Side (px) of the images the blur schedule was tuned on. Above it the level choice
#: reads a cycle's blur as if the image were this size: a cycle's blur then selects
#: the same fraction of the image (the same coarse mesh, relative to the image) at
#: any size, so most cycles of a large image run on coarse meshes and only the last,
#: least blurred ones at full size. At or below this side the levels are unchanged.
SCALE_SIDE = 256


def level_sigma(blur: int, shape: tuple[int, int]) -> float:
    """The blur's width ``sqrt(B / 2)`` in px, scaled by the shorter side over :data:`SCALE_SIDE`.

    Only the level choice reads it (the pair is blurred with ``B`` passes as before).
    """
    return float(np.sqrt(blur / 2.0) * max(1.0, min(shape) / SCALE_SIDE))


def level_factor(blur: int, shape: tuple[int, int], multiscale: MultiscaleSettings) -> int:
    """Downsampling factor (a power of two, 1 = full size) of a cycle at blur count ``blur``.

    The largest ``f`` with ``level_sigma / f >= downsample_sigma`` (for ``f = 2``:
    ``first_downsample_sigma``) and a coarse
    mesh of at least :data:`MIN_LEVEL_SIZE` nodes per side (:func:`level_sigma`:
    the blur's width, scaled with images larger than :data:`SCALE_SIDE`), and at
    least the largest ``f`` that leaves ``finest_side`` nodes or more along the
    shorter side (``multiscale.finest_side``; 0: none; never under
    :data:`MIN_LEVEL_SIZE`) at every blur, so the finest mesh has between
    ``finest_side`` and twice as many nodes across: on the scaling
    pairs, a finest mesh of 512 nodes gave EPE ratio 0.0053 at 1024 px (a node
    per pixel: 0.0054) and 0.0054 at 2048 px (0.0105), with 256 nodes 0.0137.
    """
    if not multiscale.downsample:
        return 1
    sigma = level_sigma(blur, shape)
    factor = 1
    # the first halving has its own, lower threshold: a full-size iteration costs 4 of a
    # half-size one, and only at and below 256 px do the blurred cycles stay at full size
    while (sigma / (2 * factor) >= (multiscale.first_downsample_sigma if factor == 1
                                    else multiscale.downsample_sigma)
           and min(shape) // (2 * factor) >= MIN_LEVEL_SIZE):
        factor *= 2
    # a large image's field is smoothed over several pixels (the sigmas grow with the side,
    # side_settings): a mesh finer than finest_side nodes across adds no accuracy. Halved
    # only while it keeps finest_side nodes (so between finest_side and twice that): an
    # image just above a power of two (1080 px) is not left with half the nodes (270
    # instead of 540: EPE ratio 0.0122 against 0.0052)
    while (multiscale.finest_side and min(shape) // (2 * factor) >= multiscale.finest_side
           and min(shape) // (2 * factor) >= MIN_LEVEL_SIZE):
        factor *= 2
    return factor


def level_shape(shape: tuple[int, int], factor: int) -> tuple[int, int]:
    """Mesh shape ``(H // f, W // f)`` of a level."""
    return shape[0] // factor, shape[1] // factor


def level_settings(config: StepSettings, factor: int) -> StepSettings:
    """The step settings converted to the pixels of a level downsampled by ``factor``.

    Each objective knows its units (:meth:`jacreg.core.objectives.Objective.at_level`).
    """
    return objective_of(config).at_level(config, factor)


def level_step_gain(shape: tuple[int, int], factor: int) -> float:
    """Factor on the step of a cycle downsampled by ``factor``: ``min(side_scale, f)``.

    :func:`level_settings` keeps the step's length in image pixels, so on the
    coarse meshes of a large image (f = 8 at 1024 px, 16 at 2048) a node moves
    ``h / f`` of its own spacing per iteration: the first cycle of a default
    1024 px run ended at its 500 iterations before it had crossed the motion
    (EPE ratio 0.0138). Grown like the blur and the sigmas (:func:`side_scale`),
    the step covers the same fraction of the image per iteration at any size
    (0.0054 in 485 iterations), never more than a level pixel. 1 for images up
    to :data:`SCALE_SIDE` and for full-size cycles.
    """
    return 1.0 if factor == 1 else min(side_scale(shape), float(factor))


def information_scale(config: StepSettings, factor: int) -> float:
    """Factor on the information weight ``|gM| / |d|`` at a level of factor ``factor``.

    See :meth:`jacreg.core.objectives.Objective.information_scale`.
    """
    return objective_of(config).information_scale(factor)


def level_stop(stop: StopSettings, factor: int) -> StopSettings:
    """The stopping rule at a level: ``tol`` is a mean step in image pixels.

    ``stall`` counts in full-size cycles only: a downsampled cycle's cost keeps
    falling slowly through its oscillation. ``net_tol`` is a net motion in image
    pixels, so ``net_tol / f`` on the level, and applies there with
    ``stop.net_tol_downsampled`` only: without it the downsampled cycles of a
    default run went on oscillating in place until ``patience`` cost rises (22
    iterations of every cycle after the first, 101-218 of the first).
    """
    if factor == 1:
        return stop
    stop = StopSettings.coerce(stop)
    net_tol = stop.net_tol / factor if stop.net_tol_downsampled else 0.0
    return replace(stop, tol=stop.tol / factor, stall=0, net_tol=net_tol)


def side_scale(shape: tuple[int, int]) -> float:
    """``max(1, shorter side / SCALE_SIDE)``: how much larger than the tuned size an image is."""
    return max(1.0, min(shape) / SCALE_SIDE)


def side_settings(config: StepSettings, shape: tuple[int, int]) -> StepSettings:
    """The step settings with the smoothing sigmas grown with the image (``scale_with_blur``).

    The levels follow the image side (:func:`level_sigma`), so the coarse meshes of
    a large image are as many nodes across as at :data:`SCALE_SIDE`; sigmas fixed
    in image pixels would shrink on them to a fraction of a node (at 2048 px the
    elastic sigma of 2.5 px is 0.16 nodes of the coarsest mesh), leaving the coarse
    cycles unregularised: a 2048 px pair then ended at EPE ratio 0.44. Scaled by
    :func:`side_scale`, the regularizer spans the same fraction of the image at any
    size (0.013 on that pair). Images up to :data:`SCALE_SIDE` are unchanged, and so
    is every run without ``scale_with_blur`` (the thesis preset).
    """
    reg = config.regularization
    scale = side_scale(shape)
    if not reg.scale_with_blur or scale == 1.0:
        return config
    config = StepSettings.coerce(config)
    return replace(config, regularization=replace(
        reg, fluid_sigma=reg.fluid_sigma * scale, elastic_sigma=reg.elastic_sigma * scale))


def blur_settings(config: StepSettings, blur: int) -> StepSettings:
    """The step settings of a cycle at blur count ``blur``.

    With ``regularization.scale_with_blur`` the smoothing sigmas grow with the
    cycle's blur: ``B`` passes of the 3x3 Gaussian have variance ``B / 2`` px^2,
    so the regularizer is ``sqrt(sigma^2 + B / 2)`` wide, coarse at coarse cycles.
    """
    reg = config.regularization
    if not reg.scale_with_blur or blur == 0:
        return config
    config = StepSettings.coerce(config)
    widened = {
        name: float(np.sqrt(getattr(reg, name) ** 2 + blur / 2.0)) if getattr(reg, name) > 0
        else 0.0
        for name in ("fluid_sigma", "elastic_sigma")
    }
    return replace(config, regularization=replace(config.regularization, **widened))


def downsample(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``image`` area-averaged to ``shape`` (returned as is when it has that shape)."""
    if image.shape[:2] == tuple(shape):
        return image
    return cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


#: Variance (px^2 per axis) of one pass of the 3x3 Gaussian, OpenCV's [1, 2, 1] / 4.
PASS_VARIANCE = 0.5


def level_blur(image: np.ndarray, blur: int, factor: int) -> np.ndarray:
    """A level's image (already downsampled by ``factor``) blurred as ``blur`` full-size passes.

    ``blur`` passes of the 3x3 Gaussian have variance ``B / 2`` px^2, which is
    ``B / (2 f^2)`` level px^2: whole passes of the same kernel on the level, and
    one 3-tap pass ``[a, 1 - 2a, a]`` (variance ``2a``) for the remainder, so the
    variance is exact. Blurring and area averaging commute up to the kernels'
    shapes, so this is the full-size blur followed by :func:`downsample` to
    within a small fraction of the image's contrast, at ``f^4`` less cost: the
    full-size passes were 17 % of a default 2048 px run, whose cycles at blur > 0
    all run downsampled (``multiscale.blur_on_level``). float64, a new array.
    """
    variance = blur / (2.0 * factor ** 2)
    passes = int(variance // PASS_VARIANCE)
    out = gaussian_blur(image, passes)
    rest = variance - passes * PASS_VARIANCE
    if rest > 1e-12:
        kernel = np.array([rest / 2, 1.0 - rest, rest / 2])
        out = cv2.sepFilter2D(out, -1, kernel, kernel, borderType=cv2.BORDER_REPLICATE)
    return out
