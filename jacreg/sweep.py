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
                            EPE columns when a ground truth is given, and the error if any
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

import copy
import csv
import difflib
import hashlib
import io
import itertools
import json
import multiprocessing
import os
import re
import signal
import sys
import traceback
import uuid
from collections import Counter
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .config import RunConfig, all_keys, load_yaml, resolve, to_dict
from .core.metrics import ncc
from .errors import ConfigError, JacregError, MissingExtraError, OutputExistsError, UsageError
from .io import read_image
from .montage import Axis, Cell, plot_montage
from .outputs import (
    folder_lock,
    refuse_protected,
    remove_stale_lock,
    remove_stale_staging,
    replace_refusal,
    reported_os_errors,
    stamp_kind,
    write_stamp,
)
from .run import run_experiment

#: Metrics of ``metrics.json`` copied into every row of ``summary.csv``.
SUMMARY_METRICS = (
    "sad_initial", "sad_final", "ncc_before", "ncc_after", "mse_before", "mse_after",
    "fold_fraction", "iterations", "wall_time_s",
)
#: Ground-truth metrics, as columns when any run has them.
EPE_METRICS = ("epe_mean", "epe_identity", "epe_ratio")
#: Header names of the montage for common keys (others show their short name).
DISPLAY_NAMES = {
    "mode": "mode",
    "multiscale.enabled": "multi-scale",
    "preprocess.perona_malik.iterations": "Perona–Malik iterations",
    "preprocess.perona_malik.apply_to": "Perona–Malik on",
    "preprocess.blur.count": "blur count",
    "preprocess.blur.apply_to": "blur on",
}
SWEEP_SECTIONS = ("sweep", "table")
TABLE_KEYS = ("rows", "columns")
MAX_ID = 120
UNSAFE = re.compile(r"[^A-Za-z0-9.,+=-]+")


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep config.

    Attributes
    ----------
    path : Path
        The config file (relative image paths are relative to its folder).
    raw : dict
        The mapping as read from the file.
    run : dict
        The run part: ``raw`` without ``sweep:`` and ``table:``.
    keys : tuple of str
        Swept dotted keys, in file order.
    values : tuple of tuple
        The values of each swept key.
    rows, columns : tuple of str
        Swept keys labelling the montage's rows and columns.
    """

    path: Path
    raw: dict[str, Any]
    run: dict[str, Any]
    keys: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]
    rows: tuple[str, ...]
    columns: tuple[str, ...]

    @property
    def base_dir(self) -> Path:
        """Folder the run part's relative paths are resolved against."""
        return self.path.parent.resolve()


@dataclass(frozen=True)
class GridPoint:
    """One combination of swept values.

    Attributes
    ----------
    run_id : str
        Folder name of the run (see the module docstring).
    values : dict
        ``{dotted key: value}`` in sweep-key order.
    indices : tuple of int
        Position of each value in its key's list.
    """

    run_id: str
    values: dict[str, Any]
    indices: tuple[int, ...]


@dataclass(frozen=True)
class _Task:
    point: GridPoint
    config: dict[str, Any]
    folder: str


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
# reading and checking a sweep config


