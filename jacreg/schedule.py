"""The multi-scale driver (METHOD section 6) and the Python entry point :func:`register`.

The driver knows nothing of the optimizer's insides: it preprocesses the pair
for each blur count of the schedule, hands the cycle solver the fields and the
previous cycle's node positions, and collects what comes back.
"""

from __future__ import annotations

import os
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import __version__
from .config import RunConfig, blur_schedule, core_settings, resolve
from .core.mesh import (
    Rendering,
    fold_fraction,
    full_size_labels,
    full_size_points,
    identity_positions,
    render,
    resample_positions,
)
from .core.metrics import (
    endpoint_error,
    map_jacobian_min,
    mse,
    mutual_information,
    ncc,
)
from .core.nullset import Decomposition, crossing_points, decompose
from .core.objectives import (
    NodeFeatures,
    ReferenceFields,
    evaluate,
    node_features,
    reference_fields,
)
from .core.optimizer import CycleResult, IterationRecord, run_cycle
from .core.preprocess import blur_pair, diffuse_pair
from .core.pyramid import (
    blur_settings,
    downsample,
    information_scale,
    level_factor,
    level_settings,
    level_shape,
    level_stop,
)
from .core.settings import StepSettings
from .errors import ConfigError, JacregWarning
from .io import check_field, check_pair

CycleSolver = Callable[..., CycleResult]


@dataclass
class CycleSummary:
    """One cycle of the schedule, as reported in ``metrics.json``."""

    blur: int
    iterations: int
    stop_reason: str
    optimize_time_s: float
    downsample: int = 1  # factor f of the cycle's mesh (1: a node per pixel)


@dataclass
class CycleEnd:
    """What is kept of each cycle: its end state and its log (big arrays are dropped)."""

    blur: int
    positions: np.ndarray  # (H, W, 2)
    records: list[IterationRecord]
    stop_reason: str
    optimize_time_s: float
    classes: np.ndarray  # (H, W) int8 sign classes at the cycle's end (regions: label_regions)
    crossings: np.ndarray  # (N, 2) boundary nodes at the cycle's end
    snapshots: list[tuple[int, np.ndarray]]
    downsample: int = 1  # the cycle's mesh had a node per f x f pixels

    @property
    def iterations(self) -> int:
        return self.records[-1].iteration if self.records else 0


@dataclass
class ScheduleOutcome:
    """The multi-scale driver's result: every cycle's end, the first and last states."""

    cycles: list[CycleEnd]
    det_initial: np.ndarray
    det_final: np.ndarray
    decomposition_first: Decomposition
    decomposition_last: Decomposition
    preprocessed: tuple[np.ndarray, np.ndarray]  # the last cycle's pair
    fields: Any  # the last cycle's ReferenceFields and NodeFeatures
    nodes: Any


