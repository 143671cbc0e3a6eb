"""The multi-scale driver (METHOD section 6).

The driver knows nothing of the optimizer's insides: it preprocesses the pair
for each blur count of the schedule, hands the cycle solver the fields and the
previous cycle's node positions, and collects what comes back. It reports its
progress as :class:`Event` s to a callback and draws nothing itself (the CLI
attaches its progress bar to the callback, :mod:`jacreg._progress`).
"""

from __future__ import annotations

import enum
import functools
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from .config import RunConfig, blur_schedule, core_settings
from .core import kernels
from .core.masks import fill_outside, level_mask
from .core.mesh import (
    full_size_labels,
    full_size_points,
    identity_positions,
    resample_positions,
)
from .core.nullset import Decomposition, crossing_points, decompose
from .core.objectives import (
    NodeFeatures,
    ReferenceFields,
    evaluate,
    node_features,
    reference_fields,
)
from .core.optimizer import NET_WINDOW, CycleResult, IterationRecord, run_cycle
from .core.preprocess import diffuse_pair, gaussian_blur
from .core.pyramid import (
    blur_settings,
    downsample,
    information_scale,
    level_blur,
    level_factor,
    level_settings,
    level_shape,
    level_step_gain,
    level_stop,
    side_settings,
)
from .core.settings import StepSettings

CycleSolver = Callable[..., CycleResult]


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
    skipped: list[int] = field(default_factory=list)  # blurs of the cycles skipped after it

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


class Stage(enum.Enum):
    """The moments the driver reports to its callback."""

    CYCLE_START = "cycle start"
    ITERATION_END = "iteration end"
    CYCLE_END = "cycle end"
    CYCLE_SKIPPED = "cycle skipped"


@dataclass(frozen=True)
class Event:
    """One progress report of :func:`run_schedule`.

    Attributes
    ----------
    stage : Stage
        What just happened.
    cycle : int
        Index of the cycle (0-based) among ``cycles``.
    cycles : int
        Cycles in the blur schedule.
    blur : int
        The cycle's blur count.
    factor : int
        The cycle's downsampling factor (1: a node per pixel).
    record : IterationRecord or None
        The iteration's logged figures (``ITERATION_END`` only).
    """

    stage: Stage
    cycle: int
    cycles: int
    blur: int
    factor: int
    record: IterationRecord | None = None


#: What :func:`run_schedule` calls with each :class:`Event`.
Callback = Callable[[Event], None]


def cycle_settings(config: RunConfig, blur: int,
                   shape: tuple[int, int] | None = None) -> StepSettings:
    """The step settings for one cycle (:func:`jacreg.core.pyramid.blur_settings`).

    With the image's ``shape`` the sigmas first grow with its side
    (:func:`jacreg.core.pyramid.side_settings`).
    """
    step = core_settings(config).step
    if shape is not None:
        step = side_settings(step, shape)
    return blur_settings(step, blur)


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
    callback: Callback | None = None,
    reference_mask: np.ndarray | None = None,
    matching_mask: np.ndarray | None = None,
) -> ScheduleOutcome:
    """Run the cycles of the blur schedule, each from the previous cycle's positions.

    Each cycle re-preprocesses the pair at its blur count and re-reads the
    nodes' matching gradients; only the end state of each cycle is kept, so
    memory does not grow with the number of cycles. With
    ``multiscale.downsample`` a blurred cycle runs on a coarser mesh
    (:mod:`jacreg.core.pyramid`); what is kept of it is converted to full size.
    ``callback`` gets an :class:`Event` at each cycle's start and end and
    after every iteration. ``reference_mask`` and ``matching_mask`` (bool (H, W),
    True inside, or None) keep what lies outside them from the result
    (:mod:`jacreg.core.masks`): the outside pixels are filled from the inside
    before any preprocessing, and each level's fields see the level's masks.
    """
    with kernels.permitted(config.optimize.compiled):  # outside the cycles too (the last state)
        return _run_schedule(reference, matching, config, solver, callback, reference_mask,
                             matching_mask)


