"""``jacreg sweep``: run a config's parameter grid, in parallel, into one folder.

Sweep config
------------
A run config plus a ``sweep:`` section and an optional ``table:`` section::

    preset: thesis
    reference: ../../samples/32/phantom_rot05/reference.png   # relative to this file
    matching: ../../samples/32/phantom_rot05/matching.png
    sweep:                                  # dotted config key -> list of values
      mode: [global, local-rigid, local-non-rigid]
      multiscale.enabled: [false, true]
      preprocess.perona_malik.iterations: [0, 10, 100, 1000]
    table:                                  # optional: the montage's rows and columns
      rows: [mode]
      columns: [multiscale.enabled, preprocess.perona_malik.iterations]

The grid is the cartesian product of the lists, in the order the keys are written (the last
key varies fastest). A grid point is an ordinary ``jacreg run`` of the file's run part with the
point's values set, as ``--set`` would (the preset is layered under both). Keys are checked when
the sweep is read (unknown ones with a suggestion); a bad *value* fails only its own grid point,
which ``summary.csv`` records with the error, and the other points still run.

``table:`` lists swept keys for ``rows`` and ``columns`` (several keys on one side give nested
header lines). Without it the first swept key labels the rows and the others the columns (a
single swept key gives a single row); a side left out gets the keys the other side does not list.

Output folder
-------------
==========================  ==================================================================
``OUT/<run id>/``           every file ``jacreg run`` writes, for one grid point
``OUT/summary.csv``         one row per grid point in grid order: run id, status (``finished``,
                            ``failed`` or ``pending``, i.e. not run), the varied values, SAD,
                            NCC/MSE before and after, fold fraction, iterations, wall time,
                            diverged, EPE columns when a ground truth is given, and the error
``OUT/index.html``          the summary as a sortable page linking each run's report.html
``OUT/montage.png``         the warped images as a labelled table, reference and matching beside
``OUT/montage_grid.png``    the same table of each run's final mesh over the reference image
``OUT/sweep.yaml``          the sweep config as read; marks the folder as this sweep's
``OUT/errors/<run id>.txt`` the error (and traceback for an unexpected one) of a failed point
==========================  ==================================================================

Run ids are ``<name>-<value>`` for each swept key, joined by ``_``, e.g.
``mode-global_enabled-true_iterations-10``. ``<name>`` is the shortest trailing part of the
dotted key that no other swept key ends with (``iterations`` for
``preprocess.perona_malik.iterations``; ``perona_malik.iterations`` if ``stop.iterations`` were
swept too). ``<value>`` is written as in YAML (``true``, ``0.5``, ``none``; list items joined by
``,``) with every run of characters other than letters, digits and ``.,+=-`` replaced by ``~``.
Should two grid points still get the same id (compared ignoring case) or an id be longer than
120 characters, ``-h`` and 8 hex digits of a hash of the point's values are appended.

Resuming and ``force``
----------------------
A sweep run into a folder holding a ``sweep.yaml`` of the same sweep (the same mapping, the
``table:`` section aside) resumes: a grid point whose folder holds ``metrics.json`` and a
``config.yaml`` equal to the point's resolved config (``output.folder`` aside) is reused; failed,
missing and stale points are run. Any other non-empty folder is refused with
:class:`~jacreg.errors.OutputExistsError`. With ``force=True`` every grid point is run again
(each run folder is replaced once its new version is complete) and ``sweep.yaml``, the summary
and the montages are rewritten; nothing else in the folder is removed. ``force`` is allowed only
into a folder stamped as a jacreg sweep (``.jacreg``) that holds nothing but what a sweep writes
(:mod:`jacreg.outputs`); the current, home or root folder and a folder holding the config or an
input image are refused whatever ``force`` says. The folder is locked for the whole sweep: a
second sweep into it is refused with :class:`~jacreg.errors.OutputInUseError`.

Execution
---------
``jobs=1`` runs in this process; ``jobs=N`` in N worker processes (started by ``forkserver``
where available, else ``spawn``, so a script calling :func:`run_sweep` needs the usual
``if __name__ == "__main__":`` guard); ``scheduler=ADDRESS`` sends the runs to a running Dask
distributed cluster, whose workers need jacreg installed and the output folder and images at
the same paths (a shared file system). On Ctrl-C (or any ``KeyboardInterrupt``, which is what
the CLI turns SIGTERM into) the pending runs are cancelled, local workers are killed (they
ignore SIGINT and SIGTERM themselves, so that a signal to the whole process group does not fail
their points), their half-written folders removed and the summary of what finished is written
before the exception is re-raised; a run already started on a Dask worker cannot be stopped
from here and may still complete.
"""