@dataclass
class RegistrationResult:
    """Everything a run produced; the CLI's writers and the Python API share it.

    Attributes
    ----------
    original, final : ndarray, shape (H, W, 2)
        Node positions (x, y) before and after the run.
    cycle_positions : list of ndarray
        Node positions at the end of each cycle. In large runs all but the last
        are read-only memory maps of unlinked temporary files (see :func:`spilled`).
    history : list of dict
        One row per iteration (the columns of ``sad.csv``).
    rendering : Rendering
        ``warped`` image, dense ``field`` and ``covered`` mask in the reference frame.
    metrics : dict
        The contents of ``metrics.json``.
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

    @property
    def warped(self) -> np.ndarray:
        """The matching image carried into the reference frame by the final mesh."""
        return self.rendering.warped

    @property
    def field(self) -> np.ndarray:
        """Dense displacement (dx, dy) in the reference frame, for ``cv2.remap``."""
        return self.rendering.field


def _progress_bar(enabled: bool, cycles: int):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=cycles, desc="jacreg", unit="cycle", leave=False, dynamic_ncols=True)


def cycle_settings(config: RunConfig, blur: int) -> StepSettings:
    """The step settings for one cycle (:func:`jacreg.core.pyramid.blur_settings`)."""
    return blur_settings(core_settings(config).step, blur)


#: Cycle-end positions of at least this many bytes are kept on disk, not in memory.
SPILL_BYTES = 4 << 20


def spilled(array: np.ndarray) -> np.ndarray:
    """``array`` moved to a read-only memory map of an unlinked temporary file.

    A long schedule keeps every cycle's end positions (for ``nodes.npz``); at
    8 bytes per node and cycle they would dominate the memory of a large run.
    On disk they cost no resident memory until read. Small arrays stay as they
    are, and so does any array when the temporary directory cannot take it.
    """
    if array.nbytes < SPILL_BYTES:
        return array
    try:
        handle, name = tempfile.mkstemp(prefix="jacreg-cycle-", suffix=".npy")
    except OSError:
        return array  # no usable temporary directory: keep it in memory
    try:
        with os.fdopen(handle, "wb") as stream:
            np.save(stream, array)
        mapped = np.load(name, mmap_mode="r")
    except OSError:  # disk full or the like: memory is the fallback, the run goes on
        mapped = array
    finally:
        try:
            os.unlink(name)  # POSIX keeps the mapping; elsewhere the file may stay
        except OSError:
            pass
    return mapped


def run_schedule(
    reference: np.ndarray,
    matching: np.ndarray,
    config: RunConfig,
    *,
    solver: CycleSolver = run_cycle,
    progress: bool = False,
) -> ScheduleOutcome:
    """Run the cycles of the blur schedule, each from the previous cycle's positions.

    Each cycle re-preprocesses the pair at its blur count and re-reads the
    nodes' matching gradients; only the end state of each cycle is kept, so
    memory does not grow with the number of cycles. With
    ``multiscale.downsample`` a blurred cycle runs on a coarser mesh
    (:mod:`jacreg.core.pyramid`); what is kept of it is converted to full size.
    """
    schedule = blur_schedule(config)
    core = core_settings(config)
    diffused = diffuse_pair(reference, matching, core.preprocess)
    shape = reference.shape
    positions = None  # node positions on the current level's grid
    ends: list[CycleEnd] = []
    bar = _progress_bar(progress, len(schedule))
    first = None
    try:
        for index, blur in enumerate(schedule):
            pre = blur_pair(*diffused, blur, config.preprocess.blur.apply_to)
            factor = level_factor(blur, shape, core.multiscale)
            level = level_shape(shape, factor)
            settings = level_settings(cycle_settings(config, blur), factor)
            fields = reference_fields(downsample(pre[0], level), settings)
            nodes = node_features(downsample(pre[1], level), settings,
                                  information_scale(settings, factor))
            positions = (identity_positions(level) if positions is None
                         else resample_positions(positions, level))
            if bar is not None:
                size = f" at 1/{factor} size" if factor > 1 else ""
                bar.set_description(f"cycle {index + 1}/{len(schedule)} blur {blur}{size}")

            def tick(record: IterationRecord) -> None:
                if bar is not None and record.iteration % 10 == 0:
                    bar.set_postfix(it=record.iteration, sad=f"{record.sad:.3g}", refresh=False)
                    bar.refresh()

            cycle = solver(
                fields, nodes, positions, settings, level_stop(core.stop, factor), config.mode,
                snapshot_every=config.output.snapshots, on_iteration=tick,
            )
            if first is None:
                first = ((cycle.det_initial, cycle.decomposition_initial) if factor == 1
                         else _full_size_state(pre, identity_positions(shape), config, blur)[2:])
            ends.append(CycleEnd(
                blur, resample_positions(cycle.positions, shape), cycle.records,
                cycle.stop_reason, cycle.optimize_time_s,
                full_size_labels(cycle.decomposition_final.classes, shape),
                full_size_points(crossing_points(cycle.decomposition_final), level, shape),
                [(it, resample_positions(pos, shape)) for it, pos in cycle.snapshots],
                downsample=factor,
            ))
            positions = cycle.positions
            if len(ends) > 1:  # only the newest end is needed in memory
                ends[-2].positions = spilled(ends[-2].positions)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    det_final, last = cycle.det_final, cycle.decomposition_final
    if factor > 1:  # a schedule that ends blurred: the last state and fields at full size
        fields, nodes, det_final, last = _full_size_state(pre, ends[-1].positions, config, blur)
        # the last cycle's classes and crossings as the full-size mesh has them
        ends[-1].classes, ends[-1].crossings = last.classes, crossing_points(last)
    return ScheduleOutcome(
        cycles=ends, det_initial=first[0], det_final=det_final,
        decomposition_first=first[1], decomposition_last=last,
        preprocessed=pre, fields=fields, nodes=nodes,
    )


def _full_size_state(pre: tuple[np.ndarray, np.ndarray], positions: np.ndarray,
                     config: RunConfig, blur: int
                     ) -> tuple[ReferenceFields, NodeFeatures, np.ndarray, Decomposition]:
    """Full-size fields, nodes, determinant and decomposition at ``positions`` (blur ``blur``).

    For the pictures and figures of a cycle that ran downsampled.
    """
    settings = cycle_settings(config, blur)
    fields, nodes = reference_fields(pre[0], settings), node_features(pre[1], settings)
    det = evaluate(fields, nodes, positions, settings).det
    return fields, nodes, det, decompose(det, positions, settings.near_zero)


def _objective_totals(outcome: ScheduleOutcome, positions: np.ndarray,
                      config: StepSettings) -> tuple[float, float]:
    """SAD and total cost of the last cycle's objective with the nodes at ``positions``."""
    ev = evaluate(outcome.fields, outcome.nodes, positions, config)
    return float(np.abs(ev.det).sum()), float(ev.cost.sum())


