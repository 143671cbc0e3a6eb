"""Rough time and memory of a run before it starts, and one warning when it is long.

The estimate counts node-iterations: for every cycle of the blur schedule the
nodes of its mesh (downsampled cycles have fewer, :mod:`jacreg.core.pyramid`) times
the iterations it is expected to run, and multiplies by a measured cost per
node-iteration; plus a measured cost per pixel of the pair for the work outside the
cycles (:data:`SECONDS_PER_PIXEL`), which dominates above 512 px, where the finest
mesh is coarser than the pixels.

Calibration (one quick measurement, 2-core Xeon shared with other jobs,
numpy 2.4, OpenCV 5.1): a default run (``jacreg.register`` with no overrides)
on ``samples/256/phantom_rot05`` ran 17 cycles (9 at half size), 21-25
iterations each (the patience rule ends them), 14.8 M node-iterations in
4.2 s of wall time (everything: preprocessing, optimisation, rendering;
at 256 px the per-pixel term adds 0.26 s to that, within the factor of 2 below):
about 280 ns per node-iteration in global mode; local-non-rigid took 6.5 s,
430 ns (local-rigid is taken the same). The peak memory of a default run is
from ``benchmarks/results.md``: 270 bytes per node at 1024 px, above the
process's baseline; the pictures are bounded to display size and stay below
that (:mod:`jacreg.report`). So the figures are good to a factor of about 2;
a cycle that runs to ``stop.max_iterations`` is the upper bound given too.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

from .config import RunConfig, blur_schedule
from .core.pyramid import level_factor, level_shape
from .errors import JacregNotice

#: Seconds per node-iteration of a whole run, by mode (see the module docstring).
SECONDS_PER_NODE_ITERATION = {"global": 280e-9, "local-rigid": 430e-9,
                              "local-non-rigid": 430e-9}
#: Seconds per pixel of the pair outside the cycles (preprocessing, pre-alignment, the cycle
#: ends resampled to full size, rendering, metrics). Above 512 px the finest mesh is coarser
#: than the pixels (``multiscale.finest_side``), so this part dominates a large run: on the
#: 2048 px scaling pair (load average 3) about 4.5 us per pixel, against 2 us in the cycles.
SECONDS_PER_PIXEL = 4e-6

#: Iterations a cycle typically runs before its patience rule stops it (measured: 21-25).
TYPICAL_ITERATIONS = 25
#: Peak resident bytes per node of a default run (benchmarks/results.md, 1024 px).
BYTES_PER_NODE = 300
#: Warn when a run is expected to take longer than this (s).
SLOW_SECONDS = 60.0


@dataclass(frozen=True)
class RunEstimate:
    """What a run is expected to cost.

    Attributes
    ----------
    seconds : float
        Expected wall time with typical cycle lengths.
    seconds_at_most : float
        Wall time if every cycle runs to ``stop.max_iterations``.
    peak_bytes : int
        Expected peak memory of the registration (the pictures stay below it).
    node_iterations : int
        Expected nodes x iterations summed over the cycles.
    cycles : int
        Cycles of the blur schedule.
    """

    seconds: float
    seconds_at_most: float
    peak_bytes: int
    node_iterations: int
    cycles: int


def estimate_run(shape: tuple[int, int], config: RunConfig) -> RunEstimate:
    """Estimate the time and peak memory of registering a pair of ``shape`` with ``config``.

    Parameters
    ----------
    shape : (int, int)
        Image rows and columns.
    config : RunConfig
        The resolved config (schedule, downsampling, mode, stopping rule).

    Returns
    -------
    RunEstimate
    """
    shape = (int(shape[0]), int(shape[1]))
    schedule = blur_schedule(config)
    typical = min(TYPICAL_ITERATIONS, config.stop.max_iterations)
    nodes = [int(np.prod(level_shape(shape, level_factor(blur, shape, config.multiscale))))
             for blur in schedule]
    per_iteration = SECONDS_PER_NODE_ITERATION.get(config.mode, max(
        SECONDS_PER_NODE_ITERATION.values()))
    node_iterations = sum(nodes) * typical
    outside = shape[0] * shape[1] * SECONDS_PER_PIXEL
    return RunEstimate(
        seconds=node_iterations * per_iteration + outside,
        seconds_at_most=sum(nodes) * config.stop.max_iterations * per_iteration + outside,
        peak_bytes=BYTES_PER_NODE * shape[0] * shape[1],
        node_iterations=node_iterations,
        cycles=len(schedule),
    )


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def warn_if_slow(shape: tuple[int, int], config: RunConfig,
                 threshold_s: float = SLOW_SECONDS) -> RunEstimate | None:
    """Emit one :class:`~jacreg.errors.JacregNotice` with the estimate when a run will take long.

    Only runs of the Jacobian method are estimated (the baselines take
    seconds). Returns the estimate when it warned, else ``None``.
    """
    if config.method != "jacobian":
        return None
    estimate = estimate_run(shape, config)
    if estimate.seconds <= threshold_s:
        return None
    warnings.warn(
        f"a {shape[1]}x{shape[0]} px pair: this run will take about "
        f"{_duration(estimate.seconds)} (up to {_duration(estimate.seconds_at_most)} if every "
        f"cycle runs to stop.max_iterations) and about {estimate.peak_bytes / 1e9:.1f} GB of "
        "memory",
        JacregNotice, stacklevel=2,
    )
    return estimate


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity; the CPU count where not known)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on every platform
        return os.cpu_count() or 1
