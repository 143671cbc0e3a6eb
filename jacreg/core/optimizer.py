"""One optimization cycle at a fixed blur count (METHOD sections 3 and 5).

All functions work on whole ``(H, W)`` / ``(H, W, 2)`` arrays: there is no
Python loop over nodes, only over the eight neighbour directions and over
bands of rows (:func:`jacreg.core.sampling.row_bands`). The step is bound by memory
bandwidth, not arithmetic, so the stages that make many temporaries (the RK4
stages, the neighbour term, the triangle areas) run band by band, each band's
temporaries small enough to stay in the core's cache, and 2-vectors are
complex numbers ``x + iy`` so that a vector operation is one pass over
contiguous memory.

    p_k(t+1) = p_k(t) + v_k(t)
    v_k(t)   = g_k(t) + lambda * r_k(t)
    g_k(t)   = w_d * h * RK4_k(p_k(t))
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..errors import RunError
from . import kernels
from .couplings import coupling_of
from .mesh import clip_near_identity, fold_guard, shift_by_identity
from .nullset import Decomposition, count_crossings, decompose
from .nullset import count_regions as region_count
from .objectives import (
    Evaluation,
    NodeFeatures,
    ReferenceFields,
    compiled_applies,
    evaluate,
    evaluate_rows,
    kernel_arguments,
    kernel_settings,
)
from .regularizers import clip_inside, regularizer_of, smooth_field
from .sampling import as_complex, as_vectors, row_bands
from .settings import StepSettings, StopSettings, settled_step_scale


def damping_weight(cost: np.ndarray, d_ref: float) -> np.ndarray:
    """Determinant damping ``w_d = min(|d| / d_ref, 1)`` (1 everywhere when ``d_ref = 0``)."""
    d_ref = np.float32(d_ref)  # a positive d_ref below float32's range is 0 here
    if d_ref <= 0:
        return np.ones_like(cost)
    return np.minimum(cost / d_ref, np.float32(1.0))


def strength_weight(strength: np.ndarray, active: np.ndarray, percentile: float) -> np.ndarray:
    """Step factor ``min(|grad c_k| / P, 1)`` of ``optimize.step_scale: percentile``.

    ``P`` is the ``percentile`` of ``|grad c|`` over the ``active`` nodes (bool (H, W):
    those that take an own step), so that nodes on the strongest edges move ``h`` and a
    node whose cost barely changes under motion (noise, a plateau) moves proportionally
    less, instead of one unit step whatever its gradient. All ones when no active node
    has a gradient (nothing to compare with).
    """
    values = strength[active]
    values = values[values > 0]
    if values.size == 0:
        return np.ones_like(strength)
    scale = percentile_of(values, percentile)
    if not scale > 0:
        return np.ones_like(strength)
    return np.minimum(strength / scale, np.float32(1.0))


def percentile_of(values: np.ndarray, percentile: float) -> np.float32:
    """``np.percentile(values, percentile)`` (linear), to float32 rounding, from one partition.

    The two order statistics around the virtual index ``(n - 1) q / 100`` are the
    partition's element there and the smallest above it (NumPy partitions around
    both, and its general quantile machinery cost 0.86 ms per call on 65 536 random
    values against 0.10 ms here; one call per iteration: a default 256 / 512 px run
    took 1.077 / 2.66 s before and 1.071 / 2.57 s after, within the noise).
    ``values`` is 1-D and not empty.
    """
    index = (values.size - 1) * (float(percentile) / 100.0)
    below = min(int(np.floor(index)), values.size - 1)
    part = np.partition(values, below)
    lower = np.float64(part[below])
    upper = np.float64(part[below + 1:].min()) if below + 1 < values.size else lower
    fraction = index - below
    return np.float32(lower + (upper - lower) * fraction)


def gradient_step(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    current: Evaluation,
    config: StepSettings,
    lengths: np.ndarray | None = None,
) -> np.ndarray:
    """Each node's own step ``g = w_d * h * RK4(p)`` of the unit descent field.

    One step of the normalised direction field, so that ``h`` is a length in
    pixels, by ``config.integrator`` (:data:`INTEGRATORS`): classical
    Runge–Kutta-4 (the default; METHOD section 3), Heun's method (two
    evaluations) or Euler's (one: the current direction). ``current`` is the
    evaluation at ``positions`` (the first stage ``k1``), passed in because the
    caller has it already. ``lengths`` (H, W) gives each node its own ``h``
    (adaptive steps); default ``config.step`` for all. With ``config.step_scale``
    ``percentile`` the weight also has the factor of :func:`strength_weight`.
    """
    shape = positions.shape[:2]
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    weight = damping_weight(current.cost, config.damping)
    if current.free is not None:
        weight[current.free] = 0.0
    if nodes.passive is not None:  # outside the matching mask: no data force (core.masks)
        weight[nodes.passive] = 0.0
    # "auto" here (a call outside a cycle, which settles it by mode): the global mode's choice
    if config.step_scale in ("percentile", "auto") and current.strength is not None:
        weight *= strength_weight(current.strength, weight > 0, config.step_percentile)
    integrator = config.integrator
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; one of {', '.join(INTEGRATORS)}")
    if integrator != "rk4":
        return _low_order_step(fields, nodes, positions, current, config, lengths, weight,
                               integrator)
    weight *= np.float32(1.0 / 6.0)
    step = np.empty((*shape, 2), dtype=np.float32)
    code, intensity, plateau = kernel_settings(config)
    if compiled_applies(nodes, config, shape[0] * shape[1]):  # four evaluations fused per node
        uniform = lengths is None
        per_node = weight if uniform else np.ascontiguousarray(lengths, dtype=np.float32)
        kernels.rk4_kernel(*kernel_arguments(fields, nodes, config), positions.reshape(-1),
                           np.ascontiguousarray(current.direction, np.float32).reshape(-1),
                           weight.reshape(-1), per_node.reshape(-1), uniform,
                           np.float32(config.step), code, intensity, plateau, step.reshape(-1))
        return step
    # RK4 of one node needs only that node's data: run it band by band, so that the
    # stages' temporaries stay in cache and never exist for the whole mesh at once
    for rows in row_bands(shape):
        h = np.float32(config.step) if lengths is None else lengths[rows]
        start = as_complex(positions[rows])
        k1 = as_complex(np.ascontiguousarray(current.direction[rows], dtype=np.float32))
        stage = (fields, nodes, rows, start, config)
        k2 = _stage_direction(*stage, k1, h / np.float32(2.0))
        k3 = _stage_direction(*stage, k2, h / np.float32(2.0))
        rk4 = np.add(k2, k3, out=k2)  # (k1 + 2 k2 + 2 k3 + k4) / 6, in place
        rk4 *= np.float32(2.0)
        rk4 += k1
        rk4 += _stage_direction(*stage, k3, h)
        rk4 *= weight[rows] * h
        step[rows] = as_vectors(rk4)
    return step


#: ``optimize.integrator``: the step's scheme, and the direction evaluations it takes per
#: iteration besides the current one (which the cycle has already).
INTEGRATORS = {"rk4": 3, "heun": 1, "euler": 0}


def _low_order_step(fields, nodes, positions, current, config, lengths, weight, integrator):
    """:func:`gradient_step` by Euler (``w_d h k1``) or Heun (``w_d h (k1 + k2) / 2``).

    Heun's ``k2`` is the unit direction at ``p + h k1``; ``weight`` is ``w_d``
    (0 on free nodes). The numpy path only (the kernels fuse RK4's stages).
    """
    shape = positions.shape[:2]
    step = np.empty((*shape, 2), dtype=np.float32)
    for rows in row_bands(shape):
        h = np.float32(config.step) if lengths is None else lengths[rows]
        k1 = as_complex(np.ascontiguousarray(current.direction[rows], dtype=np.float32))
        if integrator == "heun":
            start = as_complex(positions[rows])
            combined = _stage_direction(fields, nodes, rows, start, config, k1, h)
            combined += k1
            combined *= np.float32(0.5)
        else:
            combined = k1.copy()
        combined *= weight[rows] * h
        step[rows] = as_vectors(combined)
    return step


def _stage_direction(fields, nodes, rows, start, config, direction, length) -> np.ndarray:
    """Unit direction (complex) of the nodes of ``rows`` at ``start + length * direction``."""
    probe = direction * length
    probe += start
    return evaluate_rows(fields, nodes, rows, as_vectors(probe), config,
                         direction_only=True).direction


#: Adaptive steps: shrink a node's h by this when its step reverses, grow it while it does not.
STEP_SHRINK, STEP_GROW = np.float32(0.5), np.float32(1.2)


def adapt_lengths(lengths: np.ndarray, step: np.ndarray, previous: np.ndarray,
                  h_max: float) -> np.ndarray:
    """Per-node step lengths, Rprop-style: halve where the step reversed, else grow to ``h_max``.

    A node that oscillates around its optimum (the thesis's "restless" mesh)
    takes ever shorter steps; one still travelling keeps the full length.
    """
    turn = (as_complex(step) * np.conjugate(as_complex(previous))).real  # step . previous
    grown = np.minimum(lengths * STEP_GROW, np.float32(h_max))
    return np.where(turn < 0, lengths * STEP_SHRINK, np.where(turn > 0, grown, lengths))


# ---------------------------------------------------------------------------
# the cycle loop


@dataclass
class IterationRecord:
    """Logged figures of one iteration (one row of ``sad.csv``)."""

    iteration: int
    sad: float
    md: float
    mad: float
    cost: float
    mean_step: float
    regions: int
    crossings: int


@dataclass
class CycleResult:
    """What one cycle at a fixed blur count produced."""

    positions: np.ndarray
    records: list[IterationRecord]
    stop_reason: str
    det_initial: np.ndarray
    det_final: np.ndarray
    decomposition_initial: Decomposition
    decomposition_final: Decomposition
    snapshots: list[tuple[int, np.ndarray]] = field(default_factory=list)
    optimize_time_s: float = 0.0

    @property
    def iterations(self) -> int:
        """Iterations carried out (the row at iteration 0 is the starting state)."""
        return self.records[-1].iteration if self.records else 0


#: ``stop.net_tol``: iterations over which the nodes' net motion is measured. Even, so that a
#: node stepping back and forth between two points comes back exactly.
NET_WINDOW = 6


class NetMotion:
    """How far the nodes got over the last window of iterations, against how far they stepped.

    Every :data:`NET_WINDOW` iterations, the mean over nodes of the net motion
    ``|p_t - p_{t-k}|`` and the mean path length travelled in between (the sum
    of the iterations' mean ``|v|``). A node stepping ``h w_d`` forth and back
    every iteration (the full-size cycles once their cost has bottomed out)
    has a long path and no net motion, so mean ``|v|`` never falls under
    ``tol`` while the net motion does. One copy of the positions and one pass
    over the nodes per window, no loop over nodes.
    """

    def __init__(self, positions: np.ndarray, window: int = NET_WINDOW) -> None:
        self.window = window
        self.anchor = np.array(positions, dtype=np.float32, copy=True)
        self.path = 0.0
        self.steps = 0

    def update(self, positions: np.ndarray, mean_step: float) -> tuple[float, float] | None:
        """Feed one iteration's positions and mean |v|.

        Returns
        -------
        (net, path) : tuple of float, or None
            At a window's end, the mean net motion of the nodes over the window
            and their mean path length (px); None inside a window.
        """
        self.path += mean_step
        self.steps += 1
        if self.steps < self.window:
            return None
        net = np.subtract(positions, self.anchor, dtype=np.float32)
        net_mean = float(np.mean(np.abs(as_complex(net)), dtype=np.float64))
        path = self.path
        self.anchor[...] = positions  # the next window starts here (one copy, reused)
        self.path, self.steps = 0.0, 0
        return net_mean, path


class SadOscillation:
    """The thesis's "confidential check" (METHOD section 5).

    Counts iterations whose total cost rises above the previous iteration's and
    reports a stop once the count exceeds ``patience``. With ``stall`` (> 0) a
    cycle also stops after that many iterations without a new lowest cost: the
    cycle no longer gains anything (the full-size cycles of a default run reach
    their lowest cost within a few iterations, then oscillate until the rises
    add up to ``patience``). With ``net_tol`` (> 0) and the positions given
    to :meth:`update`, a cycle stops when the nodes' mean net motion over a
    window of iterations (:class:`NetMotion`), per iteration, falls under
    ``net_tol`` px: ``tol`` for a mesh whose nodes go back and forth in place.
    Unlike the cost, that does not fire while the nodes are still travelling.
    """

    def __init__(self, stop: StopSettings, initial_cost: float,
                 positions: np.ndarray | None = None) -> None:
        self.stop = stop
        self.previous = initial_cost
        self.rises = 0
        self.best = initial_cost
        self.best_iteration = 0
        self.motion = NetMotion(positions) if stop.net_tol > 0 and positions is not None else None

    def update(self, iteration: int, cost: float, mean_step: float,
               positions: np.ndarray | None = None) -> str | None:
        """Feed one iteration; return the stop reason, or None to go on.

        ``positions`` (H, W, 2), the nodes after this iteration, feed the
        ``net_tol`` rule (ignored when it is off).
        """
        if cost > self.previous:
            self.rises += 1
        self.previous = cost
        if cost < self.best:
            self.best, self.best_iteration = cost, iteration
        if self.rises > self.stop.patience:
            return "sad-oscillation"
        stall = self.stop.stall
        if stall and iteration - self.best_iteration >= stall:
            return "stalled"
        if self.motion is not None and positions is not None:
            motion = self.motion.update(positions, mean_step)
            if motion is not None and motion[0] < self.stop.net_tol * self.motion.window:
                return "no-net-motion"
        if mean_step < self.stop.tol:
            return "converged"
        if iteration >= self.stop.max_iterations:
            return "max-iterations"
        return None


#: :func:`median_of` sets the zeros aside from this share of zeros up.
ZERO_BLOCK_SHARE = 0.25


def median_of(values: np.ndarray) -> float:
    """``float(np.median(values))``, the same value, from one partition instead of two.

    NumPy's median of an even count partitions around both middle elements; one
    partition around the upper one and the maximum of the part below give the
    same pair, averaged as NumPy does (in the array's dtype). The two medians of
    every iteration's record (MD and MAD) took 8x longer by ``np.median``. Where
    a quarter or more of the values are zeros (:data:`ZERO_BLOCK_SHARE`: the
    determinant on every flat pixel, 90 % of the 512 px phantom), partitioning
    them is slow (7 ms per median against 1 ms for as many distinct values):
    :func:`_middle_pair` partitions only the side of the zeros the median lies on.
    """
    flat = np.ravel(values)
    if flat.size == 0:
        return float(np.median(flat))
    if np.isnan(flat).any():  # NaN sorts last: NumPy's median is then NaN
        return float("nan")
    half = flat.size // 2
    nonzero = int(np.count_nonzero(flat))
    if flat.size - nonzero >= ZERO_BLOCK_SHARE * flat.size:
        lower, upper = _middle_pair(flat, half, nonzero)
    else:
        part = np.partition(flat, half)
        upper = part[half]
        lower = part[:half].max() if half else upper
    if flat.size % 2:
        return float(upper)
    return float(np.mean(np.array([lower, upper], dtype=flat.dtype)))


def _middle_pair(flat: np.ndarray, rank: int, nonzero: int) -> tuple:
    """The ``rank - 1``-th and ``rank``-th smallest of ``flat`` (1-D, no NaN; rank 0: twice).

    Sorted, ``flat`` is its negatives, then its zeros, then its positives: a rank
    in the middle block is 0, one on either side is partitioned out of that side.
    ``nonzero`` is the count of nonzero values (the caller has it).
    """
    zero = flat.dtype.type(0)
    if rank == 0:
        smallest = flat.min()
        return smallest, smallest
    negative = flat < 0
    below = int(np.count_nonzero(negative))
    zeros = flat.size - nonzero
    if rank < below:  # both among the negatives (rank - 1 >= 0)
        part = np.partition(flat[negative], rank)
        return part[:rank].max(), part[rank]
    if rank < below + zeros:  # the upper one a zero; the lower one a zero or the top negative
        return (zero if rank > below else flat[negative].max()), zero
    local = rank - below - zeros
    part = np.partition(flat[flat > 0], local)
    if local:
        return part[:local].max(), part[local]
    return (zero if zeros else flat[negative].max()), part[local]


def _record(iteration: int, ev: Evaluation, mean_step: float, classes: np.ndarray,
            with_regions: bool) -> IterationRecord:
    regions = region_count(classes) if with_regions else 0
    abs_det = np.abs(ev.det)
    # the compiled evaluation has summed |det| and the cost already (jacreg.core.kernels)
    sad = ev.sad if ev.sad is not None else float(abs_det.sum(dtype=np.float64))
    cost = ev.total_cost if ev.total_cost is not None else float(ev.cost.sum(dtype=np.float64))
    return IterationRecord(
        iteration=iteration,
        sad=sad,
        md=median_of(ev.det),
        mad=median_of(abs_det),
        cost=cost,
        mean_step=mean_step,
        regions=regions,
        crossings=count_crossings(classes),
    )


def _non_finite_message(iteration: int, velocity: np.ndarray) -> str:
    """The one-line reason for stopping a run whose node positions became NaN or infinite."""
    bad = int(np.count_nonzero(~np.isfinite(velocity).all(axis=-1)))
    return (f"the node positions became non-finite (NaN or infinite) at iteration "
            f"{iteration} of a cycle, at {bad} node(s); lower optimize.intensity_weight, "
            "optimize.regularization.weight or optimize.step")


def kernels_as_configured(function):
    """``function(fields, nodes, positions, config, ...)`` with the kernels that ``config`` permits.

    ``config.compiled`` (``optimize.compiled``) off keeps every evaluation of the
    call on the numpy path (:func:`jacreg.core.kernels.permitted`).
    """
    @functools.wraps(function)
    def run(fields, nodes, positions, config, *args, **kwargs):
        with kernels.permitted(getattr(config, "compiled", True)):
            return function(fields, nodes, positions, config, *args, **kwargs)

    return run


@kernels_as_configured
def run_cycle(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    config: StepSettings,
    stop: StopSettings,
    mode: str = "global",
    *,
    snapshot_every: int = 0,
    on_iteration: Callable[[IterationRecord], None] | None = None,
    count_regions: bool = True,
) -> CycleResult:
    """Move the nodes until the stopping rule fires (one multi-scale cycle).

    Parameters
    ----------
    fields, nodes :
        The preprocessed reference's fields and the nodes' matching features.
    positions : ndarray, shape (H, W, 2)
        Start positions (x, y); velocity starts at zero.
    config, stop : StepSettings, StopSettings
        The step and the stopping rule (config sections ``optimize`` and ``stop``).
    mode : {'global', 'local-rigid', 'local-non-rigid'}
        Regularization over the whole mesh, or decoupled along the nullset
        (frozen at the cycle start, or recomputed every iteration); a key of
        :data:`jacreg.core.couplings.COUPLINGS`.
    snapshot_every : int
        Keep a copy of the positions every N iterations (0: none).
    on_iteration : callable, optional
        Called with each :class:`IterationRecord` (progress bars, logging).

    Returns
    -------
    CycleResult
    """
    import time

    positions = positions.astype(np.float32, copy=True)
    coupling = coupling_of(mode)
    config = StepSettings.coerce(config)
    config = dataclasses.replace(
        config, step_scale=settled_step_scale(config.step_scale, coupling.decoupled))
    current = evaluate(fields, nodes, positions, config)
    decomposition = decompose(current.det, positions, config.near_zero)
    first = decomposition
    records = [_record(0, current, 0.0, decomposition.classes, count_regions)]
    snapshots = [(0, positions.copy())] if snapshot_every else []
    rule = SadOscillation(stop, records[0].cost, positions)
    det_initial = current.det  # evaluations are new arrays: a reference stays frozen
    started = time.perf_counter()
    iteration = 0
    reason = "max-iterations"
    lengths = None
    if config.adaptive_step:
        lengths = np.full(positions.shape[:2], config.step, np.float32)
    previous = None
    classes = decomposition.classes
    while True:
        iteration += 1
        decomposition = coupling.iteration_decomposition(
            decomposition, iteration, current, positions, classes, config.near_zero)
        step = gradient_step(fields, nodes, positions, current, config, lengths)
        if lengths is not None:
            if previous is not None:
                lengths = adapt_lengths(lengths, step, previous, config.step)
            previous = step
        velocity = node_velocity(fields, nodes, positions, current, config,
                                 decomposition if coupling.decoupled else None, step=step)
        positions = positions + velocity
        current = evaluate(fields, nodes, positions, config)
        mean_step = float(np.mean(np.abs(as_complex(velocity)), dtype=np.float64))
        if not np.isfinite(mean_step):  # one NaN or inf node makes the mean non-finite
            raise RunError(_non_finite_message(iteration, velocity))
        classes = coupling.classes_after(current, decomposition, config.near_zero)
        record = _record(iteration, current, mean_step, classes, count_regions)
        records.append(record)
        if on_iteration is not None:
            on_iteration(record)
        if snapshot_every and iteration % snapshot_every == 0:
            snapshots.append((iteration, positions.copy()))
        verdict = rule.update(iteration, record.cost, mean_step, positions)
        if verdict is not None:
            reason = verdict
            break
    elapsed = time.perf_counter() - started
    final = coupling.final_decomposition(current, positions, classes, decomposition,
                                         config.near_zero)
    return CycleResult(
        positions=positions,
        records=records,
        stop_reason=reason,
        det_initial=det_initial,
        det_final=current.det.copy(),
        decomposition_initial=first,
        decomposition_final=final,
        snapshots=snapshots,
        optimize_time_s=elapsed,
    )


def node_velocity(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    current: Evaluation,
    config: StepSettings,
    decomposition: Decomposition | None,
    step: np.ndarray | None = None,
) -> np.ndarray:
    """The velocity ``v = g + lambda r`` of every node for one iteration.

    Then, as configured: Gaussian smoothing of the velocity (fluid) and of the
    resulting displacement (elastic); nodes are kept near the image (``keep_inside``);
    the fold guard. ``decomposition`` is None in global mode; otherwise neighbours across
    the nullset are decoupled.
    ``step`` is the nodes' own steps ``g`` if the caller computed them already.
    """
    reg = config.regularization
    if step is None:
        step = gradient_step(fields, nodes, positions, current, config)
    regularizer = regularizer_of(config)
    if reg.weight > 0 and regularizer.couples:
        velocity = regularizer.term(step, positions, current, nodes, config, decomposition)
        velocity *= np.float32(reg.weight)
        velocity += step
    else:
        velocity = step.copy()  # the caller may keep ``step``; the rest works in place
    classes = decomposition.classes if decomposition is not None else None
    velocity = smooth_field(velocity, reg.fluid_sigma, classes)
    if reg.elastic_sigma > 0:
        velocity += positions
        shift_by_identity(velocity, -1)  # the displacement the step leads to, smoothed
        target = smooth_field(velocity, reg.elastic_sigma, classes)
        shift_by_identity(target, 1)
    else:
        target = np.add(velocity, positions, out=velocity)
    if config.keep_inside:
        target = clip_inside(target)
    if config.max_displacement > 0:
        target = clip_near_identity(target, config.max_displacement)
    velocity = np.subtract(target, positions, out=target)
    if config.fold_guard:
        velocity = fold_guard(positions, velocity)
    return velocity
