"""The registration methods, one registry: a method's name becomes its function here only.

Every method has one signature,

    method(reference, matching, config, *, ground_truth=None, callback=None,
           reference_mask=None, matching_mask=None) -> Registration

with the validated pair (float64 on [0, 1]), the resolved :class:`~jacreg.config.RunConfig`,
an optional known field, an optional progress callback (:class:`jacreg.schedule.Event`)
and the optional masks (bool, True inside; None for no mask or one inside everywhere,
:mod:`jacreg.core.masks`).
:func:`register` checks the inputs and dispatches through :data:`METHODS` once. Adding a
method is one such function and one entry in :data:`METHODS` (plus its name in the
config's ``Method`` literal, which a test keeps equal to these keys).
"""

from __future__ import annotations

import functools
import os
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from ..config import RunConfig, resolve
from ..core import prealign
from ..core.masks import as_mask, fill_outside
from ..core.modality import (
    MISMATCH_LIMIT,
    ModalityCheck,
    check_modality,
    contrast_mapped,
)
from ..errors import ConfigError, ImageError, JacregWarning
from ..io import check_field, check_mask, check_pair
from ..result import Registration, compute_metrics
from ..schedule import Callback
from .baselines import bspline_flow, demons_flow, dis_flow, farneback_flow, register_flow
from .jacobian import register_jacobian

#: A registration method (see the module docstring for the signature).
Method = Callable[..., Registration]

#: Every ``method:`` value of the config and its function.
METHODS: dict[str, Method] = {
    "jacobian": register_jacobian,
    "opencv-dis": functools.partial(register_flow, dis_flow),
    "opencv-farneback": functools.partial(register_flow, farneback_flow),
    "simpleitk-demons": functools.partial(register_flow, demons_flow),
    "simpleitk-bspline": functools.partial(register_flow, bspline_flow),
}


def register(
    reference: np.ndarray,
    matching: np.ndarray,
    config: RunConfig | dict[str, Any] | None = None,
    *,
    ground_truth: np.ndarray | None = None,
    progress: bool = False,
    callback: Callback | None = None,
    reference_mask: np.ndarray | None = None,
    matching_mask: np.ndarray | None = None,
) -> Registration:
    """Register ``matching`` onto ``reference`` with the method of ``config.method``.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
        Gray images, scaled to [0, 1] by type or data range (:func:`jacreg.io.unit_scale`).
    config : RunConfig or dict, optional
        A resolved config, or a mapping of (nested or dotted) overrides of the
        defaults, e.g. ``{"mode": "local-rigid", "preset": "thesis"}``.
    ground_truth : ndarray, shape (H, W, 2), optional
        Known field with ``reference(x) = matching(x + u(x))``; adds EPE metrics.
    progress : bool
        Show a tqdm progress bar on stderr (built outside the library's numerics,
        by :mod:`jacreg._progress`, and attached to the callback).
    callback : callable, optional
        Called with each progress :class:`~jacreg.schedule.Event` of the run
        (cycle start, iteration end, cycle end); baselines report none.
    reference_mask, matching_mask : ndarray, shape (H, W), optional
        Masks of the two images, nonzero = inside (elastix's fixed and moving
        masks): what lies outside them does not influence the result inside.
        Outside pixels are filled from the inside before any preprocessing,
        matching nodes outside their mask take no own step (they follow the
        regularization), reference positions outside exert no force, and the
        metrics are computed inside the reference mask (:mod:`jacreg.core.masks`).
        A mask inside everywhere is the same as none.

    Returns
    -------
    Registration

    Examples
    --------
    >>> import numpy as np, jacreg
    >>> y, x = np.mgrid[0:32, 0:32]
    >>> ref = np.exp(-((x - 15) ** 2 + (y - 16) ** 2) / 40.0)
    >>> mat = np.exp(-((x - 16) ** 2 + (y - 16) ** 2) / 40.0)
    >>> result = jacreg.register(ref, mat, {"preprocess.blur.count": 4})
    >>> result.warped.shape
    (32, 32)
    >>> bool(np.allclose(result.warp(mat), result.warped))
    True
    """
    if not isinstance(config, RunConfig):
        config = as_config(config)
    reference, matching = check_pair(reference, matching)
    if ground_truth is not None:
        ground_truth = check_field(ground_truth, reference.shape)
    masks = {"reference_mask": _checked_mask(reference_mask, reference.shape, "reference"),
             "matching_mask": _checked_mask(matching_mask, reference.shape, "matching")}
    if config.prealign != "none":
        return _prealigned(reference, matching, config, ground_truth=ground_truth,
                           progress=progress, callback=callback, **masks)
    method = METHODS[config.method]
    if not any(mask is not None for mask in masks.values()):
        masks = {}  # the methods' plain signature: a run without masks is unchanged
    if not progress:
        return method(reference, matching, config, ground_truth=ground_truth, callback=callback,
                      **masks)
    from .._progress import progress_bar

    with progress_bar(callback) as report:
        return method(reference, matching, config, ground_truth=ground_truth, callback=report,
                      **masks)


