"""Established registration methods run beside the Jacobian method (``method:`` key).

Every baseline returns a dense displacement ``u`` (float32, ``(H, W, 2)``, (dx, dy) in
pixels) in the reference frame with the project's convention

    reference(x) = matching(x + u(x)),

i.e. ``cv2.remap(matching, gx + u_x, gy + u_y, cv2.INTER_LINEAR)`` approximates the
reference. :func:`register_flow` wraps that field into the same
:class:`~jacreg.result.Registration` a Jacobian run returns, so ``jacreg run``
writes the same files (warped image, field, mesh, ``metrics.json``).

Preprocessing
-------------
The baselines see the raw pair (float on [0, 1], 8-bit for OpenCV), not the
Perona–Malik / blur preprocessing of the config: that noise handling and its blur
schedule belong to the Jacobian method, while each baseline brings its own
pyramid and smoothing. ``reference_pre`` and ``matching_pre`` of the result are the
raw images accordingly.

Methods and their fixed settings
--------------------------------
``opencv-dis``
    ``cv2.DISOpticalFlow`` with ``DISOPTICAL_FLOW_PRESET_MEDIUM`` on 8-bit images.
``opencv-farneback``
    ``cv2.calcOpticalFlowFarneback`` with pyramid scale 0.5, as many levels as keep the
    coarsest side >= 16 px (at most 5), a 15 px box window, 5 iterations per level and a
    7 px polynomial neighbourhood with sigma 1.5 (OpenCV's recommended pair), see
    :data:`FARNEBACK`. On the bundled 32–256 px samples a 15 px window beat 9 and 11 px
    (mean EPE ratio 0.73 against 0.84 and 0.79) and 21 px gained little more.
``simpleitk-demons``
    SimpleITK's ``FastSymmetricForcesDemonsRegistrationFilter`` over a pyramid of shrink
    factors 8, 4, 2, 1 (levels whose side would fall below 16 px are left out), 100
    iterations per level, the displacement field smoothed by a Gaussian of 1.5 px of
    each level (see :data:`DEMONS`). Its output field maps points of the fixed image
    (the reference) into the moving image (the matching), which is the convention above.
``simpleitk-bspline``
    SimpleITK's ``ImageRegistrationMethod`` with a cubic B-spline transform, Mattes mutual
    information and the LBFGSB optimizer, the elastix-style baseline for pairs of different
    contrast (see :data:`BSPLINE` and :func:`bspline_flow`): a control mesh of side / 32
    cells per axis (at least 1; 4 x 4 at 128 px), ``min(50, side / 2)`` histogram bins,
    every pixel sampled (no random sampling: deterministic up to the rounding of
    multi-threaded sums), a 3-level pyramid
    of shrink factors 4, 2, 1 with Gaussian smoothing of 2, 1, 0 px (levels whose side would
    fall below 8 px are left out), at most 100 LBFGSB iterations per level, every B-spline
    coefficient bounded to a quarter of the image side (as ``optimize.max_displacement``;
    unbounded, the 64 px ``photo_translation`` ran off the image). Measured on the
    128 px samples (phantom_rot10, elastic, template_shift and three multi-modal pairs):
    side / 32 cells gave a mean EPE ratio of 0.38 (mono-modal) and 0.44 (multi-modal) in
    40 s against 0.49 and 0.39 in 64 s for side / 16; sampling 25 % of the pixels was 3-4x
    faster but worse (0.58, 0.54); 300 iterations or a tolerance of 1e-8 changed nothing
    (all without the bound, which moved the mean EPE ratio of ten 64 and 128 px samples by
    less than 0.02: 0.418 -> 0.437 at 64 px, 0.353 -> 0.358 at 128 px).
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..config import RunConfig
from ..core.masks import fill_outside
from ..core.mesh import Rendering, identity_positions
from ..core.nullset import count_crossings, label_regions, sign_classes
from ..core.objectives import determinant_map
from ..core.sampling import image_gradient, resample_along
from ..errors import MissingExtraError, RunError
from ..io import to_uint8
from ..result import CycleSummary, Registration, compute_metrics
from ..result import history_row as schema_row

#: Settings of ``cv2.calcOpticalFlowFarneback`` (``levels`` is chosen per image size).
FARNEBACK = {"pyr_scale": 0.5, "winsize": 15, "iterations": 5, "poly_n": 7, "poly_sigma": 1.5,
             "max_levels": 5, "min_side": 16}

#: Settings of the multi-resolution fast symmetric forces demons.
DEMONS = {"factors": (8, 4, 2, 1), "iterations": 100, "sigma_px": 1.5, "min_side": 16}

#: Settings of the B-spline / Mattes MI / LBFGSB registration (:func:`bspline_flow`).
BSPLINE = {"cells_per_px": 1 / 32, "max_bins": 50, "factors": (4, 2, 1),
           "sigmas_px": (2.0, 1.0, 0.0), "min_side": 8, "iterations": 100,
           "gradient_tolerance": 1e-5, "corrections": 5, "evaluations": 1000,
           "bound": 0.25}

#: Fixed-point iterations of :func:`invert_field`.
INVERSION_ITERATIONS = 20


@dataclass(frozen=True)
class Flow:
    """What a baseline solver produced.

    Attributes
    ----------
    field : ndarray, shape (H, W, 2), float32
        Displacement (dx, dy) with ``reference(x) = matching(x + field(x))``.
    iterations : int
        The solver's own iteration count (0 where it has none to report).
    time_s : float
        Time spent in the solver, seconds.
    """

    field: np.ndarray
    iterations: int
    time_s: float


def pyramid_levels(shape: tuple[int, int], min_side: int, max_levels: int) -> int:
    """Pyramid levels (halving) that keep the coarsest side at least ``min_side`` px."""
    levels = int(np.floor(np.log2(max(min(shape) / min_side, 1.0)))) + 1
    return int(np.clip(levels, 1, max_levels))


def dis_flow(reference: np.ndarray, matching: np.ndarray) -> Flow:
    """OpenCV DIS optical flow (medium preset) from the reference to the matching image."""
    started = time.perf_counter()
    solver = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    flow = solver.calc(to_uint8(reference), to_uint8(matching), None)
    return Flow(flow.astype(np.float32), 0, time.perf_counter() - started)


def farneback_flow(reference: np.ndarray, matching: np.ndarray) -> Flow:
    """OpenCV Farnebäck optical flow with the settings of :data:`FARNEBACK`."""
    started = time.perf_counter()
    p = FARNEBACK
    levels = pyramid_levels(reference.shape, p["min_side"], p["max_levels"])
    flow = cv2.calcOpticalFlowFarneback(
        to_uint8(reference), to_uint8(matching), None, p["pyr_scale"], levels, p["winsize"],
        p["iterations"], p["poly_n"], p["poly_sigma"], 0,
    )
    return Flow(flow.astype(np.float32), 0, time.perf_counter() - started)


def _simpleitk(method: str = "simpleitk-demons"):
    try:
        import SimpleITK as sitk
    except ImportError:
        raise MissingExtraError(
            f"method {method} needs SimpleITK: pip install 'jacreg[baselines]'"
        ) from None
    return sitk


def demons_flow(reference: np.ndarray, matching: np.ndarray) -> Flow:
    """Multi-resolution fast symmetric forces demons (SimpleITK), settings :data:`DEMONS`.

    Each level bins the pair by its shrink factor (``BinShrink`` averages, keeping the
    physical frame), runs the demons from the previous level's field resampled onto
    its grid, and smooths the displacement by ``sigma_px`` pixels of that level. With
    unit spacing and zero origin the physical field is the pixel field.
    """
    sitk = _simpleitk()
    started = time.perf_counter()
    p = DEMONS
    fixed_full = sitk.GetImageFromArray(np.asarray(reference, dtype=np.float64))
    moving_full = sitk.GetImageFromArray(np.asarray(matching, dtype=np.float64))
    factors = [f for f in p["factors"] if min(reference.shape) // f >= p["min_side"]] or [1]
    if factors[-1] != 1:
        factors.append(1)
    field = None
    iterations = 0
    for factor in factors:
        fixed = sitk.BinShrink(fixed_full, [factor, factor])
        moving = sitk.BinShrink(moving_full, [factor, factor])
        if field is None:
            field = sitk.Image(fixed.GetSize(), sitk.sitkVectorFloat64, 2)
            field.CopyInformation(fixed)
        else:
            field = sitk.Resample(field, fixed, sitk.Transform(), sitk.sitkLinear, 0.0,
                                  field.GetPixelID(), True)
        solver = sitk.FastSymmetricForcesDemonsRegistrationFilter()
        solver.SetNumberOfIterations(p["iterations"])
        solver.SetSmoothDisplacementField(True)
        solver.SetStandardDeviations(p["sigma_px"] * factor)
        field = solver.Execute(fixed, moving, field)
        iterations += int(solver.GetElapsedIterations())
    out = sitk.GetArrayFromImage(field).astype(np.float32)
    return Flow(out, iterations, time.perf_counter() - started)


def bspline_flow(reference: np.ndarray, matching: np.ndarray) -> Flow:
    """B-spline registration by Mattes mutual information (SimpleITK), settings :data:`BSPLINE`.

    The transform maps points of the fixed image (the reference) into the moving image
    (the matching); sampled on the reference grid by ``TransformToDisplacementField``
    it is the displacement of the module's convention (unit spacing, zero origin).
    Every pixel enters the metric (no random sampling), so two runs give the same field
    up to the rounding of ITK's multi-threaded sums (differences of about 1e-7 px).

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W), float on [0, 1]
        The pair; any intensity relation (MI compares joint histograms).

    Returns
    -------
    Flow
        With ``iterations`` the number of LBFGSB iterations over all levels.

    Raises
    ------
    RunError
        If ITK's registration fails (e.g. the transform maps every sample outside).
    """
    sitk = _simpleitk("simpleitk-bspline")
    started = time.perf_counter()
    p = BSPLINE
    fixed = sitk.GetImageFromArray(np.asarray(reference, dtype=np.float64))
    moving = sitk.GetImageFromArray(np.asarray(matching, dtype=np.float64))
    side = min(reference.shape)
    levels = [(f, s) for f, s in zip(p["factors"], p["sigmas_px"], strict=True)
              if side // f >= p["min_side"]] or [(1, 0.0)]
    cells = max(int(side * p["cells_per_px"]), 1)
    method = sitk.ImageRegistrationMethod()
    # fewer bins on small images: 32 px has 1024 pixels for the joint histogram
    method.SetMetricAsMattesMutualInformation(numberOfHistogramBins=min(p["max_bins"],
                                                                        side // 2))
    method.SetMetricSamplingStrategy(method.NONE)
    method.SetInterpolator(sitk.sitkLinear)
    # a cubic B-spline's displacement is a convex combination of its coefficients, so
    # bounding them bounds how far any point travels
    bound = p["bound"] * side
    method.SetOptimizerAsLBFGSB(gradientConvergenceTolerance=p["gradient_tolerance"],
                                numberOfIterations=p["iterations"],
                                maximumNumberOfCorrections=p["corrections"],
                                maximumNumberOfFunctionEvaluations=p["evaluations"],
                                lowerBound=-bound, upperBound=bound)
    method.SetShrinkFactorsPerLevel([f for f, _ in levels])
    method.SetSmoothingSigmasPerLevel([s for _, s in levels])
    method.SmoothingSigmasAreSpecifiedInPhysicalUnitsOn()
    transform = sitk.BSplineTransformInitializer(fixed, [cells, cells], 3)
    method.SetInitialTransform(transform, inPlace=True)
    iterations = [0]
    method.AddCommand(sitk.sitkIterationEvent,
                      lambda: iterations.__setitem__(0, iterations[0] + 1))
    try:
        result = method.Execute(fixed, moving)
    except RuntimeError as error:  # ITK's exceptions: say which method, keep the reason short
        reason = re.sub(r"^.*?\(0x[0-9a-f]+\):\s*", "", str(error).strip().splitlines()[-1])
        raise RunError(f"method simpleitk-bspline failed: {reason}") from None
    field = sitk.TransformToDisplacementField(result, sitk.sitkVectorFloat64, fixed.GetSize(),
                                              fixed.GetOrigin(), fixed.GetSpacing(),
                                              fixed.GetDirection())
    out = sitk.GetArrayFromImage(field).astype(np.float32)
    return Flow(out, iterations[0], time.perf_counter() - started)


#: Solver of each ``method:`` value other than ``jacobian``.
SOLVERS: dict[str, Callable[[np.ndarray, np.ndarray], Flow]] = {
    "opencv-dis": dis_flow,
    "opencv-farneback": farneback_flow,
    "simpleitk-demons": demons_flow,
    "simpleitk-bspline": bspline_flow,
}


def warp(matching: np.ndarray, field: np.ndarray) -> np.ndarray:
    """``matching`` resampled at ``x + field(x)`` (bilinear, border replicated)."""
    return resample_along(matching, field)


def invert_field(field: np.ndarray, iterations: int = INVERSION_ITERATIONS) -> np.ndarray:
    """Mesh node positions of the forward map: where each matching pixel lands.

    The node of matching pixel ``y`` sits at the reference point ``p`` with
    ``p + field(p) = y``, found by the fixed-point iteration ``p <- y - field(p)``
    (``field`` sampled bilinearly, border replicated); it converges where the
    field's gradient is small (``|grad u| < 1``), i.e. for an invertible smooth map.

    Parameters
    ----------
    field : ndarray, shape (H, W, 2)
        Displacement (dx, dy) in the reference frame.
    iterations : int
        Fixed-point iterations.

    Returns
    -------
    ndarray, shape (H, W, 2), float32
        Node positions (x, y), the ``final`` of a :class:`~jacreg.result.Registration`.
    """
    field = np.ascontiguousarray(field, dtype=np.float32)
    grid = identity_positions(field.shape[:2])
    positions = grid - field
    for _ in range(iterations):
        sampled = cv2.remap(field, positions[..., 0], positions[..., 1],
                            interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        positions = grid - sampled
    return positions


def history_row(iteration: int, det: np.ndarray, mean_step: float,
                near_zero: float) -> dict[str, Any]:
    """One ``sad.csv`` row from a determinant map on the pixel grid."""
    classes = sign_classes(det, near_zero)
    abs_det = np.abs(det)
    return schema_row(
        cycle=0, blur=0, iteration=iteration, total_iteration=iteration,
        sad=float(abs_det.sum()), md=float(np.median(det)), mad=float(np.median(abs_det)),
        cost=float(abs_det.sum()), mean_step=mean_step,
        regions=label_regions(classes)[1], crossings=count_crossings(classes),
        downsample=1,
    )


def register_flow(
    solver: Callable[[np.ndarray, np.ndarray], Flow],
    reference: np.ndarray,
    matching: np.ndarray,
    config: RunConfig,
    *,
    ground_truth: np.ndarray | None = None,
    started: float | None = None,
    callback: Callable | None = None,
    reference_mask: np.ndarray | None = None,
    matching_mask: np.ndarray | None = None,
) -> Registration:
    """Register with the optical-flow ``solver`` (one of :data:`SOLVERS`).

    Parameters
    ----------
    solver : callable
        ``solver(reference, matching) -> Flow``; ``config.method`` names it in the
        metrics and errors.
    reference, matching : ndarray, shape (H, W), float64 on [0, 1]
        The validated raw pair (see the module notes on preprocessing).
    config : RunConfig
        ``config.method`` selects the baseline; the Jacobian sections are not used.
    ground_truth : ndarray, shape (H, W, 2), optional
        Known field; adds the EPE metrics.
    started : float, optional
        ``time.perf_counter()`` at the start of the call, for ``wall_time_s``.
    callback : callable, optional
        Accepted for the methods' common signature; a baseline is one opaque
        solver call and reports no progress.
    reference_mask, matching_mask : ndarray of bool, shape (H, W), optional
        True inside: the solver sees the pair with the outside filled from the
        inside (:func:`jacreg.core.masks.fill_outside`; a baseline has no
        per-pixel forces to restrict), and the metrics are taken inside the
        reference mask.

    Returns
    -------
    Registration
        With no decomposition (``decomposition_first`` is None), one
        :class:`~jacreg.result.CycleSummary` (stop reason = the method's name), and a
        two-row history: the determinant
        map of the pair before (iteration 0) and after (iteration 1) registration.

    Raises
    ------
    MissingExtraError
        For ``simpleitk-demons`` or ``simpleitk-bspline`` without SimpleITK installed.
    RunError
        If the solver's field holds NaN or infinite values.
    """
    started = time.perf_counter() if started is None else started
    flow = solver(fill_outside(reference, reference_mask), fill_outside(matching, matching_mask))
    if not np.isfinite(flow.field).all():
        raise RunError(f"method {config.method} returned a displacement field with NaN or "
                       "infinite values")
    warped = warp(matching, flow.field)
    original = identity_positions(reference.shape)
    final = invert_field(flow.field)
    ref_grad = image_gradient(reference)
    det_initial = determinant_map(ref_grad, image_gradient(matching))
    det_final = determinant_map(ref_grad, image_gradient(warped))
    step = float(np.linalg.norm(final - original, axis=-1).mean())
    near_zero = config.optimize.near_zero
    result = Registration(
        config=config,
        reference=reference,
        matching=matching,
        reference_pre=reference,
        matching_pre=matching,
        original=original,
        final=final,
        cycle_positions=[final],
        cycles=[CycleSummary(0, flow.iterations, config.method, flow.time_s)],
        history=[history_row(0, det_initial, 0.0, near_zero),
                 history_row(1, det_final, step, near_zero)],
        rendering=Rendering(warped=warped, field=flow.field,
                            covered=np.ones(reference.shape, dtype=bool)),
        det_initial=det_initial,
        det_final=det_final,
        warped_by_mesh=False,
        reference_mask=reference_mask,
        matching_mask=matching_mask,
    )
    result.metrics = compute_metrics(
        result,
        sad=(float(np.abs(det_initial).sum()), float(np.abs(det_final).sum())),
        cost=None,
        ground_truth=ground_truth,
        wall_time_s=time.perf_counter() - started,
    )
    result.metrics["optimize_time_s"] = flow.time_s
    return result