def _run_schedule(reference, matching, config, solver, callback, reference_mask,
                  matching_mask) -> ScheduleOutcome:
    """:func:`run_schedule`, with the kernels as the run's ``optimize.compiled`` permits."""
    schedule = blur_schedule(config)
    core = core_settings(config)
    masks = (reference_mask, matching_mask)
    reference, matching = fill_outside(reference, masks[0]), fill_outside(matching, masks[1])
    diffused = diffuse_pair(reference, matching, core.preprocess)
    shape = reference.shape
    positions = None  # node positions on the current level's grid
    ends: list[CycleEnd] = []
    first = None
    quiet = 0  # consecutive quiet cycles (:func:`quiet_cycle`) on the current level
    quiet_level = None  # the factor of the level those quiet cycles ran on
    pairs = CyclePairs(diffused, config.preprocess.blur.apply_to,
                       core.multiscale.blur_on_level)
    for index, blur in enumerate(schedule):
        factor = level_factor(blur, shape, core.multiscale)
        needed = QUIET_CYCLES if quiet_level == 1 else QUIET_LEVEL_CYCLES
        if quiet >= needed and index < len(schedule) - 1 and skip_ahead(quiet_level, factor):
            ends[-1].skipped.append(blur)  # the mesh no longer moves: on to the next level
            _reporter(callback, index, len(schedule), blur, factor)(Stage.CYCLE_SKIPPED)
            continue
        later = max(schedule[index + 1:], default=0)  # what the next cycles may still need
        level = level_shape(shape, factor)
        pre, small = pairs.cycle(blur, later, factor, level)
        settings = level_settings(cycle_settings(config, blur, shape), factor)
        if core.multiscale.scale_step:
            settings = replace(settings, step=settings.step * level_step_gain(shape, factor))
        fields = reference_fields(small[0], settings, level_mask(masks[0], level))
        nodes = node_features(small[1], settings,
                              information_scale(settings, factor), level_mask(masks[1], level))
        positions = (identity_positions(level) if positions is None
                     else resample_positions(positions, level))
        report = _reporter(callback, index, len(schedule), blur, factor)
        report(Stage.CYCLE_START)
        cycle = solver(
            fields, nodes, positions, settings, level_stop(core.stop, factor), config.mode,
            snapshot_every=config.output.snapshots,
            on_iteration=functools.partial(report, Stage.ITERATION_END),
        )
        if first is None:
            first = ((cycle.det_initial, cycle.decomposition_initial) if factor == 1
                     else _full_size_state(pairs.picture(pre, blur), identity_positions(shape),
                                           config, blur, masks)[2:])
        ends.append(CycleEnd(
            blur, resample_positions(cycle.positions, shape), cycle.records,
            cycle.stop_reason, cycle.optimize_time_s,
            full_size_labels(cycle.decomposition_final.classes, shape),
            full_size_points(crossing_points(cycle.decomposition_final), level, shape),
            [(it, resample_positions(pos, shape)) for it, pos in cycle.snapshots],
            downsample=factor,
        ))
        positions = cycle.positions
        if factor != quiet_level:  # a new level: its quiet cycles count from zero
            quiet, quiet_level = 0, factor
        quiet = quiet + 1 if quiet_cycle(cycle, factor, core.multiscale.skip_quiet,
                                         core.multiscale.skip_quiet_levels) else 0
        if len(ends) > 1:  # only the newest end is needed in memory
            ends[-2].positions = spilled(ends[-2].positions)
        report(Stage.CYCLE_END)
    det_final, last = cycle.det_final, cycle.decomposition_final
    if factor > 1:  # a schedule that ends blurred: the last state and fields at full size
        pre = pre if pre is not None else pairs.full_size(blur, 0)
        fields, nodes, det_final, last = _full_size_state(pre, ends[-1].positions, config, blur,
                                                          masks)
        # the last cycle's classes and crossings as the full-size mesh has them
        ends[-1].classes, ends[-1].crossings = last.classes, crossing_points(last)
    return ScheduleOutcome(
        cycles=ends, det_initial=first[0], det_final=det_final,
        decomposition_first=first[1], decomposition_last=last,
        preprocessed=pre, fields=fields, nodes=nodes,
    )


#: Quiet full-size cycles in a row after which the schedule skips ahead to its last cycle.
#: One: at the schedule of quiet downsampled levels and blur on the level, against two, the
#: 256 px scaling pair ran 0.895x the time (A/B in one process; 12 of 78 full-size
#: iterations saved), EPE ratio 0.0130 -> 0.0131; record sets mono 0.0929 -> 0.0939, multi
#: 0.3704 -> 0.3699, real 0.0808 -> 0.0802 (within the noise). At 512 px and above no
#: default run has two quiet full-size cycles, so nothing changes there. (Before those
#: changes one quiet cycle lost 0.0027 on the real set, 0.0790 -> 0.0817.)
QUIET_CYCLES = 1