def register(
    reference: np.ndarray,
    matching: np.ndarray,
    config: RunConfig | dict[str, Any] | None = None,
    *,
    ground_truth: np.ndarray | None = None,
    progress: bool = False,
) -> RegistrationResult:
    """Register ``matching`` onto ``reference`` with the Jacobian-nullset method.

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
        Show a tqdm progress bar on stderr.

    Returns
    -------
    RegistrationResult

    Examples
    --------
    >>> import numpy as np, jacreg
    >>> y, x = np.mgrid[0:32, 0:32]
    >>> ref = np.exp(-((x - 15) ** 2 + (y - 16) ** 2) / 40.0)
    >>> mat = np.exp(-((x - 16) ** 2 + (y - 16) ** 2) / 40.0)
    >>> result = jacreg.register(ref, mat, {"preprocess.blur.count": 4})
    >>> result.warped.shape
    (32, 32)
    """
    if not isinstance(config, RunConfig):
        config = as_config(config)
    started = time.perf_counter()
    reference, matching = check_pair(reference, matching)
    if ground_truth is not None:
        ground_truth = check_field(ground_truth, reference.shape)
    if config.method != "jacobian":
        from .baselines import register_baseline

        return register_baseline(reference, matching, config, ground_truth=ground_truth,
                                 started=started)
    outcome = run_schedule(reference, matching, config, progress=progress)
    cycles = outcome.cycles
    original = identity_positions(reference.shape)
    final = cycles[-1].positions
    # the objective's figures first, so the fields are freed before the rendering
    sad_start, cost_start = _objective_totals(outcome, original, core_settings(config).step)
    sad_end, cost_end = _objective_totals(outcome, final, core_settings(config).step)
    outcome.fields = outcome.nodes = None
    rendering = render(matching, final)
    history = []
    snapshots = []
    offset = 0
    for index, cycle in enumerate(cycles):
        for record in cycle.records:
            row = {"cycle": index, "blur": cycle.blur, "iteration": record.iteration,
                   "total_iteration": offset + record.iteration}
            row.update({k: v for k, v in vars(record).items() if k != "iteration"})
            row["downsample"] = cycle.downsample
            history.append(row)
        snapshots.extend((offset + it, pos) for it, pos in cycle.snapshots)
        offset += cycle.iterations
    result = RegistrationResult(
        config=config,
        reference=reference,
        matching=matching,
        reference_pre=outcome.preprocessed[0],
        matching_pre=outcome.preprocessed[1],
        original=original,
        final=final,
        cycle_positions=[c.positions for c in cycles],
        cycles=[CycleSummary(c.blur, c.iterations, c.stop_reason, c.optimize_time_s,
                             c.downsample)
                for c in cycles],
        history=history,
        rendering=rendering,
        det_initial=outcome.det_initial,
        det_final=outcome.det_final,
        decomposition_first=outcome.decomposition_first,
        decomposition_last=outcome.decomposition_last,
        cycle_classes=[c.classes for c in cycles],
        cycle_crossings=[c.crossings for c in cycles],
        snapshots=snapshots,
    )
    result.metrics = compute_metrics(
        result,
        sad=(sad_start, sad_end),
        cost=(cost_start, cost_end),
        ground_truth=ground_truth,
        wall_time_s=time.perf_counter() - started,
    )
    return result


#: ``diverged``: the NCC after the run is below the NCC before by more than this.
DIVERGED_NCC = 0.01

#: ``diverged``: the mutual information after the run is below the one before by more than
#: this fraction of it (MI, unlike the NCC, does not depend on the pair's contrasts).
DIVERGED_MI = 0.02


def compute_metrics(
    result: RegistrationResult,
    *,
    sad: tuple[float, float] | None,
    cost: tuple[float, float] | None,
    ground_truth: np.ndarray | None,
    wall_time_s: float,
) -> dict[str, Any]:
    """The figures of ``metrics.json`` (see the README for each key)."""
    ref, mat = result.reference, result.matching
    covered = result.rendering.covered
    warped = result.rendering.warped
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
        "coverage": float(covered.mean()),
        "fold_fraction": fold_fraction(result.final),
        "jacobian_min": map_jacobian_min(result.rendering.field),
        "mean_displacement_px": float(
            np.linalg.norm(result.final - result.original, axis=-1).mean()
        ),
        "iterations": int(sum(c.iterations for c in result.cycles)),
        "cycles": [vars(c) for c in result.cycles],
        "wall_time_s": wall_time_s,
        "optimize_time_s": float(sum(c.optimize_time_s for c in result.cycles)),
        "jacreg_version": __version__,
    }
    before, after = metrics["mi_image_before"], metrics["mi_image_after"]
    metrics["diverged"] = bool(after < (1 - DIVERGED_MI) * before)
    if metrics["diverged"]:
        warnings.warn(
            "the registration made the images less similar than not moving (mutual information "
            f"{before:.2f} -> {after:.2f}); the result is "
            "probably not usable: compare the settings with the defaults (jacreg validate)"
            + ("; the thesis preset can do this by design"
               if result.config.preset == "thesis" else ""),
            JacregWarning, stacklevel=3)
    if ground_truth is not None:
        truth = np.asarray(ground_truth, dtype=np.float64)
        epe = endpoint_error(result.rendering.field, truth)
        epe_identity = endpoint_error(np.zeros_like(truth), truth)
        metrics.update(
            epe_mean=epe,
            epe_identity=epe_identity,
            epe_ratio=epe / epe_identity if epe_identity > 0 else None,
        )
    return metrics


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
