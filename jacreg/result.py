"""The result of a registration and the ``sad.csv`` row schema, defined once.

A leaf module: every method returns a :class:`Registration`, and the writers,
pictures and sweeps read it, so it imports nothing of the methods, the driver,
the reports or the CLI (only the numerical modules it measures with).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ._version import __version__
from .core.mesh import FILL_VALUE, Rendering, fold_fraction, rasterize
from .core.metrics import (
    endpoint_error,
    interior_mask,
    map_jacobian_min,
    mse,
    mutual_information,
    ncc,
)
from .core.modality import edge_agreement
from .core.prealign import resample
from .core.sampling import resample_along
from .errors import JacregWarning

if TYPE_CHECKING:  # types only: the config schema sits above this module
    from .config import RunConfig
    from .core.nullset import Decomposition

#: The columns of ``sad.csv``, in order: one row per iteration of every cycle.
HISTORY_COLUMNS = (
    "cycle", "blur", "iteration", "total_iteration", "sad", "md", "mad", "cost",
    "mean_step", "regions", "crossings", "downsample",
)


def history_row(**values: Any) -> dict[str, Any]:
    """One ``sad.csv`` row, its keys exactly :data:`HISTORY_COLUMNS` (in that order).

    Raises
    ------
    ValueError
        If a column is missing or an unknown one is given: the schema lives here only.
    """
    missing = [c for c in HISTORY_COLUMNS if c not in values]
    unknown = [k for k in values if k not in HISTORY_COLUMNS]
    if missing or unknown:
        raise ValueError(f"sad.csv row: missing {missing}, unknown {unknown}")
    return {column: values[column] for column in HISTORY_COLUMNS}


@dataclass
class CycleSummary:
    """One cycle of the schedule, as reported in ``metrics.json``."""

    blur: int
    iterations: int
    stop_reason: str
    optimize_time_s: float
    downsample: int = 1  # factor f of the cycle's mesh (1: a node per pixel)
    skipped_blurs: list[int] = field(default_factory=list)  # cycles skipped after this one


@dataclass
class Registration:
    """Everything a run produced; the CLI's writers and the Python API share it.

    Attributes
    ----------
    original, final : ndarray, shape (H, W, 2)
        Node positions (x, y) before and after the run.
    cycle_positions : list of ndarray
        Node positions at the end of each cycle. In large runs all but the last
        are read-only memory maps of unlinked temporary files.
    history : list of dict
        One row per iteration (the columns :data:`HISTORY_COLUMNS` of ``sad.csv``).
    rendering : Rendering
        ``warped`` image, dense ``field`` and ``covered`` mask in the reference frame.
    metrics : dict
        The contents of ``metrics.json``.
    warped_by_mesh : bool
        True when ``warped`` was rasterised from the deformed mesh (the Jacobian
        method), False when it was resampled along ``field`` (the baselines);
        :meth:`warp` carries other images the same way.
    prealign_matrix : ndarray, shape (2, 3), optional
        The pre-alignment (``prealign``): reference pixel (x, y, 1) to matching pixel
        (x, y). The mesh positions (``original``, ``final``) are then in the frame of
        the pre-aligned matching image; ``field`` is of the composed map.
    reference_mask, matching_mask : ndarray of bool, shape (H, W), optional
        The masks of the run (True inside; None: no mask or all inside). The
        metrics are computed over the reference mask (:func:`compute_metrics`).
    similarity_used : str, optional
        The intensity term that ran (``ssd``, ``ncc``, ``mi``; ``none`` when off), after
        ``optimize.similarity: auto`` was decided; None for the baselines.
    intensity_mismatch : float, optional
        The figure ``auto`` decided on (:func:`jacreg.core.modality.intensity_mismatch`).
    prealign_kept : str, optional
        The pre-alignment model the guard kept (:func:`jacreg.core.prealign.guarded_estimate`):
        ``"none"`` when nothing was kept or nothing was asked for.
    prealign_contrast_mapped : bool
        True when the pre-alignment was estimated and judged on the matching image mapped
        to the reference's contrast (``prealign_contrast_map``,
        :func:`jacreg.core.modality.contrast_mapped`).
    config_used : RunConfig, optional
        The config as it ran, every ``auto`` decided: ``optimize.similarity`` (the term
        and, on a pair of two contrasts, the keys and blur count it sets),
        ``optimize.step_scale`` (by the mode) and ``prealign`` (the model the guard
        kept). None where a method decides nothing (a baseline without pre-alignment).
    """

    config: RunConfig
    reference: np.ndarray
    matching: np.ndarray
    reference_pre: np.ndarray
    matching_pre: np.ndarray
    original: np.ndarray
    final: np.ndarray
    cycle_positions: list[np.ndarray]
    cycles: list[CycleSummary]
    history: list[dict[str, Any]]
    rendering: Rendering
    det_initial: np.ndarray
    det_final: np.ndarray
    decomposition_first: Decomposition | None = None
    decomposition_last: Decomposition | None = None
    cycle_classes: list[np.ndarray] = field(default_factory=list)
    cycle_crossings: list[np.ndarray] = field(default_factory=list)
    snapshots: list[tuple[int, np.ndarray]] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    warped_by_mesh: bool = True
    prealign_matrix: np.ndarray | None = None
    reference_mask: np.ndarray | None = None
    matching_mask: np.ndarray | None = None
    similarity_used: str | None = None
    intensity_mismatch: float | None = None
    prealign_kept: str | None = None
    prealign_contrast_mapped: bool = False
    config_used: RunConfig | None = None

    @property
    def warped(self) -> np.ndarray:
        """The matching image carried into the reference frame by the final mesh."""
        return self.rendering.warped

    @property
    def field(self) -> np.ndarray:
        """Dense displacement (dx, dy) in the reference frame, for ``cv2.remap``."""
        return self.rendering.field

    def warp(self, image: np.ndarray, order: int = 1) -> np.ndarray:
        """Carry ``image`` of the matching frame into the reference frame.

        Parameters
        ----------
        image : ndarray, shape (H, W) or (H, W, C)
            Any image on the matching image's pixel grid: gray, colour, labels.
        order : {1, 0}
            1: linear, the way :attr:`warped` was made (piecewise linear on the
            mesh triangles for the Jacobian method, bilinear ``cv2.remap`` along
            :attr:`field` for the baselines), so ``warp(matching)`` reproduces
            ``warped``. 0: nearest (``cv2.remap`` along :attr:`field`), for label
            images: the output holds only values of ``image``.

        Returns
        -------
        ndarray, shape of ``image``
            Float images keep their dtype; integer and bool images are rounded,
            clipped to their type's range and cast back. For the Jacobian method
            the pixels no deformed triangle covers are ``0`` (as in ``warped``).
        """
        image = np.asarray(image)
        shape = self.rendering.covered.shape
        if image.shape[:2] != shape or image.ndim not in (2, 3):
            raise ValueError(f"warp() takes an image of shape {shape} or {shape + ('C',)}, "
                             f"not {image.shape}")
        if order not in (0, 1):
            raise ValueError(f"warp() order must be 0 (nearest) or 1 (linear), not {order!r}")
        planes = image.reshape(shape + (-1,)).astype(np.float64)
        out = np.stack([self._warp_plane(planes[..., c], order)
                        for c in range(planes.shape[-1])], axis=-1).reshape(image.shape)
        if self.warped_by_mesh:
            covered = self.rendering.covered
            out[~covered] = FILL_VALUE
        return _cast_like(out, image.dtype)

    def _warp_plane(self, plane: np.ndarray, order: int) -> np.ndarray:
        """One channel carried into the reference frame (float64)."""
        if order == 1 and self.warped_by_mesh:
            if self.prealign_matrix is not None:  # the mesh lives on the pre-aligned image
                plane = resample(plane, self.prealign_matrix)
            return rasterize(self.final, plane, plane.shape)[0]
        return resample_along(plane, self.field, order)


def _cast_like(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``values`` (float64) in ``dtype``: floats as they are, integers rounded and clipped."""
    if np.issubdtype(dtype, np.floating):
        return values.astype(dtype, copy=False)
    if dtype == np.bool_:
        return values >= 0.5
    limits = np.iinfo(dtype)
    return np.clip(np.rint(values), limits.min, limits.max).astype(dtype)