def _checked_mask(mask: np.ndarray | None, shape: tuple[int, int], which: str
                  ) -> np.ndarray | None:
    """The ``which`` image's mask as bool (None: no mask, or one inside everywhere)."""
    if mask is None:
        return None
    return as_mask(check_mask(mask, shape, f"{which}_mask", f"the {which} image"))


def _prealign_models(kind: str, check: ModalityCheck | None) -> str:
    """The models the guard tries for ``prealign: kind`` (``check``: the pair's; auto needs it).

    ``auto`` tries a scale (``similarity``) only on a pair whose intensity
    distributions agree (:func:`jacreg.core.modality.intensity_mismatch`, which does not
    depend on the alignment), and stops at ``rigid`` otherwise: across contrasts (the
    T2-like and non-monotone samples) ECC fits a spurious zoom of 8-14 % that the guard's
    similarity measures prefer, and the registration then ends worse than not moving.
    """
    if kind != "auto":
        return kind
    return "auto" if check.mismatch < MISMATCH_LIMIT else "rigid"


def _contrast_judged(reference: np.ndarray, matching: np.ndarray,
                     reference_mask: np.ndarray | None, matching_mask: np.ndarray | None,
                     check: ModalityCheck) -> tuple[np.ndarray, np.ndarray]:
    """The pair the pre-alignment is estimated and guarded on (``prealign_contrast_map``).

    On a pair of two contrasts (:func:`jacreg.core.modality.check_modality`) the
    matching image mapped to the reference's contrast
    (:func:`jacreg.core.modality.contrast_mapped`), when the map fits; otherwise the
    pair itself. ECC and the guard's gradient measure compare intensities and edge
    directions, which a non-monotone contrast scrambles: on the 32 px pair
    ``phantom_rot10_nonmonotone`` the guard kept no model (EPE ratio 0.76), on the
    mapped pair it keeps the rigid fit (0.12).
    """
    if check.same_contrast:
        return reference, matching
    mapped = contrast_mapped(reference, matching, reference_mask, matching_mask)
    return (reference, matching) if mapped is None else (reference, mapped)


def prealign_inputs(reference: np.ndarray, matching: np.ndarray, config: RunConfig,
                    reference_mask: np.ndarray | None = None,
                    matching_mask: np.ndarray | None = None
                    ) -> tuple[tuple[np.ndarray, np.ndarray], str]:
    """The pair the pre-alignment is estimated and guarded on, and the models it tries.

    ``(judged pair, models)`` for :func:`jacreg.core.prealign.guarded_estimate`: the
    pair itself or its contrast-mapped version (:func:`_contrast_judged`, with
    ``prealign_contrast_map``), and ``config.prealign`` with ``auto`` settled by
    :func:`_prealign_models`. One modality check of the pair serves both choices.
    """
    check = (check_modality(reference, matching, reference_mask, matching_mask)
             if config.prealign == "auto" or config.prealign_contrast_map else None)
    models = _prealign_models(config.prealign, check)
    judged = (reference, matching)
    if config.prealign_contrast_map:
        judged = _contrast_judged(reference, matching, reference_mask, matching_mask, check)
    return judged, models


def _settle(result: Registration, config: RunConfig, kept: str) -> None:
    """Give the elastic stage's ``result`` the run's own ``config`` and the model ``kept``.

    The elastic stage ran with ``prealign: none`` on the pre-aligned pair; what ran
    in all (``config_used``) is the elastic stage's config with the kept model.
    """
    used = result.config_used or result.config
    result.config_used = used.model_copy(update={"prealign": kept})
    result.config = config
    result.prealign_kept = kept