#: Quiet cycles in a row after which the schedule skips the rest of a downsampled level. One:
#: against two, 10 % less CPU time on the 256 px scaling pair and 8 % at 512 px (A/B), EPE ratio
#: 0.0129 -> 0.0130 and 0.0062 -> 0.0064; record sets mono 0.0931 -> 0.0929, multi 0.3809
#: both, real 0.0805 -> 0.0808 (within the noise).
QUIET_LEVEL_CYCLES = 1


#: The stop reasons of a quiet cycle: no net motion, and converged (a mean step under
#: ``stop.tol``), which percentile steps reach within a few iterations on small pairs. Counting
#: ``converged`` too: ``make run`` (32 px) 70 -> 23 iterations, 13 -> 2 cycles run, NCC 0.976
#: both, EPE ratio 0.0347 -> 0.0328; record pairs 0.0864 -> 0.0862, real 0.0714 and multi
#: 0.3670 unchanged; the 256 and 512 px scaling pairs unchanged (their cycles end by net motion).
QUIET_REASONS = ("no-net-motion", "converged")


def quiet_cycle(cycle: CycleResult, factor: int, skip_quiet: int,
                levels: bool = False) -> bool:
    """Whether a cycle ended quiet: by a :data:`QUIET_REASONS` stop within ``skip_quiet`` steps.

    Such a cycle's nodes stepped back and forth in place from its first checks on
    (``stop.net_tol``), or hardly moved at all (``stop.tol``): the next cycles, a
    few blur passes sharper, start where it ended and, on a default run, end the
    same way after as few iterations, each costing a preprocessing and evaluation
    for no motion. After
    :data:`QUIET_CYCLES` of them in a row at full size, :data:`QUIET_LEVEL_CYCLES`
    on a downsampled level, the schedule skips ahead (:func:`skip_ahead`;
    ``multiscale.skip_quiet``; 0 = never). Only full-size
    cycles count unless ``levels`` (``multiscale.skip_quiet_levels``): then a
    downsampled cycle counts too, for its own level, within one net-motion window
    more (:data:`jacreg.core.optimizer.NET_WINDOW`): after the blur's step a coarse
    mesh settles for a window longer (18 iterations, not 12, on the 512 px scaling
    pair's 1/4 level, where the skip then saved 106 of 310 iterations).
    """
    if skip_quiet <= 0 or not (factor == 1 or levels):
        return False
    limit = skip_quiet if factor == 1 else skip_quiet + NET_WINDOW
    return cycle.stop_reason in QUIET_REASONS and cycle.iterations <= limit


def skip_ahead(quiet_level: int | None, factor: int) -> bool:
    """Whether a cycle of level ``factor`` is skipped after quiet cycles on ``quiet_level``.

    A downsampled level that has gone quiet would not gain from more cycles on it
    either: the schedule skips the rest of that level and goes on with the first
    cycle of the next (finer) one, which sees detail the quiet level could not.
    After quiet full-size cycles every cycle but the last is skipped.
    """
    return quiet_level == 1 or factor == quiet_level