#: The previous name of :class:`Registration`, kept for one release.
RegistrationResult = Registration

#: ``diverged``: the NCC after the run is below the NCC before by more than this.
DIVERGED_NCC = 0.01

#: ``diverged``: the mutual information after the run is below the one before by more than
#: this fraction of it (MI, unlike the NCC, does not depend on the pair's contrasts).
DIVERGED_MI = 0.02

#: ``diverged``: the warped image's edges run along the reference's less than this
#: (:func:`jacreg.core.modality.edge_agreement`) and share fewer of their edges than
#: :data:`EDGES_SHARED`. Measured with the defaults at 32-128 px (``docs/diverged_measure.py``):
#: at least 0.95 on every bundled sample registered to an EPE ratio below 0.3 (Gaussian noise
#: up to 0.05 included), but 0.88-0.92 on 4 of the 36 large-motion pairs in another contrast
#: (``samples/prealign`` photographs with a T2-like or non-monotone remap, which folds some
#: edges and adds others) registered to EPE ratios of 0.01-0.09; at most 0.906 on 21 pairs of
#: unrelated images, whose mutual information the registration still raises (up to 2.5x).
#: This figure alone flagged those 4 runs.
EDGES_ALIGNED = 0.92

#: ``diverged``: with an edge alignment below :data:`EDGES_ALIGNED`, the counterpart share
#: (:func:`jacreg.core.modality.edge_agreement`: of each image's edge energy, the part with a
#: parallel edge in the other, the smaller of the two) is below this. Measured with the
#: defaults (``docs/diverged_measure.py``, 185 runs at 32-128 px: the samples, the 48
#: large-motion pairs, noisy pairs, 21 unrelated pairs, 10 runs made worse by a pinned SSD
#: term): at least 0.604 on the 120 runs of EPE ratio below 0.3 (0.60-0.64 on the four above),
#: at most 0.516 on the unrelated pairs (a warped photograph keeps its texture where the
#: reference is flat), at most 0.55 on the runs made worse (0.41 on the one whose mutual
#: information rose: the two-stain pair with noise 0.05, EPE ratio 1.55), 0.39-0.42 on the
#: two-stain pair itself (EPE ratio 0.71-0.75, flagged before and after). At 256 px (the 17
#: samples, 8 unrelated pairs): at least 0.83 on the samples but the stains (0.35), at most
#: 0.35 on the unrelated pairs.
EDGES_SHARED = 0.56