from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError, JacregWarning
from ..outputs import folder_lock, refuse_protected, reported_os_errors
from .execution import _runner, _Task, connect, finished_metrics, run_point
from .spec import (
    GridPoint,
    Sweep,
    grid_points,
    load_sweep,
    parse_sweep,
    resolve_point,
    run_ids,
    short_names,
)
from .summary import (
    _record_error,
    _remove_partials,
    prepare_folder,
    summary_rows,
    write_montages,
    write_summary,
)

#: The sweep's entry point and the parts the CLI and tests use.
__all__ = [
    "GridPoint",
    "Sweep",
    "SweepProgress",
    "SweepResult",
    "connect",
    "grid_points",
    "load_sweep",
    "parse_sweep",
    "prepare_folder",
    "resolve_point",
    "run_ids",
    "run_point",
    "run_sweep",
    "short_names",
]


@dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    folder : Path
        The sweep's output folder.
    rows : list of dict
        The rows of ``summary.csv``.
    ran, reused, failed : list of str
        Run ids of the points that ran and finished now, that were reused from an earlier
        sweep, and that failed (when run, or already when their config was resolved).
    """

    folder: Path
    rows: list[dict[str, Any]]
    ran: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)




# ---------------------------------------------------------------------------
# the sweep


def default_folder(sweep: Sweep) -> Path:
    """``output.folder`` of the sweep config, else ``out/<config file stem>``."""
    output = sweep.run.get("output")
    if isinstance(output, dict) and output.get("folder"):
        return Path(output["folder"])
    return Path("out") / sweep.path.stem


def _inputs(sweep: Sweep, points: Sequence[GridPoint]) -> list[str | Path]:
    """The config file and every image a grid point reads: never inside the output folder."""
    inputs: list[str | Path] = [sweep.path]
    for point in points:
        try:
            config = resolve_point(sweep, point, Path("."))
        except ConfigError:  # recorded as the point's failure later
            continue
        inputs += [config[k] for k in ("reference", "matching", "ground_truth", "reference_mask",
                                       "matching_mask") if config.get(k)]
    return inputs


def _plan(sweep: Sweep, points: Sequence[GridPoint], folder: Path, force: bool):
    """Resolve every point; return the tasks to run, every point's outcome so far, the configs."""
    tasks, outcomes, configs = [], {}, []
    for point in points:
        try:
            config = resolve_point(sweep, point, folder)
        except ConfigError as exc:
            outcomes[point.run_id] = {"status": "failed", "error": str(exc)}
            continue
        configs.append(config)
        metrics = None if force else finished_metrics(folder / point.run_id, config)
        if metrics is not None:
            outcomes[point.run_id] = {"status": "finished", "metrics": metrics, "reused": True}
        else:
            outcomes[point.run_id] = {"status": "pending"}
            tasks.append(_Task(point, config, str(folder / point.run_id)))
    return tasks, outcomes, configs


@dataclass(frozen=True)
class SweepProgress:
    """What :func:`run_sweep` reports to its callback: at the start and after each run.

    Attributes
    ----------
    done, total : int
        Grid points finished (reused ones included) and in the whole sweep.
    failed : int
        Grid points that failed so far.
    """

    done: int
    total: int
    failed: int


def _execute(folder: Path, sweep: Sweep, points: Sequence[GridPoint], tasks: Sequence[_Task],
             outcomes: dict[str, dict[str, Any]], runner: Iterator, report) -> None:
    """Collect the runner's outcomes, updating the summary and reporting after each run."""
    failed = sum(o["status"] == "failed" for o in outcomes.values())
    try:
        for task, outcome in runner:
            outcomes[task.point.run_id] = outcome
            _record_error(folder, task.point.run_id, outcome)
            failed += outcome["status"] == "failed"
            write_summary(folder, sweep, summary_rows(sweep, points, outcomes))
            report(failed)
    except BaseException:
        runner.close()
        _remove_partials(folder, points)
        write_summary(folder, sweep, summary_rows(sweep, points, outcomes))
        raise


