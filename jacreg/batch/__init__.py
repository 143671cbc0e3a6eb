"""``jacreg batch``: one reference, many matching images, one folder.

Batch config
------------
A run config whose ``matching:`` names many images, plus an optional ``batch:`` section::

    reference: frames/000.png         # relative to this file
    matching: frames/*.png            # a list of paths, a glob, or a multi-page TIFF stack
    batch:
      reference: fixed                # fixed (default) or previous

``fixed`` registers every frame to ``reference``. ``previous`` (time-lapse series) registers
frame 0 to ``reference`` and frame k to frame k-1; the pairs are independent and run in
parallel, and the fields are composed back to ``reference`` afterwards with bilinear sampling:
``reference(x) = frame_k(x + U_k(x))`` with ``U_k(x) = U_{k-1}(x) + u_k(x + U_{k-1}(x))``.
A glob is sorted by name; the pages of a TIFF stack are written to ``OUT/frames/`` first.

Output folder
-------------
``OUT/<index>-<image stem>/`` is an ordinary run folder per frame, ``OUT/summary.csv`` one row
per frame (run id, index, image, status, metrics, the mean of the field ``registered.tif`` was
made with, error), ``OUT/registered.tif`` every frame carried into the reference frame as one
float32 page per frame (in the frame's own intensity units; a NaN page for a frame without a
field), ``OUT/fields.npy`` those fields, (frames, H, W, 2), ``OUT/batch.yaml`` the config as
read, ``OUT/errors/`` the failed frames' errors. Resuming, ``force``, locking, Ctrl-C and the
executors are the sweep's (:mod:`jacreg.sweep`); the stamp's kind is ``"batch"``.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import resolve
from ..errors import ConfigError, JacregWarning
from ..outputs import folder_lock, refuse_protected, reported_os_errors
from ..sweep import SweepProgress
from ..sweep.execution import _runner, _Task, connect, finished_metrics
from ..sweep.spec import GridPoint
from ..sweep.summary import _record_error
from .fields import batch_fields, compose, warp_frame, write_registered
from .folder import FIELD_COLUMNS, _remove_partials, prepare_folder, summary_rows, write_summary
from .spec import Batch, frame_configs, load_batch, run_ids

#: The parts the CLI and tests use.
__all__ = [
    "FIELD_COLUMNS", "Batch", "BatchProgress", "BatchResult", "compose", "frame_configs",
    "load_batch", "run_batch", "run_ids", "warp_frame",
]
#: What :func:`run_batch` reports to its callback (the sweep's: done, total, failed).
BatchProgress = SweepProgress



@dataclass
class BatchResult:
    """What :func:`run_batch` did: the folder, the summary rows and the frames' run ids."""

    folder: Path
    rows: list[dict[str, Any]]
    ran: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)



# ---------------------------------------------------------------------------
# the batch


def _plan(configs, ids: Sequence[str], folder: Path, force: bool):
    """The tasks to run and every frame's outcome so far."""
    tasks, outcomes = [], {}
    for run_id, config in zip(ids, configs, strict=True):
        if isinstance(config, ConfigError):
            outcomes[run_id] = {"status": "failed", "error": str(config)}
            continue
        metrics = None if force else finished_metrics(folder / run_id, config)
        if metrics is not None:
            outcomes[run_id] = {"status": "finished", "metrics": metrics, "reused": True}
        else:
            outcomes[run_id] = {"status": "pending"}
            tasks.append(_Task(GridPoint(run_id, {}, ()), config, str(folder / run_id)))
    return tasks, outcomes


def _inputs(batch: Batch) -> list[str | Path]:
    """The config file and every image read: never inside the output folder."""
    run = resolve({**batch.run, "matching": batch.frames[0]}, base_dir=batch.base_dir)
    return [batch.path, *batch.frames,
            *(p for p in (run.reference, run.ground_truth, run.reference_mask,
                          run.matching_mask) if p)]


def default_folder(batch: Batch) -> Path:
    """``output.folder`` of the config, else ``out/<config file stem>``."""
    output = batch.run.get("output")
    if isinstance(output, dict) and output.get("folder"):
        return Path(output["folder"])
    return Path("out") / batch.path.stem