def _prealigned(reference: np.ndarray, matching: np.ndarray, config: RunConfig, *,
                ground_truth: np.ndarray | None, progress: bool,
                callback: Callback | None, reference_mask: np.ndarray | None = None,
                matching_mask: np.ndarray | None = None) -> Registration:
    """:func:`register` after a global pre-alignment ``A`` (``config.prealign``).

    ``A`` is what the guard kept (:func:`jacreg.core.prealign.guarded_estimate`, a
    :class:`~jacreg.errors.JacregWarning` when an explicit request was not kept); when
    it kept nothing, this is the plain run with ``prealign_kept: none``.

    The method registers ``reference`` with the matching image resampled by ``A``
    (``M(A x)``), so its mesh and ``warped`` are those of the pre-aligned pair; the
    field becomes that of the composed map ``x -> A(x + u(x))``, and the metrics are
    recomputed against the original matching image (``ncc_before`` is the unaligned pair's).
    With masks, ``A`` is estimated on the pair filled from inside the masks
    (:func:`jacreg.core.masks.fill_outside`), and the matching mask is carried by
    ``A`` like the image (linear, then inside where at least half is). The
    elastic stage then sees the filled matching image resampled by ``A`` (a linear
    resampling of the original would mix outside pixels into the inside ones at the
    mask's edge); ``warped`` is made from the original matching image afterwards.
    """
    started = time.perf_counter()
    filled = fill_outside(reference, reference_mask), fill_outside(matching, matching_mask)
    judged, models = prealign_inputs(*filled, config, reference_mask, matching_mask)
    mapped = judged[1] is not filled[1]
    guarded = prealign.guarded_estimate(*judged, models)
    if guarded.rejected and config.prealign != "auto":
        warnings.warn(JacregWarning(
            f"prealign: {config.prealign} did not make the pair more alike than "
            f"{'not moving' if guarded.kept == 'none' else 'a simpler model'}; "
            f"kept {guarded.kept} (metrics.json prealign_kept)"), stacklevel=3)
    if guarded.kept == "none":  # nothing to compose: the plain run, with what was kept
        result = register(reference, matching, config.model_copy(update={"prealign": "none"}),
                          ground_truth=ground_truth, progress=progress, callback=callback,
                          reference_mask=reference_mask, matching_mask=matching_mask)
        _settle(result, config, "none")
        result.prealign_contrast_mapped = mapped
        result.metrics.update(prealign_kept="none", prealign_contrast_mapped=mapped,
                              wall_time_s=time.perf_counter() - started)
        return result
    matrix = guarded.matrix
    elastic = config.model_copy(update={"prealign": "none"})
    carried_mask = None
    if matching_mask is not None:
        carried_mask = prealign.resample(matching_mask.astype(np.float32), matrix) >= 0.5
        if not carried_mask.any():
            raise ImageError("matching_mask: no inside pixel is left after the pre-alignment "
                             f"({config.prealign}); check the masks or set prealign: none")
    with warnings.catch_warnings():  # judged once below, against the unaligned pair
        warnings.simplefilter("ignore", JacregWarning)
        result = register(reference, prealign.resample(fill_outside(matching, matching_mask),
                                                        matrix), elastic,
                          progress=progress, callback=callback, reference_mask=reference_mask,
                          matching_mask=carried_mask)
    _settle(result, config, guarded.kept)
    result.prealign_contrast_mapped = mapped
    result.matching = matching
    result.matching_mask = matching_mask
    result.prealign_matrix = matrix
    result.rendering.field = prealign.compose(matrix, result.rendering.field).astype(np.float32)
    # the elastic stage saw the filled image (masks), or a baseline's warped would be
    # resampled twice (the pre-aligned image, then the elastic field): warp the original
    # once along the composed field, as Registration.warp does
    if matching_mask is not None or not result.warped_by_mesh:
        result.rendering.warped = result.warp(matching).astype(result.rendering.warped.dtype)
    metrics = result.metrics
    result.metrics = compute_metrics(
        result,
        sad=(metrics["sad_initial"], metrics["sad_final"]) if metrics["sad_initial"] is not None
        else None,
        cost=(metrics["cost_initial"], metrics["cost_final"])
        if metrics["cost_initial"] is not None else None,
        ground_truth=ground_truth, wall_time_s=time.perf_counter() - started)
    return result


#: The keyword arguments of :func:`flow` and the config keys they set.
FLOW_KEYS = {
    "mode": "mode",
    "blur_count": "preprocess.blur.count",
    "multiscale": "multiscale.enabled",
    "step": "optimize.step",
    "regularization_weight": "optimize.regularization.weight",
    "patience": "stop.patience",
    "max_iterations": "stop.max_iterations",
}


