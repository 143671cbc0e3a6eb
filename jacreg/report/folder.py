"""The output folder of a run: ``config.yaml``, ``sad.csv``, ``nodes.npz``, ``metrics.json``, PNGs.

:func:`write_result` writes them in the order that keeps a partial folder from
looking complete; the pictures are :mod:`.pictures`' jobs (drawn by :mod:`.images`,
:mod:`.mesh`, :mod:`.curves`, :mod:`.field` and :mod:`.csp`), imported only when
drawing, in this process or in a :mod:`.worker`, so writing numbers needs no matplotlib.
"""

from __future__ import annotations

import csv
import logging
import os
import warnings
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..config import dump_yaml
from ..core.nullset import label_regions
from ..errors import JacregWarning
from ..io import write_json, write_png
from ..result import HISTORY_COLUMNS, Registration
from .worker import PictureWorker, WorkerGone, job


def write_history(path: Path, history: list[dict]) -> None:
    """``sad.csv``: one row per iteration of every cycle."""
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=HISTORY_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(history)


def write_nodes(path: Path, result: Registration) -> None:
    """``nodes.npz``: positions, the dense field, and the decomposition per cycle end."""
    labels = [label_regions(classes)[0] for classes in result.cycle_classes]
    crossings = result.cycle_crossings
    owners = [np.full(len(points), index, dtype=np.int32) for index, points in enumerate(crossings)]
    _savez_fast(
        path,
        original=result.original.astype(np.float32),
        final=result.final.astype(np.float32),
        field=result.field.astype(np.float32),
        covered=result.rendering.covered,
        cycle_positions=np.stack(result.cycle_positions).astype(np.float32),
        cycle_blur=np.array([c.blur for c in result.cycles], dtype=np.int32),
        region_labels=np.stack(labels) if labels else np.zeros((0,) + result.original.shape[:2]),
        crossings=np.concatenate(crossings).astype(np.float32) if crossings else np.zeros((0, 2)),
        crossings_cycle=np.concatenate(owners) if owners else np.zeros(0, np.int32),
    )


