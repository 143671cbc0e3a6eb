"""The Jacobian-nullset method (METHOD sections 1-7) as a registration method.

Runs the multi-scale driver :func:`jacreg.schedule.run_schedule`, carries the
matching image by the final mesh and gathers the :class:`~jacreg.result.Registration`.
"""

from __future__ import annotations

import time

import numpy as np

from ..config import OptimizeConfig, RunConfig
from ..core import kernels
from ..core.couplings import coupling_of
from ..core.mesh import identity_positions, render
from ..core.modality import TWO_CONTRASTS, TWO_CONTRASTS_BLUR, ModalityCheck, check_modality
from ..core.objectives import evaluate
from ..core.settings import settled_step_scale
from ..result import CycleSummary, Registration, compute_metrics, history_row
from ..schedule import Callback, CycleEnd, ScheduleOutcome, run_schedule


def register_jacobian(
    reference: np.ndarray,
    matching: np.ndarray,
    config: RunConfig,
    *,
    ground_truth: np.ndarray | None = None,
    callback: Callback | None = None,
    reference_mask: np.ndarray | None = None,
    matching_mask: np.ndarray | None = None,
) -> Registration:
    """Register ``matching`` onto ``reference`` with the Jacobian-nullset method.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W), float64 on [0, 1]
        The validated pair (:func:`jacreg.io.check_pair`).
    config : RunConfig
        The resolved config.
    ground_truth : ndarray, shape (H, W, 2), optional
        Known field with ``reference(x) = matching(x + u(x))``; adds EPE metrics.
    callback : callable, optional
        Gets the driver's progress :class:`~jacreg.schedule.Event` s.
    reference_mask, matching_mask : ndarray of bool, shape (H, W), optional
        True inside (:mod:`jacreg.core.masks`); the metrics are taken inside the
        reference mask.

    Returns
    -------
    Registration
    """
    started = time.perf_counter()
    chosen, check = resolve_similarity(reference, matching, config, reference_mask,
                                       matching_mask)
    chosen = _settled(chosen)
    outcome = run_schedule(reference, matching, chosen, callback=callback,
                           reference_mask=reference_mask, matching_mask=matching_mask)
    cycles = outcome.cycles
    original = identity_positions(reference.shape)
    final = cycles[-1].positions
    # the objective's figures first, so the fields are freed before the rendering; on the
    # path the run took (the thesis preset's numpy path even with JACREG_KERNELS=1)
    with kernels.permitted(chosen.optimize.compiled):
        sad_start, cost_start = _objective_totals(outcome, original, chosen.optimize)
        sad_end, cost_end = _objective_totals(outcome, final, chosen.optimize)
    outcome.fields = outcome.nodes = None
    rendering = render(matching, final)
    history, snapshots = _history(cycles)
    result = Registration(
        config=config,
        reference=reference,
        matching=matching,
        reference_pre=outcome.preprocessed[0],
        matching_pre=outcome.preprocessed[1],
        original=original,
        final=final,
        cycle_positions=[c.positions for c in cycles],
        cycles=[CycleSummary(c.blur, c.iterations, c.stop_reason, c.optimize_time_s,
                             c.downsample, list(c.skipped))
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
        reference_mask=reference_mask,
        matching_mask=matching_mask,
        similarity_used=similarity_used(chosen.optimize),
        intensity_mismatch=None if check is None else check.mismatch,
        config_used=chosen,
    )
    result.metrics = compute_metrics(
        result,
        sad=(sad_start, sad_end),
        cost=(cost_start, cost_end),
        ground_truth=ground_truth,
        wall_time_s=time.perf_counter() - started,
    )
    return result


def resolve_similarity(reference: np.ndarray, matching: np.ndarray, config: RunConfig,
                       reference_mask: np.ndarray | None = None,
                       matching_mask: np.ndarray | None = None
                       ) -> tuple[RunConfig, ModalityCheck | None]:
    """``config`` with ``optimize.similarity: auto`` decided for this pair.

    On a pair of one contrast (:class:`jacreg.core.modality.ModalityCheck`) auto is
    the SSD term with the configured weight; otherwise the optimize keys of
    :data:`jacreg.core.modality.TWO_CONTRASTS` replace the configured ones (a light
    mutual-information term on the NGF cost, percentile-scaled steps), and the blur
    count becomes :data:`jacreg.core.modality.TWO_CONTRASTS_BLUR` unless the config
    sets ``preprocess.blur.count`` itself. Other values of ``similarity`` come back
    unchanged (check None). With masks only the pixels inside them are judged.
    """
    if config.optimize.similarity != "auto":
        return config, None
    check = check_modality(reference, matching, reference_mask, matching_mask)
    update: dict = {"similarity": "ssd"}
    changed: dict = {}
    if not check.same_contrast:
        update.update(TWO_CONTRASTS)
        blur = config.preprocess.blur
        if "count" not in blur.model_fields_set:  # a blur count of the user's own stays
            changed["preprocess"] = config.preprocess.model_copy(
                update={"blur": blur.model_copy(update={"count": TWO_CONTRASTS_BLUR})})
    changed["optimize"] = config.optimize.model_copy(update=update)
    return config.model_copy(update=changed), check


def _settled(config: RunConfig) -> RunConfig:
    """``config`` with ``optimize.step_scale: auto`` decided by the mode (as the cycles do).

    So that ``config_used`` says what ran (:func:`jacreg.core.settings.settled_step_scale`).
    """
    scale = settled_step_scale(config.optimize.step_scale, coupling_of(config.mode).decoupled)
    if scale == config.optimize.step_scale:
        return config
    return config.model_copy(update={
        "optimize": config.optimize.model_copy(update={"step_scale": scale})})


def similarity_used(optimize: OptimizeConfig) -> str:
    """``metrics.json``'s ``similarity_used``: the intensity term that ran, ``none`` if off."""
    return "none" if optimize.intensity_weight <= 0 else optimize.similarity


def _history(cycles: list[CycleEnd]) -> tuple[list[dict], list[tuple[int, np.ndarray]]]:
    """The ``sad.csv`` rows of every cycle, and the snapshots on the run's iteration count."""
    history, snapshots = [], []
    offset = 0
    for index, cycle in enumerate(cycles):
        for record in cycle.records:
            history.append(history_row(
                cycle=index, blur=cycle.blur, total_iteration=offset + record.iteration,
                downsample=cycle.downsample, **vars(record)))
        snapshots.extend((offset + it, pos) for it, pos in cycle.snapshots)
        offset += cycle.iterations
    return history, snapshots


def _objective_totals(outcome: ScheduleOutcome, positions: np.ndarray,
                      config: OptimizeConfig) -> tuple[float, float]:
    """SAD and total cost of the last cycle's objective with the nodes at ``positions``."""
    ev = evaluate(outcome.fields, outcome.nodes, positions, config)
    return float(np.abs(ev.det).sum()), float(ev.cost.sum())
