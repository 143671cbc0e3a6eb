"""A second process that draws a run's pictures while the first registers and writes numbers.

``jacreg run`` (the CLI, not the library) starts one :class:`PictureWorker`
before the registration: a fresh interpreter (``python -m`` this module; no
fork of the main process, whose OpenCV, OpenBLAS or numba threads would not
survive it) that imports matplotlib and draws a small figure (fonts, mathtext)
while the registration runs on the other core. When the registration is done
the main process sends the result (pickled, to the worker's stdin) and writes
``config.yaml``, ``sad.csv``, ``nodes.npz`` and the data PNGs while the worker
draws the pictures into the same staging folder; it then waits for the reply
(the failed pictures and the warnings, pickled, on the worker's stdout) and
finishes the folder (:func:`jacreg.report.folder.write_result`).

For all the pictures (``output.pictures: all``) the worker draws in two parts on
the two cores, shared by their measured cost (:func:`jacreg.report.pictures.parts_of`):
it forks itself once
the job has come, warmed up, with one thread only (its BLAS and OpenCV are
kept single-threaded, and it forks only if ``/proc`` shows a single thread),
so the second part costs no second start. A part whose process dies is drawn
by the other.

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

import contextlib
import dataclasses
import os
import pickle
import signal
import subprocess
import sys
import threading
import warnings
from pathlib import Path

from ..result import Registration
from ..sizing import usable_cores

#: Images with fewer pixels than this draw their pictures in the main process: the
#: registration is too short to hide the worker's start (about a second of CPU).
MIN_PIXELS = 128 * 128
#: Images with more pixels than this draw their pictures in the main process: the copy of
#: the result sent to a worker would cost more memory than the seconds it saves are worth.
MAX_PIXELS = 2048 * 2048
#: Environment variable: ``0`` turns the worker off, ``1`` ignores the load (see
#: :func:`worker_count`), unset decides by size and load.
ENVIRONMENT = "JACREG_PICTURE_WORKER"


class WorkerGone(Exception):
    """The worker could not take or finish the job (died, refused, failed to start)."""


def worker_count(shape: tuple[int, ...], pictures: str) -> int:
    """How many workers (0 or 1) a run of images of ``shape`` drawing ``pictures`` should use.

    None for images of fewer than :data:`MIN_PIXELS` or more than :data:`MAX_PIXELS`
    pixels, ``output.pictures: none``, ``JACREG_PICTURE_WORKER=0``, or when no core is
    free (:func:`core_free`; ``JACREG_PICTURE_WORKER=1`` skips this check, for A/B
    timings).
    """
    setting = os.environ.get(ENVIRONMENT, "").strip().lower()
    setting = {"false": "0", "no": "0", "off": "0", "true": "1", "yes": "1", "on": "1"}.get(
        setting, setting)
    pixels = int(shape[0]) * int(shape[1])
    if (setting == "0" or pictures == "none" or not MIN_PIXELS <= pixels <= MAX_PIXELS
            or (setting != "1" and not core_free())):
        return 0
    return 1


#: A core counts as free while the other processes' demand stays this far below the cores.
FREE_CORE = 0.5
#: Readings of the run queue (``/proc/loadavg``) that :func:`busy_cores` averages, and the
#: pause between two (s): 5 readings take about 10 ms, against a worker's second of CPU.
RUN_QUEUE_SAMPLES, RUN_QUEUE_PAUSE_S = 5, 0.002
#: Where Linux states the run queue: the 4th field of this file is ``running/total`` tasks.
LOADAVG = "/proc/loadavg"


def busy_cores() -> float | None:
    """How many cores other tasks are using now: the run queue less this process, averaged.

    The 4th field of ``/proc/loadavg`` counts the tasks running or ready to run at the
    moment of reading, this one included (hence less 1). Unlike the load averages it
    does not lag: right after a heavy job the machine reads idle at once, where the
    1-minute average still showed it busy for a minute or more and kept the worker
    off. :data:`RUN_QUEUE_SAMPLES` readings are averaged, so that one short-lived
    task does not decide. None where the file is not there or not understood.
    """
    import time

    readings = []
    for sample in range(RUN_QUEUE_SAMPLES):
        if sample:
            time.sleep(RUN_QUEUE_PAUSE_S)
        try:
            with open(LOADAVG, encoding="ascii") as handle:
                running = int(handle.read().split()[3].split("/")[0])
        except (OSError, ValueError, IndexError):
            return None
        readings.append(max(running - 1, 0))
    return sum(readings) / len(readings)


def core_free() -> bool:
    """Whether a core is free for a worker: other tasks' demand under the cores less FREE_CORE.

    The demand is the run queue now (:func:`busy_cores`), or where that is not known
    the 1-minute load average. A worker pays only beside the registration, on a core
    nothing else wants: on a busy machine its start (about a second of CPU) and its
    drawing compete with the registration and with each other, and the whole command
    took longer than drawing in one process (measured at a load of 3.7 on 2 cores).
    """
    cores = usable_cores()
    busy = busy_cores()
    if busy is None:
        try:
            busy = os.getloadavg()[0]
        except (AttributeError, OSError):
            return False  # not known: stay in one process
    return busy < cores - FREE_CORE


def start_workers(count: int) -> list[PictureWorker]:
    """``count`` started workers (fewer where a process cannot be started here)."""
    workers = [PictureWorker.start() for _ in range(count)]
    return [worker for worker in workers if worker is not None]


def job(folder: Path, result: Registration) -> bytes:
    """The job a worker is sent: the folder and the result, pickled (once for all workers).

    Raises
    ------
    WorkerGone
        When the result cannot be pickled (then no worker can take it).
    """
    try:
        return pickle.dumps((str(folder), pictures_only(result)),
                            protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as exc:  # noqa: BLE001 - whatever pickle raises, the pictures are drawn here
        raise WorkerGone(f"{type(exc).__name__}: {exc}") from None


#: How the worker starts: this module run as ``__main__`` with the package that the main
#: process runs first on ``sys.path`` (argument 1) and without the current directory, which
#: ``python -m`` would put first: a ``jacreg`` folder there (an older checkout) must not be
#: the one the worker imports.
BOOTSTRAP = ("import runpy, sys; root = sys.argv.pop(1); "
             "sys.path[:] = [root] + [p for p in sys.path if p not in ('', root)]; "
             "runpy.run_module('jacreg.report.worker', run_name='__main__', alter_sys=True)")

#: The worker's environment besides the main process's: single-threaded BLAS (it forks).
SINGLE_THREADED = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class PictureWorker:
    """One child process that draws the pictures of one run (see the module's notes).

    Use :meth:`start`, then :meth:`submit` once, :meth:`failures` once, and
    :meth:`stop` always (it kills a worker still running, e.g. on an error).
    """

    def __init__(self) -> None:
        self._finished = False  # it replied "done": it and its fork have exited or will
        # a fresh interpreter on this module (not multiprocessing's spawn, which would run
        # the main script again in the child: ``python -m jacreg`` has no __main__ guard)
        self._stopped = False  # reaped: its process group id may belong to another now
        # stderr goes nowhere: whatever the worker has to say comes back in its reply, and
        # a worker that dies is reported in run.log (never a traceback on the user's screen)
        self._process = subprocess.Popen(
            [sys.executable, "-c", BOOTSTRAP, str(Path(__file__).resolve().parents[2])],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
            start_new_session=True, env={**os.environ, **SINGLE_THREADED})

    @classmethod
    def start(cls) -> PictureWorker | None:
        """A started worker, or ``None`` where a process cannot be started here."""
        try:
            return cls()
        except (OSError, ValueError, TypeError, subprocess.SubprocessError):
            return None  # no interpreter to start (sys.executable empty), no processes left

    @property
    def pid(self) -> int:
        """The worker's process id."""
        return self._process.pid

    def submit(self, task: bytes) -> None:
        """Send the job (:func:`job`): draw the result's pictures into the folder.

        The worker reads it at once (in a thread), so this returns while the
        worker may still be warming up.

        Raises
        ------
        WorkerGone
            When the worker is gone or the result cannot be sent.
        """
        try:
            self._process.stdin.write(task)
            self._process.stdin.close()
        except (OSError, ValueError) as exc:  # a broken pipe: it died
            raise WorkerGone(f"{type(exc).__name__}: {exc}") from None

    def failures(self) -> list[tuple[tuple[str, ...], str]]:
        """Wait for the job; the pictures that failed; the worker's warnings issued here.

        Raises
        ------
        WorkerGone
            When the worker died or failed outside a picture's guard.
        """
        try:
            status, payload, caught = pickle.load(self._process.stdout)
        except Exception as exc:  # noqa: BLE001 - EOF (it died) or a garbled reply
            self.stop()
            code = self._process.returncode
            raise WorkerGone(f"it ended with exit status {code}" if code
                             else f"{type(exc).__name__}: {exc}") from None
        for category, message in caught:
            warnings.warn(message, category, stacklevel=2)
        if status != "done":
            raise WorkerGone(payload)
        self._finished = True
        return payload

    def stop(self) -> None:
        """Kill the worker and its fork unless they finished the job, wait; safe to repeat.

        The fork may outlive a worker killed from outside: its process group
        (``start_new_session``; the group's id stays reserved while it has a
        member) is killed, so nothing of it writes into the folder afterwards.
        """
        if self._stopped:
            return
        if not self._finished:
            with contextlib.suppress(OSError):
                os.killpg(self._process.pid, signal.SIGKILL)
        self._process.wait()
        self._stopped = True
        for pipe in (self._process.stdin, self._process.stdout):
            with contextlib.suppress(OSError):
                pipe.close()


def pictures_only(result: Registration) -> Registration:
    """``result`` without what no picture draws, to keep what the worker is sent small.

    Dropped: the positions of every cycle (``cycles x H x W x 2`` floats, memory maps
    of unlinked files in large runs), the mesh's start, the first determinants, the
    last decomposition, all cycles' classes and crossings but the last, the matching
    mask. The pictures read only the other fields (:func:`.pictures.picture_jobs`).
    """
    return dataclasses.replace(
        result, cycle_positions=[], original=result.original[:0], det_initial=None,
        decomposition_last=None, cycle_classes=result.cycle_classes[-1:],
        cycle_crossings=result.cycle_crossings[-1:], matching_mask=None)


def _warm_up() -> None:
    """Import the pictures' modules and draw one small figure (fonts, mathtext, log ticks)."""
    import cv2

    cv2.setNumThreads(1)  # no OpenCV thread pool: the worker forks (two processes, two cores)
    from . import csp, pictures  # noqa: F401 - the imports are the point
    from .images import new_figure

    fig = new_figure((2, 2))
    ax = fig.add_subplot()
    ax.plot([1, 2], [1, 100])
    ax.set_yscale("log")
    ax.set_title("warm up", fontsize=9)
    fig.canvas.draw()


def _single_threaded() -> bool:
    """Whether this process runs one thread (Linux's ``/proc``; elsewhere: not known, no)."""
    try:
        return len(os.listdir("/proc/self/task")) == 1
    except OSError:
        return False


def _draw(folder: Path, result: Registration) -> tuple[list, list]:
    """Draw ``result``'s pictures, in two processes when they pay; (failures, warnings)."""
    from .pictures import draw_pictures

    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        two = (result.config.output.pictures == "all" and hasattr(os, "fork")
               and _single_threaded())
        if not two:
            failures = draw_pictures(folder, result)
        else:
            failures = _draw_in_two(folder, result)
        caught = [(w.category, str(w.message)) for w in records]
    return failures, caught


def _draw_in_two(folder: Path, result: Registration) -> list:
    """Part 0 in a forked child, part 1 here; a child that dies leaves its part to this one."""
    from .pictures import draw_pictures

    read, write = os.pipe()
    child = os.fork()
    if child == 0:  # the child: draw part 0, send its failures and warnings, leave at once
        os.close(read)
        status = 1
        try:
            with warnings.catch_warnings(record=True) as records:
                warnings.simplefilter("always")
                failures = draw_pictures(folder, result, 0, 2)
            with os.fdopen(write, "wb") as pipe:
                pickle.dump((failures, [(w.category, str(w.message)) for w in records]), pipe)
            status = 0
        finally:
            os._exit(status)  # never the parent's clean-up (atexit, buffers) twice
    os.close(write)
    failures = draw_pictures(folder, result, 1, 2)
    with os.fdopen(read, "rb") as pipe:
        try:
            theirs, caught = pickle.load(pipe)
        except Exception:  # noqa: BLE001 - the child died: its part is drawn here
            theirs, caught = draw_pictures(folder, result, 0, 2), []
    os.waitpid(child, 0)
    for category, message in caught:
        warnings.warn(message, category, stacklevel=1)
    return theirs + failures


def _serve() -> None:
    """The worker: warm up, take one job from stdin, draw it, reply on stdout."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the main process handles Ctrl-C
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # a stray print goes to stderr, never into the replies
    job: list[bytes] = []
    # read the job as it comes, so the main process does not wait for the warm-up
    reader = threading.Thread(target=lambda: job.append(sys.stdin.buffer.read()), daemon=True)
    reader.start()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the warm-up's warnings say nothing about the run
            _warm_up()
        reader.join()
        if not job[0]:  # stopped before a job came
            return
        folder, result = pickle.loads(job[0])
        del job[:]
        failures, caught = _draw(Path(folder), result)
        reply = ("done", failures, caught)
    except BaseException as exc:  # noqa: BLE001 - reported to the main process, not printed
        reply = ("error", f"{type(exc).__name__}: {exc}", [])
    with contextlib.suppress(OSError):  # the main process may be gone
        pickle.dump(reply, replies)
        replies.close()


if __name__ == "__main__":
    _serve()
    sys.stderr.flush()
    os._exit(0)  # the pictures are written and closed: skip the interpreter's slow teardown