def _savez_fast(path: Path, **arrays: np.ndarray) -> None:
    """:func:`numpy.savez_compressed`, but deflating only the arrays that compress.

    The same ``.npz`` for :func:`numpy.load` (a zip may mix stored and
    deflated members). Labels, masks and cycle numbers shrink tenfold at zlib
    level 1; the float positions of a deformed mesh and the crossings barely
    shrink (to about 0.87) and cost half a second of zlib at 256 px, so they
    are stored as they are. :func:`_compresses` decides on a sample.
    """
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as npz:
        for name, array in arrays.items():
            array = np.asanyarray(array)
            # a member named by a string takes the archive's compression when opened
            npz.compression = zipfile.ZIP_DEFLATED if _compresses(array) else zipfile.ZIP_STORED
            with npz.open(f"{name}.npy", "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, array, allow_pickle=False)


#: A member is deflated when a sample of it shrinks below this fraction of its size.
DEFLATE_BELOW = 0.75
#: Bytes of each of three places (start, middle, end) of an array that make the sample.
DEFLATE_SAMPLE = 1 << 15


def _compresses(array: np.ndarray) -> bool:
    """Whether zlib (level 1) shrinks ``array`` below :data:`DEFLATE_BELOW` of its size.

    Judged on three slices of its bytes (start, middle, end), so the test costs
    microseconds whatever the array's size; a small array is always deflated.
    """
    data = np.ascontiguousarray(array).reshape(-1).view(np.uint8)
    if data.size <= 3 * DEFLATE_SAMPLE:
        return True
    middle = data.size // 2
    sample = np.concatenate([data[:DEFLATE_SAMPLE], data[middle:middle + DEFLATE_SAMPLE],
                             data[-DEFLATE_SAMPLE:]]).tobytes()
    return len(zlib.compress(sample, 1)) < DEFLATE_BELOW * len(sample)


#: Raw-size PNGs that are data: ``warped.png`` always, the preprocessed pair unless ``none``.
DATA_PNGS = ("warped.png", "reference.png", "matching.png")


def __getattr__(name: str):
    # the drawing jobs live in .pictures, imported (with matplotlib) only when drawing
    if name in ("picture_jobs", "BASIC_PICTURES"):
        from . import pictures

        return getattr(pictures, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def write_pictures(folder: Path, result: Registration, log: logging.Logger | None = None,
                   workers: Sequence[PictureWorker] = ()) -> list[str]:
    """The PNGs of a run (see the README's output list); returns the names skipped.

    ``output.pictures`` picks them: ``all``; ``basic`` (:data:`.pictures.BASIC_PICTURES`
    and the data PNGs); ``none`` (``warped.png`` only, which is data). Every
    optional picture is drawn in its own guard: one that fails (a
    ``MemoryError``, any error of matplotlib or OpenCV) is logged, reported as
    a warning and skipped, its partial file removed; the run stays complete.

    With ``workers`` (a :class:`~.worker.PictureWorker` already sent the job, or
    none) the optional pictures are the worker's: this writes the data PNGs and
    waits for its list of failures. A worker that is gone is stopped and logged,
    and the pictures are drawn here instead.
    """
    choice = result.config.output.pictures
    write_png(folder / "warped.png", result.warped)
    if choice == "none":
        return []
    write_png(folder / "reference.png", result.reference_pre)
    write_png(folder / "matching.png", result.matching_pre)
    failures, drawn = [], False
    for worker in workers:  # none or one: a worker draws all the optional pictures
        try:
            failures += worker.failures()
            drawn = True
        except WorkerGone as exc:
            worker.stop()  # nothing of it writes into the folder while they are redrawn
            _worker_gone(log, exc)
    if not drawn:
        from .pictures import draw_pictures

        failures += draw_pictures(folder, result)
    skipped: list[str] = []
    for names, reason in failures:
        _skip(log, names, reason)
        skipped.extend(names)
    return skipped


def _worker_gone(log: logging.Logger | None, exc: WorkerGone) -> None:
    if log is not None:
        log.warning("picture worker: %s; drawing its pictures in the main process", exc)


def _skip(log: logging.Logger | None, names: Sequence[str], reason: str) -> None:
    message = f"picture {', '.join(names)} skipped: {reason}"
    if log is not None:
        log.warning("%s", message)
    warnings.warn(message, JacregWarning, stacklevel=3)


def _submitted(workers: Sequence[PictureWorker], folder: Path, result: Registration,
               log: logging.Logger) -> list[PictureWorker]:
    """The ``workers`` that took the job of drawing ``result``'s pictures (the others stopped)."""
    if not workers or result.config.output.pictures == "none":
        return []
    try:
        task = job(folder, result)
    except WorkerGone as exc:
        for worker in workers:
            worker.stop()
        _worker_gone(log, exc)
        return []
    taken = []
    for worker in workers:
        try:
            worker.submit(task)
            taken.append(worker)
        except WorkerGone as exc:
            worker.stop()
            _worker_gone(log, exc)
    return taken


def write_result(folder: Path, result: Registration, log: logging.Logger,
                 workers: Sequence[PictureWorker] = ()) -> None:
    """Write every output file of a run into ``folder`` (which exists).

    Order matters. ``metrics.json`` is how a sweep recognises a finished run,
    so it is written after the numbers (``config.yaml``, ``config_used.yaml``,
    ``sad.csv``, ``nodes.npz``) and before the pictures: a picture stage that fails or runs
    out of memory cannot cost the registration. The first ``metrics.json`` has
    ``pictures_skipped: null`` (the pictures are not drawn yet); after the
    pictures it is replaced atomically by the final one with the list of the
    pictures skipped (empty when none). What keeps partial results from ever
    looking complete is the staging folder (:func:`jacreg.io.staged_folder`):
    ``folder`` is a hidden ``.NAME.partial-*`` sibling until every file is
    written, so a run killed mid-way never leaves a ``metrics.json`` under the
    output's own name.

    With ``workers`` (:mod:`.worker`) the pictures are sent to them first and
    drawn while the numbers are written here; the final ``metrics.json`` still
    waits for them. The caller stops the workers (also when this raises).
    """
    workers = _submitted(workers, folder, result, log)
    (folder / "config.yaml").write_text(dump_yaml(result.config), encoding="utf-8")
    (folder / "config_used.yaml").write_text(dump_yaml(result.config_used or result.config),
                                             encoding="utf-8")
    write_history(folder / "sad.csv", result.history)
    write_nodes(folder / "nodes.npz", result)
    write_json(folder / "metrics.json", {**result.metrics, "pictures_skipped": None})
    skipped = write_pictures(folder, result, log, workers)
    result.metrics["pictures_skipped"] = skipped
    staged = folder / ".metrics.json.tmp"
    write_json(staged, result.metrics)
    os.replace(staged, folder / "metrics.json")
    log.info("wrote %s", ", ".join(sorted(p.name for p in folder.iterdir())))