class CyclePairs:
    """The preprocessed pair as each cycle sees it, at full size and on the cycle's level.

    Blurred at full size by a :class:`BlurLadder` per blurred image and then
    downsampled, or, for a downsampled cycle with ``on_level``
    (``multiscale.blur_on_level``), downsampled first and blurred on the level
    (:func:`jacreg.core.pyramid.level_blur`), so that no full-size pass is spent
    on a cycle that never sees the full-size image.
    """

    def __init__(self, diffused: tuple[np.ndarray, np.ndarray], apply_to: str,
                 on_level: bool) -> None:
        self.diffused = diffused
        self.blurred = [apply_to in ("both", which) for which in ("reference", "matching")]
        self.ladders = [BlurLadder(image) if blurred else None
                        for image, blurred in zip(diffused, self.blurred, strict=True)]
        self.on_level = on_level
        self.level_pair: tuple[int, tuple[np.ndarray, ...]] | None = None  # (factor, pair)

    def full_size(self, blur: int, later: int) -> tuple[np.ndarray, np.ndarray]:
        """The full-size pair at ``blur`` passes (``later``: the highest count still to come)."""
        return tuple(image if ladder is None else ladder.blurred(blur, later)
                     for image, ladder in zip(self.diffused, self.ladders, strict=True))

    def cycle(self, blur: int, later: int, factor: int, level: tuple[int, int]
              ) -> tuple[tuple[np.ndarray, np.ndarray] | None, tuple[np.ndarray, np.ndarray]]:
        """``(full-size pair or None, level pair)`` of a cycle at ``blur`` on ``level``."""
        if factor == 1 or not self.on_level:
            pre = self.full_size(blur, later)
            return pre, tuple(downsample(image, level) for image in pre)
        if self.level_pair is None or self.level_pair[0] != factor:  # one level kept at a time
            self.level_pair = (factor, tuple(downsample(image, level)
                                             for image in self.diffused))
        return None, tuple(level_blur(image, blur if blurred else 0, factor)
                           for image, blurred in zip(self.level_pair[1], self.blurred,
                                                     strict=True))

    def picture(self, pre: tuple[np.ndarray, np.ndarray] | None,
                blur: int) -> tuple[np.ndarray, np.ndarray]:
        """The full-size pair of the first state (``det_initial``, ``decomposition_first``).

        ``pre`` when the cycle had it; otherwise one Gaussian of the blur's width
        ``sqrt(B / 2)`` per image instead of ``B`` passes (the result's first state
        and ``jacobian.png``'s first panel read it, no cycle does). Its border is
        reflected: ``B`` passes of the 3x3 kernel with the border replicated are a
        symmetric reflection of the image, which one wide kernel reproduces only so.
        """
        if pre is not None:
            return pre
        sigma = float(np.sqrt(blur / 2.0))
        return tuple(cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
                     if blurred and blur > 0 else image
                     for image, blurred in zip(self.diffused, self.blurred, strict=True))


#: Blur passes between the checkpoints a :class:`BlurLadder` keeps.
LADDER_SPACING = 16


class BlurLadder:
    """One image blurred by ``B`` passes of the 3x3 Gaussian for each cycle, from checkpoints.

    The schedule's blur counts fall (64, 60, ..., 0): blurring each cycle's pair
    from scratch took 544 passes per image, 10 % of a default 1024 px run. The
    ladder keeps the image after every :data:`LADDER_SPACING` passes on the way
    up and starts each count from the highest checkpoint under it (160 passes
    for that schedule). The passes are the same, so the results are identical to
    :func:`jacreg.core.preprocess.gaussian_blur`'s. Checkpoints above what the
    remaining cycles need are dropped, so at the full-size cycles of a default run
    (blur < 16) only the image itself is kept.
    """

    def __init__(self, image: np.ndarray) -> None:
        self.checkpoints = {0: image}

    def blurred(self, count: int, later: int) -> np.ndarray:
        """The image after ``count`` passes; ``later``: the highest count still to come."""
        base = max(c for c in self.checkpoints if c <= count)
        image = self.checkpoints[base]
        while base + LADDER_SPACING <= count:
            image = gaussian_blur(image, LADDER_SPACING)
            base += LADDER_SPACING
            if base <= later:
                self.checkpoints[base] = image
        image = gaussian_blur(image, count - base)  # a new array even when no pass is left
        for kept in [c for c in self.checkpoints if c > later]:
            del self.checkpoints[kept]
        return image


def _reporter(callback: Callback | None, index: int, cycles: int, blur: int,
              factor: int) -> Callable[..., None]:
    """``report(stage, record=None)`` sending one cycle's :class:`Event` s to ``callback``."""
    def report(stage: Stage, record: IterationRecord | None = None) -> None:
        if callback is not None:
            callback(Event(stage, index, cycles, blur, factor, record))

    return report


def _full_size_state(pre: tuple[np.ndarray, np.ndarray], positions: np.ndarray,
                     config: RunConfig, blur: int,
                     masks: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
                     ) -> tuple[ReferenceFields, NodeFeatures, np.ndarray, Decomposition]:
    """Full-size fields, nodes, determinant and decomposition at ``positions`` (blur ``blur``).

    For the pictures and figures of a cycle that ran downsampled (``masks``: the run's).
    """
    settings = cycle_settings(config, blur)
    fields = reference_fields(pre[0], settings, masks[0])
    nodes = node_features(pre[1], settings, inside=masks[1])
    det = evaluate(fields, nodes, positions, settings).det
    return fields, nodes, det, decompose(det, positions, settings.near_zero)