def run_sweep(
    config_path: str | Path,
    output: str | Path | None = None,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = True,
    callback: Callable[[SweepProgress], None] | None = None,
) -> SweepResult:
    """Run every grid point of a sweep config and write the sweep's output folder.

    Parameters
    ----------
    config_path : path
        The sweep config (a run config plus ``sweep:`` and optional ``table:``).
    output : path, optional
        Output folder; default ``output.folder`` of the config, else ``out/<config stem>``.
    jobs : int, optional
        Grid points run at once in worker processes (default: the number of cores; 1 runs
        them in this process). Ignored with ``scheduler``.
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:port``) to send the runs to.
    force : bool
        Rerun every grid point, also into a jacreg folder of another sweep (never into one
        holding anything a sweep does not write).
    progress : bool
        A progress bar over runs on stderr (the CLI adds the closing line), drawn by
        :mod:`jacreg._progress` on the callback.
    callback : callable, optional
        Called with a :class:`SweepProgress` once the plan is made and after each run.

    Returns
    -------
    SweepResult

    Raises
    ------
    ConfigError, OutputExistsError, OutputFolderError, OutputInUseError, MissingExtraError,
    UsageError
        Before any run starts. A grid point's own failure is only recorded.
    RunError
        For an ``OSError`` writing the folder (one line naming the path and the reason).
    KeyboardInterrupt
        After the summary of what finished is written.
    """
    sweep = load_sweep(config_path)
    points = grid_points(sweep)
    folder = Path(output) if output is not None else default_folder(sweep)
    inputs = _inputs(sweep, points)
    with reported_os_errors(folder):
        refuse_protected(folder, inputs)
    client = connect(scheduler) if scheduler else None
    try:
        with reported_os_errors(folder):
            folder.parent.mkdir(parents=True, exist_ok=True)
            with folder_lock(folder):
                result = _sweep_locked(sweep, points, folder, inputs, force, progress, callback,
                                       lambda tasks: _runner(tasks, jobs, client))
    finally:
        if client is not None:
            client.close()
    return result


def _sweep_locked(sweep: Sweep, points: Sequence[GridPoint], folder: Path,
                  inputs: Sequence[str | Path], force: bool, progress: bool, callback,
                  runner) -> SweepResult:
    """:func:`run_sweep` once the folder is locked: prepare, run the tasks, summarise."""
    prepare_folder(folder, sweep, force, inputs=inputs)
    absolute = folder.absolute()
    _remove_partials(absolute, points)
    tasks, outcomes, configs = _plan(sweep, points, absolute, force)
    for point in points:
        if outcomes[point.run_id]["status"] != "pending":
            _record_error(absolute, point.run_id, outcomes[point.run_id])
    write_summary(folder, sweep, summary_rows(sweep, points, outcomes))
    with contextlib.ExitStack() as stack:
        if progress:
            from .._progress import sweep_bar

            callback = stack.enter_context(sweep_bar(callback))
        done = len(points) - len(tasks)
        failed = sum(o["status"] == "failed" for o in outcomes.values())
        if callback is not None:
            callback(SweepProgress(done, len(points), failed))

        def report(failed_now: int) -> None:
            nonlocal done
            done += 1
            if callback is not None:
                callback(SweepProgress(done, len(points), failed_now))

        _execute(absolute, sweep, points, tasks, outcomes, runner(tasks), report)
    rows = summary_rows(sweep, points, outcomes)
    write_summary(folder, sweep, rows)
    write_montages(folder, sweep, points, rows, configs)
    if _report_wanted(sweep):
        _write_index(folder, sweep)
    return SweepResult(
        folder, rows,
        ran=[t.point.run_id for t in tasks if outcomes[t.point.run_id]["status"] == "finished"],
        reused=[p.run_id for p in points if outcomes[p.run_id].get("reused")],
        failed=[p.run_id for p in points if outcomes[p.run_id]["status"] == "failed"],
    )


def _report_wanted(sweep: Sweep) -> bool:
    """``output.report`` of the sweep's run part (default true)."""
    output = sweep.run.get("output")
    return not (isinstance(output, dict) and output.get("report") is False)


def _write_index(folder: Path, sweep: Sweep) -> None:
    """``index.html`` over ``summary.csv``; a failure is warned, never raised."""
    from ..report.index_page import try_write_index

    problem = try_write_index(folder, title=f"{sweep.path.name}: sweep")
    if problem is not None:
        warnings.warn(problem, JacregWarning, stacklevel=3)