def run_batch(
    config_path: str | Path,
    output: str | Path | None = None,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    progress: bool = True,
    callback: Callable[[SweepProgress], None] | None = None,
) -> BatchResult:
    """Register every matching image of a batch config and write the batch folder.

    Parameters are those of :func:`jacreg.sweep.run_sweep`: ``jobs`` frames at once in worker
    processes (1: in this process), or ``scheduler`` a Dask address; ``force`` reruns every
    frame; ``progress`` draws a bar over frames on stderr; ``callback`` gets a
    :class:`BatchProgress` once the plan is made and after each frame.

    Returns
    -------
    BatchResult

    Raises
    ------
    ConfigError, OutputExistsError, OutputFolderError, OutputInUseError, MissingExtraError,
    UsageError
        Before any frame runs. A frame's own failure is only recorded.
    RunError
        For an ``OSError`` writing the folder.
    KeyboardInterrupt
        After the summary of what finished is written (no ``registered.tif``).
    """
    batch = load_batch(config_path)
    folder = Path(output) if output is not None else default_folder(batch)
    inputs = _inputs(batch)
    with reported_os_errors(folder):
        refuse_protected(folder, inputs)
    client = connect(scheduler) if scheduler else None
    try:
        with reported_os_errors(folder):
            folder.parent.mkdir(parents=True, exist_ok=True)
            with folder_lock(folder):
                prepare_folder(folder, batch, force, inputs)
                result = _batch_locked(batch, folder.absolute(), force, progress, callback,
                                       lambda tasks: _runner(tasks, jobs, client))
    finally:
        if client is not None:
            client.close()
    result.folder = folder  # as given, like the sweep's
    return result


def _batch_locked(batch: Batch, folder: Path, force: bool, progress: bool, callback,
                  runner) -> BatchResult:
    """:func:`run_batch` once the folder is locked and prepared."""
    ids = run_ids(batch)
    _remove_partials(folder, ids)
    tasks, outcomes = _plan(frame_configs(batch, folder), ids, folder, force)
    for run_id in ids:
        _record_error(folder, run_id, outcomes[run_id])
    write_summary(folder, summary_rows(batch, ids, outcomes))
    with contextlib.ExitStack() as stack:
        if progress:
            from .._progress import sweep_bar

            callback = stack.enter_context(sweep_bar(callback, desc="batch", unit="frame"))
        done = len(ids) - len(tasks)
        failed = sum(o["status"] == "failed" for o in outcomes.values())
        if callback is not None:
            callback(SweepProgress(done, len(ids), failed))
        work = runner(tasks)
        try:
            for task, outcome in work:
                outcomes[task.point.run_id] = outcome
                _record_error(folder, task.point.run_id, outcome)
                done, failed = done + 1, failed + (outcome["status"] == "failed")
                write_summary(folder, summary_rows(batch, ids, outcomes))
                if callback is not None:
                    callback(SweepProgress(done, len(ids), failed))
        except BaseException:
            work.close()
            _remove_partials(folder, ids)
            write_summary(folder, summary_rows(batch, ids, outcomes))
            raise
    fields = batch_fields(batch, folder, ids, outcomes)
    means = write_registered(batch, folder, ids, fields)
    for run_id, why in fields.items():
        if isinstance(why, str) and outcomes[run_id]["status"] == "finished":
            outcomes[run_id] = dict(outcomes[run_id], error=why)
    rows = summary_rows(batch, ids, outcomes, means)
    write_summary(folder, rows)
    output = batch.run.get("output")
    if not (isinstance(output, dict) and output.get("report") is False):
        from ..report.index_page import try_write_index

        problem = try_write_index(folder, title=f"{batch.path.name}: batch")
        if problem is not None:
            warnings.warn(problem, JacregWarning, stacklevel=3)
    return BatchResult(
        folder, rows,
        ran=[t.point.run_id for t in tasks if outcomes[t.point.run_id]["status"] == "finished"],
        reused=[i for i in ids if outcomes[i].get("reused")],
        failed=[i for i in ids if outcomes[i]["status"] == "failed"],
    )