def edges_unaligned(alignment: float, counterpart: float) -> bool:
    """The edge rule of ``diverged``: edges that neither align nor have counterparts.

    Edges of another contrast may fold or vanish (an alignment below
    :data:`EDGES_ALIGNED`): only edges that also lack a counterpart (a share below
    :data:`EDGES_SHARED`) mark unrelated images. An alignment of NaN beside a share
    (edges in both images, never at one place: the share is 0) is as unaligned as it
    gets; a share of NaN (an image without edges) is not judged.
    """
    return bool((alignment < EDGES_ALIGNED or math.isnan(alignment))
                and counterpart < EDGES_SHARED)


def compute_metrics(
    result: Registration,
    *,
    sad: tuple[float, float] | None,
    cost: tuple[float, float] | None,
    ground_truth: np.ndarray | None,
    wall_time_s: float,
) -> dict[str, Any]:
    """The figures of ``metrics.json`` (see the README for each key).

    With a reference mask (``result.reference_mask``) every image figure and the
    EPE are taken over the pixels inside it only; ``mask_fraction`` is its share
    of the reference's pixels (1 without a mask).
    """
    inside = result.reference_mask
    ref, mat = result.reference, result.matching
    covered = result.rendering.covered
    warped = result.rendering.warped
    if inside is not None:  # only the masked pixels are compared (as elastix's fixed mask)
        ref, mat, warped, covered = ref[inside], mat[inside], warped[inside], covered[inside]
    metrics: dict[str, Any] = {
        "method": result.config.method,
        "mode": result.config.mode,
        "sad_initial": sad[0] if sad else None,
        "sad_final": sad[1] if sad else None,
        "cost_initial": cost[0] if cost else None,
        "cost_final": cost[1] if cost else None,
        "ncc_before": ncc(ref, mat, covered),
        "ncc_after": ncc(ref, warped, covered),
        "mse_before": mse(ref, mat, covered),
        "mse_after": mse(ref, warped, covered),
        "mi_before": mutual_information(ref[covered], mat[covered]),
        "mi_after": mutual_information(ref[covered], warped[covered]),
        # over the whole reference, uncovered pixels as the warped image's 0: a mesh driven
        # off the image loses information, which the covered-only figures hide
        "mi_image_before": mutual_information(ref, mat),
        "mi_image_after": mutual_information(ref, warped),
        "coverage": float(result.rendering.covered.mean()),
        "fold_fraction": fold_fraction(result.final),
        "jacobian_min": map_jacobian_min(result.rendering.field),
        "mean_displacement_px": float(
            np.linalg.norm(result.final - result.original, axis=-1).mean()
        ),
        "iterations": int(sum(c.iterations for c in result.cycles)),
        "cycles": [vars(c) for c in result.cycles],
        "prealign_matrix": (np.eye(2, 3) if result.prealign_matrix is None
                            else result.prealign_matrix).tolist(),
        "prealign_kept": result.prealign_kept or "none",
        "prealign_contrast_mapped": bool(result.prealign_contrast_mapped),
        "wall_time_s": wall_time_s,
        "optimize_time_s": float(sum(c.optimize_time_s for c in result.cycles)),
        "jacreg_version": __version__,
        "mask_fraction": 1.0 if inside is None else float(inside.mean()),
    }
    if result.similarity_used is not None:  # the Jacobian method's, after similarity: auto
        metrics["similarity_used"] = result.similarity_used
    if result.intensity_mismatch is not None:
        metrics["intensity_mismatch"] = result.intensity_mismatch
    # on the whole images (edges need their 2-D neighbourhood), counted over the covered
    # pixels off the mesh's rim (whose rasterised edge is no image edge) inside the mask
    covered_2d = result.rendering.covered
    inner = cv2.erode(covered_2d.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    if inside is not None:
        inner &= inside
    metrics["edge_alignment_before"], metrics["edge_counterpart_before"] = edge_agreement(
        result.reference, result.matching, inside)
    metrics["edge_alignment_after"], metrics["edge_counterpart_after"] = edge_agreement(
        result.reference, result.rendering.warped, inner)
    before, after = metrics["mi_image_before"], metrics["mi_image_after"]
    less_similar = bool(after < (1 - DIVERGED_MI) * before)
    alignment = metrics["edge_alignment_after"]
    unaligned = edges_unaligned(alignment, metrics["edge_counterpart_after"])
    metrics["diverged"] = less_similar or unaligned
    if less_similar:
        reason = ("the registration made the images less similar than not moving (mutual "
                  f"information {before:.2f} -> {after:.2f}); the result is probably not usable: "
                  "compare the settings with the defaults (jacreg validate)")
    elif unaligned:
        reason = ("the registration did not align the images' edges (edge alignment "
                  f"{alignment:.2f}, below {EDGES_ALIGNED}; edges with a "
                  f"counterpart {metrics['edge_counterpart_after']:.2f}, below {EDGES_SHARED}): "
                  "the images may be unrelated, and the result is probably not usable")
    if metrics["diverged"]:
        if result.config.preset == "thesis":
            reason += "; the thesis preset can do this by design"
        warnings.warn(reason, JacregWarning, stacklevel=4)
    if ground_truth is not None:
        truth = np.asarray(ground_truth, dtype=np.float64)
        epe, epe_identity = _endpoint_errors(result.rendering.field, truth, inside)
        metrics.update(
            epe_mean=epe,
            epe_identity=epe_identity,
            epe_ratio=epe / epe_identity if epe_identity > 0 else None,
        )
    return metrics


def _endpoint_errors(field: np.ndarray, truth: np.ndarray, inside: np.ndarray | None
                     ) -> tuple[float, float]:
    """Mean EPE of ``field`` and of the identity over the interior (inside the mask, if any).

    Without a mask :func:`jacreg.core.metrics.endpoint_error`; with one, the
    interior pixels inside the reference mask (all of the mask's pixels if none
    of them is interior).
    """
    if inside is None:
        return endpoint_error(field, truth), endpoint_error(np.zeros_like(truth), truth)
    pixels = interior_mask(truth.shape[:2]) & inside
    if not pixels.any():
        pixels = inside
    error = np.linalg.norm(np.asarray(field, np.float64) - truth, axis=-1)
    return float(error[pixels].mean()), float(np.linalg.norm(truth, axis=-1)[pixels].mean())