def flow(
    reference: np.ndarray,
    matching: np.ndarray,
    *,
    mode: str | None = None,
    blur_count: int | None = None,
    multiscale: bool | None = None,
    step: float | None = None,
    regularization_weight: float | None = None,
    patience: int | None = None,
    max_iterations: int | None = None,
    **settings: Any,
) -> np.ndarray:
    """Displacement field that carries ``matching`` onto ``reference`` (arrays in, array out).

    In the style of ``skimage.registration.optical_flow_tvl1``: the images
    positional, every setting keyword-only. A setting left at ``None`` takes
    the config default (or the preset's value, with ``preset="thesis"``).

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
        Gray images R and M, scaled to [0, 1] by type or data range.
    mode : {"global", "local-rigid", "local-non-rigid"}, optional
        Coupling of the nodes (config ``mode``; default ``global``).
    blur_count : int, optional
        Passes b of the 3x3 Gaussian (``preprocess.blur.count``; default 64).
    multiscale : bool, optional
        Coarse-to-fine cycles over decreasing blur counts (``multiscale.enabled``; default True).
    step : float, optional
        RK4 step length h in pixels (``optimize.step``; default 0.5).
    regularization_weight : float, optional
        lambda, the weight of the neighbour term (``optimize.regularization.weight``; default 2).
    patience : int, optional
        SAD rises tolerated per cycle before it stops (``stop.patience``; default 10).
    max_iterations : int, optional
        Iterations per cycle (``stop.max_iterations``; default 500).
    **settings
        Any other config key, its dots written as double underscores:
        ``preset="thesis"``, ``method="opencv-dis"``, ``multiscale__step=2``,
        ``optimize__adaptive_step=True``.

    Returns
    -------
    ndarray, shape (H, W, 2), float32
        The displacement ``u`` in the reference frame, last axis ``(dx, dy)``
        (columns, rows), with ``reference(x) ~ matching(x + u(x))``; so
        ``cv2.remap(matching, gx + u[..., 0], gy + u[..., 1], cv2.INTER_LINEAR)``
        approximates ``reference``. scikit-image's flows are ``(2, rows, cols)``
        with ``(drow, dcol)`` first: ``np.moveaxis(u, -1, 0)[::-1]`` gives that layout.

    Examples
    --------
    >>> import numpy as np, jacreg
    >>> y, x = np.mgrid[0:32, 0:32]
    >>> ref = np.exp(-((x - 15) ** 2 + (y - 16) ** 2) / 40.0)
    >>> mat = np.exp(-((x - 16) ** 2 + (y - 16) ** 2) / 40.0)   # moved 1 px right
    >>> u = jacreg.flow(ref, mat, blur_count=4, max_iterations=60)
    >>> u.shape, u.dtype
    ((32, 32, 2), dtype('float32'))
    >>> bool(u[12:20, 12:20, 0].mean() > 0.5)   # dx: look 1 px to the right in matching
    True
    >>> np.moveaxis(u, -1, 0)[::-1].shape        # scikit-image's (2, rows, cols) layout
    (2, 32, 32)
    """
    named = {"mode": mode, "blur_count": blur_count, "multiscale": multiscale, "step": step,
             "regularization_weight": regularization_weight, "patience": patience,
             "max_iterations": max_iterations}
    dotted = {key.replace("__", "."): value for key, value in settings.items()}
    dotted.update({FLOW_KEYS[name]: value for name, value in named.items() if value is not None})
    dotted["output.snapshots"] = 0  # only the field is wanted: keep no mesh snapshots
    return register(reference, matching, as_config(dotted)).field


def as_config(overrides: dict[str, Any] | None) -> RunConfig:
    """A :class:`RunConfig` from nested and/or dotted overrides of the defaults."""
    if isinstance(overrides, (str, os.PathLike)):
        raise ConfigError(f"register() takes a RunConfig or a mapping of config keys, not the "
                          f"path {str(overrides)!r}; read a file with jacreg.load_config(path)")
    if overrides is not None and not isinstance(overrides, dict):
        raise ConfigError(f"register() takes a RunConfig or a mapping of config keys, "
                          f"not {type(overrides).__name__}")
    overrides = dict(overrides or {})
    dotted = {k: v for k, v in overrides.items() if "." in k}
    nested = {k: v for k, v in overrides.items() if "." not in k}
    return resolve(nested, dotted)
