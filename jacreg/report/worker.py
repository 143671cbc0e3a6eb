"""A second process that draws a run's pictures while the first registers and writes numbers.

``jacreg run`` (the CLI, not the library) starts one :class:`PictureWorker`
before the registration: a fresh interpreter (the ``spawn`` context, so no
OpenCV, OpenBLAS or numba threads are forked) that imports matplotlib and
draws a small figure (fonts, mathtext) while the registration runs on the
other core. When the registration is done the main process sends it the
result and writes ``config.yaml``, ``sad.csv``, ``nodes.npz`` and the data
PNGs while the worker draws the pictures into the same staging folder; it then
waits for the worker's list of failed pictures and finishes the folder
(:func:`jacreg.report.folder.write_result`).

What the user sees does not change: the worker prints nothing (SIGINT is
ignored there, the main process stops it), its warnings are sent back and
issued by the main process, a picture that fails is reported as when drawn
in-process. A worker that cannot be started, dies or answers with an error is
stopped and the pictures are drawn in the main process instead
(:class:`WorkerGone`); the folder is finished only after the pictures either
way, and the staging folder (:func:`jacreg.outputs.staged_folder`) keeps a
run that fails from looking complete.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import warnings
from pathlib import Path

from ..result import Registration

#: Images with fewer pixels than this draw their pictures in the main process: the
#: registration is too short to hide the worker's start (about a second of CPU).
MIN_PIXELS = 128 * 128
#: Environment variable that turns the worker off when set to ``0``.
ENVIRONMENT = "JACREG_PICTURE_WORKER"


class WorkerGone(Exception):
    """The worker could not take or finish the job (died, refused, failed to start)."""


def wanted(shape: tuple[int, ...], pictures: str) -> bool:
    """Whether a run of images of ``shape`` drawing ``pictures`` should use a worker."""
    if os.environ.get(ENVIRONMENT, "") == "0" or pictures == "none":
        return False
    return int(shape[0]) * int(shape[1]) >= MIN_PIXELS


class PictureWorker:
    """One spawned process that draws the pictures of one run (see the module's notes).

    Use :meth:`start`, then :meth:`submit` once, :meth:`failures` once, and
    :meth:`stop` always (it kills a worker still running, e.g. on an error).
    """

    def __init__(self) -> None:
        context = multiprocessing.get_context("spawn")
        self._connection, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child,), name="jacreg-pictures",
                                        daemon=True)
        try:
            self._process.start()
        finally:
            child.close()

    @classmethod
    def start(cls) -> PictureWorker | None:
        """A started worker, or ``None`` where a process cannot be started here."""
        try:
            return cls()
        except (OSError, AssertionError, RuntimeError, ImportError):
            # no semaphores or no fork here, or a daemonic parent (a sweep's pool worker)
            return None

    @property
    def pid(self) -> int | None:
        """The worker's process id."""
        return self._process.pid

    def submit(self, folder: Path, result: Registration) -> None:
        """Send the job: draw ``result``'s pictures into ``folder``.

        Raises
        ------
        WorkerGone
            When the worker is gone or the result cannot be sent.
        """
        try:
            self._connection.send((str(folder), pictures_only(result)))
        except Exception as exc:  # noqa: BLE001 - a broken pipe, or a result that won't pickle
            raise WorkerGone(f"{type(exc).__name__}: {exc}") from None

    def failures(self) -> list[tuple[tuple[str, ...], str]]:
        """Wait for the job; the pictures that failed; the worker's warnings issued here.

        Raises
        ------
        WorkerGone
            When the worker died or failed outside a picture's guard.
        """
        try:
            status, payload, caught = self._connection.recv()
        except (EOFError, OSError) as exc:
            code = self._process.exitcode
            raise WorkerGone(f"it ended (exit status {code})" if code is not None
                             else f"{type(exc).__name__}: {exc}") from None
        for category, message in caught:
            warnings.warn(message, category, stacklevel=2)
        if status != "done":
            raise WorkerGone(payload)
        return payload

    def stop(self) -> None:
        """Kill the worker if it still runs and wait for it (quick, and safe to repeat)."""
        if self._process.pid is not None and self._process.exitcode is None:
            self._process.kill()
        self._process.join()
        self._connection.close()


def pictures_only(result: Registration) -> Registration:
    """``result`` without what no picture draws (the positions of all cycles but the last).

    Keeps what the worker must be sent small: the per-cycle positions are
    ``cycles x H x W x 2`` floats (memory maps of unlinked files in large runs).
    """
    return dataclasses.replace(result, cycle_positions=result.cycle_positions[-1:],
                               cycle_classes=result.cycle_classes[-1:],
                               cycle_crossings=result.cycle_crossings[-1:])


def _warm_up() -> None:
    """Import the pictures' modules and draw one small figure (fonts, mathtext, log ticks)."""
    from . import csp, pictures  # noqa: F401 - the imports are the point
    from .images import new_figure

    fig = new_figure((2, 2))
    ax = fig.add_subplot()
    ax.plot([1, 2], [1, 100])
    ax.set_yscale("log")
    ax.set_title("warm up", fontsize=9)
    fig.canvas.draw()


def _serve(connection) -> None:
    """The worker: warm up, take one job, draw it, send back the failures and warnings."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C
    caught: list = []
    try:
        with warnings.catch_warnings(record=True) as records:
            warnings.simplefilter("always")
            _warm_up()
            records.clear()  # the warm-up's own warnings say nothing about the run
            try:
                folder, result = connection.recv()
            except EOFError:  # stopped before a job came
                return
            from .pictures import draw_pictures

            failures = draw_pictures(Path(folder), result)
            caught = [(w.category, str(w.message)) for w in records]
        reply = ("done", failures, caught)
    except BaseException as exc:  # noqa: BLE001 - reported to the main process, not printed
        reply = ("error", f"{type(exc).__name__}: {exc}", caught)
    try:
        connection.send(reply)
    except OSError:
        pass  # the main process is gone
    finally:
        connection.close()
