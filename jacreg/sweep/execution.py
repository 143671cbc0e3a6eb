"""Running the grid points: the worker, in this process, a process pool or a Dask cluster."""

from __future__ import annotations

import copy
import json
import multiprocessing
import os
import signal
import traceback
import uuid
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ..config import RunConfig
from ..errors import JacregError, JacregNotice, JacregWarning, MissingExtraError, UsageError
from ..run import run_experiment
from ..sizing import usable_cores
from .spec import GridPoint


@dataclass(frozen=True)
class _Task:
    point: GridPoint
    config: dict[str, Any]
    folder: str




# ---------------------------------------------------------------------------
# the worker


def _scalars(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if v is None or isinstance(v, str | int | float)}


def run_point(config: dict[str, Any], folder: str) -> dict[str, Any]:
    """Run one grid point; top-level so that worker processes and Dask can pickle it.

    Parameters
    ----------
    config : dict
        The resolved run config as plain data (:func:`jacreg.config.to_dict`).
    folder : str
        The run's output folder (replaced once the new run is complete).

    Returns
    -------
    dict
        ``{"status": "finished", "metrics": {...}}`` or ``{"status": "failed", "error": str}``
        (with ``"traceback"`` for an error jacreg did not raise on purpose).
    """
    try:
        # a worker's warnings would reach the terminal as Python's two-line messages, one
        # process at a time; what they say is in the run's metrics.json and run.log (and the
        # summary's ``diverged`` column), so they are kept out of the sweep's stderr
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", JacregWarning)
            warnings.simplefilter("ignore", JacregNotice)
            _, result = run_experiment(RunConfig.model_validate(config), folder, force=True,
                                       progress=False)
    except JacregError as exc:
        return {"status": "failed", "error": str(exc)}
    except Exception as exc:  # one broken grid point must not end the sweep
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc()}
    return {"status": "finished", "metrics": _scalars(result.metrics)}


def _comparable(config: Any) -> Any:
    if not isinstance(config, dict):
        return None
    config = copy.deepcopy(config)
    if isinstance(config.get("output"), dict):
        config["output"].pop("folder", None)
    return config


def finished_metrics(run_folder: Path, config: dict[str, Any]) -> dict[str, Any] | None:
    """Metrics of a finished run in ``run_folder`` made with ``config``, else ``None``."""
    metrics_path, config_path = run_folder / "metrics.json", run_folder / "config.yaml"
    if not (metrics_path.is_file() and config_path.is_file()):
        return None
    try:
        stored = yaml.safe_load(config_path.read_text(encoding="utf-8"))
        metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError, ValueError):
        return None
    if _comparable(stored) != _comparable(config) or not isinstance(metrics, dict):
        return None
    return _scalars(metrics)


# ---------------------------------------------------------------------------
# executing the tasks


def _outcome(future) -> dict[str, Any]:
    try:
        return future.result()
    except Exception as exc:  # a worker that died, or a task Dask could not run
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}


def _serial(tasks: Sequence[_Task]) -> Iterator[tuple[_Task, dict[str, Any]]]:
    for task in tasks:
        yield task, run_point(task.config, task.folder)


def _start_worker(threads: int | None = None) -> None:
    """Worker initializer: Ctrl-C and SIGTERM are the parent's to handle (it kills workers).

    ``threads``: the compiled kernels' threads in this worker (``NUMBA_NUM_THREADS``,
    before numba loads, unless the environment sets it), so that ``jobs`` workers share
    the cores instead of each starting a thread per core.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if threads is not None:
        os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))


def kernel_threads(jobs: int) -> int:
    """Kernel threads per worker of a pool of ``jobs``: the usable cores shared, at least 1."""
    return max(1, usable_cores() // max(1, jobs))


def _mp_context():
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["jacreg.sweep", "jacreg.run"])
        return context
    return multiprocessing.get_context("spawn")


def _stop_pool(executor: ProcessPoolExecutor) -> None:
    # concurrent.futures has no public way to stop running tasks; terminate the workers.
    processes = list((getattr(executor, "_processes", None) or {}).values())
    executor.shutdown(wait=False, cancel_futures=True)
    # SIGKILL: workers ignore SIGTERM; the parent removes their staging folders afterwards
    for process in processes:
        process.kill()
    for process in processes:
        process.join(5)


def _pool(tasks: Sequence[_Task], jobs: int) -> Iterator[tuple[_Task, dict[str, Any]]]:
    executor = ProcessPoolExecutor(max_workers=jobs, mp_context=_mp_context(),
                                   initializer=_start_worker,
                                   initargs=(kernel_threads(jobs),))
    complete = False
    try:
        futures = {executor.submit(run_point, t.config, t.folder): t for t in tasks}
        for future in as_completed(futures):
            yield futures[future], _outcome(future)
        complete = True
    finally:
        if complete:
            executor.shutdown(wait=True)
        else:
            _stop_pool(executor)


def connect(address: str):
    """A Dask distributed ``Client`` of the scheduler at ``address``.

    Raises
    ------
    MissingExtraError
        If dask's ``distributed`` package is not installed.
    UsageError
        If the scheduler cannot be reached.
    """
    try:
        from distributed import Client
    except ImportError:
        raise MissingExtraError(
            "--scheduler needs dask's distributed package: pip install 'jacreg[distributed]'"
        ) from None
    try:
        return Client(address, timeout=10)
    except (OSError, TimeoutError, ValueError) as exc:
        raise UsageError(f"cannot connect to the Dask scheduler at {address}: {exc}") from None


def _dask(tasks: Sequence[_Task], client) -> Iterator[tuple[_Task, dict[str, Any]]]:
    from distributed import as_completed as dask_completed

    token = uuid.uuid4().hex[:8]
    futures: dict[Any, _Task] = {}
    complete = False
    try:
        for task in tasks:
            future = client.submit(run_point, task.config, task.folder, pure=False,
                                   key=f"jacreg-{token}-{task.point.run_id}")  # sweeps and batches
            futures[future] = task
        for future in dask_completed(list(futures)):
            yield futures[future], _outcome(future)
        complete = True
    finally:
        if not complete and futures:
            client.cancel(list(futures))


def _runner(tasks: Sequence[_Task], jobs: int | None, client) -> Iterator:
    if client is not None:
        return _dask(tasks, client)
    jobs = min(jobs or usable_cores(), len(tasks))
    return _pool(tasks, jobs) if jobs > 1 else _serial(tasks)