def _suggestion(word: str, candidates: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _check_grid_key(key: Any, values: Any, known: list[str]) -> None:
    if not isinstance(key, str) or key not in known:
        raise ConfigError(f"unknown sweep key 'sweep.{key}'{_suggestion(str(key), known)}")
    if key == "output" or key.startswith("output.folder"):
        raise ConfigError(f"sweep key '{key}' cannot be swept: each grid point writes OUT/<run id>")
    if not isinstance(values, list) or not values:
        raise ConfigError(f"sweep key '{key}' must map to a non-empty list of values, "
                          f"e.g. '{key}: [a, b]' (got {values!r})")
    seen = Counter(_canonical(v) for v in values)
    twice = [v for v in values if seen[_canonical(v)] > 1]
    if twice:
        raise ConfigError(f"sweep key '{key}' lists the value {twice[0]!r} more than once")


def parse_grid(section: Any) -> tuple[tuple[str, ...], tuple[tuple[Any, ...], ...]]:
    """Check a ``sweep:`` section and return its keys and value lists."""
    if not isinstance(section, dict) or not section:
        raise ConfigError("a sweep config needs a 'sweep:' section mapping dotted config keys "
                          "to lists of values, e.g. 'sweep: {mode: [global, local-rigid]}'")
    known = all_keys()
    for key, values in section.items():
        _check_grid_key(key, values, known)
    keys = tuple(section)
    for a, b in itertools.permutations(keys, 2):
        if b.startswith(a + "."):
            raise ConfigError(f"sweep keys '{a}' and '{b}' overlap; sweep one of them")
    return keys, tuple(tuple(section[k]) for k in keys)


def _table_side(section: dict[str, Any], side: str, keys: tuple[str, ...]) -> list[str] | None:
    if side not in section:
        return None
    value = section[side]
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"table.{side} must be a swept key or a list of them (got {value!r})")
    for name in names:
        if name not in keys:
            raise ConfigError(f"table.{side}: '{name}' is not a swept key"
                              f"{_suggestion(name, keys)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"table.{side} names a key twice")
    return names


def parse_table(section: Any, keys: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Check a ``table:`` section and return the row keys and column keys."""
    section = {} if section is None else section
    if not isinstance(section, dict):
        raise ConfigError("'table:' must be a mapping with 'rows:' and/or 'columns:'")
    for name in section:
        if name not in TABLE_KEYS:
            raise ConfigError(f"unknown key 'table.{name}'{_suggestion(str(name), TABLE_KEYS)}")
    rows = _table_side(section, "rows", keys)
    columns = _table_side(section, "columns", keys)
    if rows is None and columns is None:
        rows = list(keys[:1]) if len(keys) > 1 else []
    if rows is None:
        rows = [k for k in keys if k not in columns]
    if columns is None:
        columns = [k for k in keys if k not in rows]
    both = set(rows) & set(columns)
    if both:
        raise ConfigError(f"table: '{sorted(both)[0]}' is in both rows and columns")
    left = [k for k in keys if k not in rows and k not in columns]
    if left:
        raise ConfigError(f"table: swept key '{left[0]}' is in neither rows nor columns")
    return tuple(rows), tuple(columns)


def parse_sweep(raw: dict[str, Any], path: str | Path) -> Sweep:
    """Check a sweep config mapping read from ``path`` and return the :class:`Sweep`.

    Raises
    ------
    ConfigError
        For a malformed ``sweep:`` or ``table:`` section, an unknown key, or an invalid run part.
    """
    path = Path(path)
    run = {k: v for k, v in raw.items() if k not in SWEEP_SECTIONS}
    keys, values = parse_grid(raw.get("sweep"))
    rows, columns = parse_table(raw.get("table"), keys)
    base = resolve(run, base_dir=path.parent.resolve())
    for name in ("reference", "matching"):
        if getattr(base, name) is None and name not in keys:
            raise ConfigError(f"config key '{name}' is required (an image path)")
    return Sweep(path, copy.deepcopy(raw), run, keys, values, rows, columns)


def load_sweep(path: str | Path) -> Sweep:
    """Read and check the sweep config file at ``path``."""
    return parse_sweep(load_yaml(path), path)


# ---------------------------------------------------------------------------
# grid points and run ids


def label(value: Any) -> str:
    """A swept value as written in YAML: ``true``, ``0.5``, ``global``, ``[32, 0]``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(label(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {label(v)}" for k, v in value.items()) + "}"
    return str(value)


def _id_value(value: Any) -> str:
    if isinstance(value, list | tuple):
        text = ",".join(_id_value(v) for v in value)
    elif isinstance(value, dict):
        text = ",".join(f"{k}={_id_value(v)}" for k, v in value.items())
    else:
        text = label(value)
    return UNSAFE.sub("~", text) or "~"


def short_names(keys: Sequence[str]) -> list[str]:
    """The shortest trailing part of each dotted key that no other key ends with."""
    split = [key.split(".") for key in keys]
    names = []
    for index, parts in enumerate(split):
        for size in range(1, len(parts) + 1):
            tail = parts[-size:]
            if all(other[-size:] != tail for j, other in enumerate(split) if j != index):
                break
        names.append(".".join(tail))
    return names


def _digest(values: Sequence[Any]) -> str:
    return hashlib.sha1(_canonical(list(values)).encode()).hexdigest()[:8]


def run_ids(keys: Sequence[str], combos: Sequence[Sequence[Any]]) -> list[str]:
    """Readable, file-system safe, unique folder names of grid points (see the module doc)."""
    names = short_names(keys)
    plain = ["_".join(f"{n}-{_id_value(v)}" for n, v in zip(names, combo, strict=True))
             for combo in combos]
    counts = Counter(text.casefold() for text in plain)
    ids = [f"{text[:MAX_ID]}-h{_digest(combo)}"
           if counts[text.casefold()] > 1 or len(text) > MAX_ID else text
           for text, combo in zip(plain, combos, strict=True)]
    if len({text.casefold() for text in ids}) != len(ids):  # pragma: no cover - hash clash
        raise ConfigError("sweep: cannot make unique run ids for these values")
    return ids


def grid_points(sweep: Sweep) -> list[GridPoint]:
    """Every combination of the swept values, the last key varying fastest."""
    index_combos = list(itertools.product(*(range(len(v)) for v in sweep.values)))
    combos = [tuple(sweep.values[k][i] for k, i in enumerate(c)) for c in index_combos]
    ids = run_ids(sweep.keys, combos)
    return [GridPoint(run_id, dict(zip(sweep.keys, combo, strict=True)), indices)
            for run_id, combo, indices in zip(ids, combos, index_combos, strict=True)]


def resolve_point(sweep: Sweep, point: GridPoint, folder: Path) -> dict[str, Any]:
    """The resolved config of ``point`` as plain data; raises :class:`ConfigError`."""
    overrides = dict(point.values)
    overrides["output.folder"] = str(folder / point.run_id)
    return to_dict(resolve(sweep.run, overrides, base_dir=sweep.base_dir))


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


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C and SIGTERM are the parent's to handle (it kills workers)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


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
                                   initializer=_ignore_sigint)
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
                                   key=f"jacreg-sweep-{token}-{task.point.run_id}")
            futures[future] = task
        for future in dask_completed(list(futures)):
            yield futures[future], _outcome(future)
        complete = True
    finally:
        if not complete and futures:
            client.cancel(list(futures))


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _runner(tasks: Sequence[_Task], jobs: int | None, client) -> Iterator:
    if client is not None:
        return _dask(tasks, client)
    jobs = min(jobs or _cores(), len(tasks))
    return _pool(tasks, jobs) if jobs > 1 else _serial(tasks)


# ---------------------------------------------------------------------------
# the output folder


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a hidden sibling, then rename it over ``path``."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        temporary.write_text(text, encoding="utf-8", newline="")
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def _without_table(raw: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in raw.items() if k != "table"}


def _same_sweep(marker: Path, raw: dict[str, Any]) -> bool:
    try:
        stored = yaml.safe_load(marker.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False
    if not isinstance(stored, dict):
        return False
    return _without_table(stored) == _without_table(raw)


def _refuse_existing(folder: Path, sweep: Sweep, force: bool) -> None:
    """Refuse a non-empty ``folder`` a sweep may neither resume nor (with ``force``) rerun into."""
    marker = folder / "sweep.yaml"
    why = replace_refusal(folder, "sweep")
    if force:
        if why is not None:
            raise OutputExistsError(f"output folder exists: {folder}, and --force cannot run "
                                    f"the sweep into it: {why}; choose another folder")
        return
    hint = "; use --force to rerun every grid point into it" if why is None else (
        f"; --force cannot run the sweep into it either: {why}")
    kind = stamp_kind(folder)
    if kind not in (None, "sweep"):
        raise OutputExistsError(f"output folder {folder} holds a jacreg {kind}, not a sweep; "
                                "choose another folder")
    if not marker.is_file():
        raise OutputExistsError(f"output folder exists and holds no sweep: {folder}{hint}")
    if not _same_sweep(marker, sweep.raw):
        raise OutputExistsError(f"output folder {folder} holds a different sweep "
                                f"(its sweep.yaml differs){hint}")


def prepare_folder(folder: Path, sweep: Sweep, force: bool, *,
                   inputs: Sequence[str | Path] = ()) -> None:
    """Create or check the sweep's output folder; write ``sweep.yaml`` and the stamp.

    Raises
    ------
    OutputFolderError
        For a folder never used (the current or home folder, one holding ``inputs``, ...).
    OutputExistsError
        If ``folder`` is not a folder, or a non-empty folder of no or another sweep and not
        ``force``, or (with ``force``) a folder jacreg may not rerun a sweep into.
    """
    refuse_protected(folder, inputs)
    if folder.exists() and not folder.is_dir():
        raise OutputExistsError(f"output path exists and is not a folder: {folder}; "
                                "choose another path (jacreg never removes it)")
    if folder.is_dir() and any(folder.iterdir()):
        _refuse_existing(folder, sweep, force)
    folder.mkdir(parents=True, exist_ok=True)
    if stamp_kind(folder) != "sweep":
        write_stamp(folder, "sweep")
    _write_atomic(folder / "sweep.yaml",
                  yaml.safe_dump(sweep.raw, sort_keys=False, allow_unicode=True))


def _remove_partials(folder: Path, points: Sequence[GridPoint]) -> None:
    """Remove half-written run folders and lock files left by stopped (dead) workers."""
    for point in points:
        remove_stale_staging(folder / point.run_id)
        remove_stale_lock(folder / point.run_id)


def _record_error(folder: Path, run_id: str, outcome: dict[str, Any]) -> None:
    path = folder / "errors" / f"{run_id}.txt"
    if outcome["status"] != "failed":
        path.unlink(missing_ok=True)
        return
    path.parent.mkdir(exist_ok=True)
    path.write_text(outcome["error"] + "\n\n" + outcome.get("traceback", ""), encoding="utf-8")


def summary_rows(sweep: Sweep, points: Sequence[GridPoint],
                 outcomes: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One ``summary.csv`` row per grid point, in grid order."""
    rows = []
    for point in points:
        outcome = outcomes[point.run_id]
        metrics = outcome.get("metrics") or {}
        row: dict[str, Any] = {"run_id": point.run_id, "status": outcome["status"]}
        row.update({key: label(value) for key, value in point.values.items()})
        row.update({name: metrics.get(name) for name in SUMMARY_METRICS + EPE_METRICS})
        row["error"] = " ".join(str(outcome.get("error", "")).split())
        rows.append(row)
    return rows


def write_summary(folder: Path, sweep: Sweep, rows: Sequence[dict[str, Any]]) -> None:
    """Write ``summary.csv`` atomically (EPE columns only when some run has them)."""
    has_epe = any(row.get(name) is not None for row in rows for name in EPE_METRICS)
    columns = ["run_id", "status", *sweep.keys, *SUMMARY_METRICS,
               *(EPE_METRICS if has_epe else ()), "error"]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in rows)
    _write_atomic(folder / "summary.csv", text.getvalue())


# ---------------------------------------------------------------------------
# montages


def _axis(sweep: Sweep, keys: Sequence[str]) -> Axis:
    names = dict(zip(sweep.keys, short_names(sweep.keys), strict=True))
    lists = [sweep.values[sweep.keys.index(k)] for k in keys]
    entries = tuple(tuple(label(v) for v in combo) for combo in itertools.product(*lists))
    return Axis(tuple(DISPLAY_NAMES.get(k, names[k]) for k in keys), entries)


def _position(sweep: Sweep, point: GridPoint, keys: Sequence[str]) -> int:
    if not keys:
        return 0
    shape = [len(sweep.values[sweep.keys.index(k)]) for k in keys]
    index = [point.indices[sweep.keys.index(k)] for k in keys]
    return int(np.ravel_multi_index(index, shape))


def _caption(row: dict[str, Any]) -> str:
    if row["status"] != "finished" or row.get("ncc_after") is None:
        return ""
    text = f"NCC {row['ncc_after']:.3f}"
    if row.get("epe_ratio") is not None:
        text += f"  EPE ×{row['epe_ratio']:.2f}"
    return text


def _side_images(configs: Sequence[dict[str, Any]]) -> list[tuple[str, np.ndarray, str]]:
    """The first resolvable pair of input images, the matching captioned with its NCC."""
    for config in configs:
        try:
            reference, matching = (read_image(config[name], name, notify=False)
                                   for name in ("reference", "matching"))
        except (JacregError, KeyError, TypeError):
            continue
        if reference.shape == matching.shape:
            return [("reference", reference, ""),
                    ("matching", matching, f"NCC {ncc(reference, matching):.3f} unregistered")]
    return []


def write_montages(folder: Path, sweep: Sweep, points: Sequence[GridPoint],
                   rows: Sequence[dict[str, Any]], configs: Sequence[dict[str, Any]]) -> None:
    """``montage.png`` (warped images) and ``montage_grid.png`` (meshes) of the sweep."""
    cells = {}
    for point, row in zip(points, rows, strict=True):
        where = (_position(sweep, point, sweep.rows), _position(sweep, point, sweep.columns))
        cells[where] = Cell(row["status"], folder / point.run_id, _caption(row))
    row_axis, column_axis = _axis(sweep, sweep.rows), _axis(sweep, sweep.columns)
    side = _side_images(configs)
    background = side[0][1] if side else None
    for name, kind, what in (("montage.png", "warped", "warped matching images"),
                             ("montage_grid.png", "grid", "final meshes over the reference")):
        plot_montage(folder / name, row_axis, column_axis, cells, side=side, kind=kind,
                     background=background, title=f"{sweep.path.name}: {what}")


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
        inputs += [config[k] for k in ("reference", "matching", "ground_truth") if config.get(k)]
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


def _progress_bar(enabled: bool, total: int, initial: int):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="sweep", unit="run", file=sys.stderr,
                disable=not enabled, dynamic_ncols=True)


def _execute(folder: Path, sweep: Sweep, points: Sequence[GridPoint], tasks: Sequence[_Task],
             outcomes: dict[str, dict[str, Any]], runner: Iterator, bar) -> None:
    """Collect the runner's outcomes, updating the summary and the bar after each run."""
    failed = sum(o["status"] == "failed" for o in outcomes.values())
    try:
        for task, outcome in runner:
            outcomes[task.point.run_id] = outcome
            _record_error(folder, task.point.run_id, outcome)
            failed += outcome["status"] == "failed"
            write_summary(folder, sweep, summary_rows(sweep, points, outcomes))
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(1)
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
        A progress bar over runs and a closing line on stderr.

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
                result = _sweep_locked(sweep, points, folder, inputs, force, progress,
                                       lambda tasks: _runner(tasks, jobs, client))
    finally:
        if client is not None:
            client.close()
    if progress:
        print(f"{folder}: {len(points)} runs ({len(result.ran)} run now, {len(result.reused)} "
              f"reused, {len(result.failed)} failed); summary.csv, montage.png", file=sys.stderr)
    return result


def _sweep_locked(sweep: Sweep, points: Sequence[GridPoint], folder: Path,
                  inputs: Sequence[str | Path], force: bool, progress: bool,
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
    with _progress_bar(progress, len(points), len(points) - len(tasks)) as bar:
        _execute(absolute, sweep, points, tasks, outcomes, runner(tasks), bar)
    rows = summary_rows(sweep, points, outcomes)
    write_summary(folder, sweep, rows)
    write_montages(folder, sweep, points, rows, configs)
    return SweepResult(
        folder, rows,
        ran=[t.point.run_id for t in tasks if outcomes[t.point.run_id]["status"] == "finished"],
        reused=[p.run_id for p in points if outcomes[p.run_id].get("reused")],
        failed=[p.run_id for p in points if outcomes[p.run_id]["status"] == "failed"],
    )
