"""Compiled kernels of the iteration (numba): fused per-node passes over row bands.

The numpy path of :mod:`jacreg.core.objectives`, :mod:`jacreg.core.optimizer`,
:mod:`jacreg.core.regularizers` and :mod:`jacreg.core.mesh` is bound by memory
bandwidth: every vector operation is one more pass over the mesh. Here each
node's arithmetic (bilinear sampling of the eight reference fields, the
objective, the intensity term, the normalisation, and for the RK4 step all four
evaluations) is one pass, with the rows split among threads (``prange``).
Every output element is written by the thread of its row only, and row sums
are added up in row order afterwards, so results do not depend on the number
of threads.

The numpy path stays the reference and the fallback: the kernels are used
where :func:`available` says so (numba importable, ``JACREG_KERNELS`` not
``0``, the run's ``optimize.compiled`` on, meshes of at least :data:`MIN_NODES`
nodes), and only for the built-in objectives (:data:`OBJECTIVE_CODES`), which
they reproduce to float32 rounding (``tests/test_kernels.py``). The arithmetic is float32, as on the
numpy path, with the operations in another order. Kernels compile on their
first call (so a run compiles only the kernels it uses) and are cached on disk
(``cache=True``).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import importlib
import importlib.util
import os
import threading
import warnings

from ..errors import JacregNotice

#: Whether numba is installed (found without importing it: importing numba costs about half a
#: second, which a run on the numpy path, the default, need not pay).
HAVE_NUMBA = importlib.util.find_spec("numba") is not None

#: Objective codes of the kernels, by the class name of the objective.
NGF, NORMALIZED_DETERMINANT, DETERMINANT = 0, 1, 2
OBJECTIVE_CODES = {"NormalizedGradientField": NGF,
                   "NormalizedDeterminant": NORMALIZED_DETERMINANT,
                   "Determinant": DETERMINANT}


#: Meshes with fewer nodes take the numpy path: there a kernel's fixed costs (waking the
#: threads, loading it in a fresh process, compiling it on a machine's first run) outweigh
#: what fusing saves, and small runs (``make run``'s 32 px example, the samples up to 128 px)
#: load nothing. 2^17 (a 362 px square): on the 256 px scaling pair (a full-size mesh of
#: 2^16 nodes) the kernels took 0.90-1.04x the numpy path's time in one process (A/B, load
#: 4.6-5), not a clear gain against the ~0.5 s a fresh process pays to load them; at 512 px
#: (2^18) 0.85-0.95x.
MIN_NODES = 1 << 17


#: Whether the kernels run when ``JACREG_KERNELS`` is not set (and the run's
#: ``optimize.compiled`` permits them, :func:`permitted`). Off: they do not pay for a run in
#: a fresh process. On numba's ``workqueue`` layer (:data:`THREADING_LAYER`) they took 0.92x
#: the numpy path's time at 512 px and 0.98x at 1024 px inside a warm process (load about
#: 1), but a fresh process pays about 0.5-0.8 s to load them from numba's cache, so one
#: ``jacreg.register`` of a 512 px or 1024 px pair in a fresh process took the same time
#: either way (4.16 against 4.12 s, 9.6 against 9.7 s, medians of alternating runs), and a
#: machine's first large run compiles them for about 14 s. ``JACREG_KERNELS=1`` turns them
#: on (worth it for many large pairs in one process: ``jacreg batch``, a notebook). With
#: the ``omp`` layer the threads spin between calls, and under load a run took 1.15-1.4x the
#: numpy path's time. The thesis preset pins the numpy path (``optimize.compiled: false``):
#: its long chaotic runs drift apart with the kernels' float32 operation order.
ENABLED_BY_DEFAULT = False

#: Whether the run in this context permits the kernels (``optimize.compiled``; see
#: :func:`permitted`); None outside a run.
_PERMITTED: contextvars.ContextVar[bool | None] = contextvars.ContextVar(
    "jacreg_kernels_permitted", default=None)


@contextlib.contextmanager
def permitted(allowed: bool):
    """Within the block, the kernels run only if ``allowed`` (a run's ``optimize.compiled``).

    The core's functions decide per call (:func:`available`) without the run's
    settings; the schedule and the cycle loop set this around their work, so that
    a run with ``optimize.compiled: false`` (the thesis preset) stays on the numpy
    path in every evaluation. A context variable: runs in other threads keep
    their own setting.
    """
    token = _PERMITTED.set(bool(allowed))
    try:
        yield
    finally:
        _PERMITTED.reset(token)


def available(nodes: int | None = None) -> bool:
    """Whether the compiled kernels are used (for a mesh of ``nodes`` nodes).

    numba must be importable and the mesh at least :data:`MIN_NODES` nodes.
    ``JACREG_KERNELS=0`` keeps the numpy path everywhere. Within a run
    (:func:`permitted`) that permits them they are used when ``JACREG_KERNELS=1``
    or it is unset (:data:`ENABLED_BY_DEFAULT`); a run that does not permit them
    never uses them; outside a run (a core function called directly, the one
    evaluation of the results after a run) only with ``JACREG_KERNELS=1``.
    """
    setting = os.environ.get("JACREG_KERNELS", "")
    run = _PERMITTED.get()
    if not HAVE_NUMBA or setting == "0" or run is False:
        return False
    if setting != "1" and not (run and ENABLED_BY_DEFAULT):
        return False
    return nodes is None or nodes >= MIN_NODES


def objective_code(objective) -> int:
    """The kernel code of ``objective``, or -1 where only the numpy path knows it.

    Matched on the exact class, so a subclass with its own arithmetic (a new
    objective appended to the registry) never runs a kernel meant for its base.
    """
    return OBJECTIVE_CODES.get(type(objective).__name__, -1) if type(objective).__module__ \
        == "jacreg.core.objectives" else -1


#: The threading layer ``jacreg run`` (and the bench, and the tests) choose for numba, as
#: ``NUMBA_THREADING_LAYER`` before numba loads (:func:`jacreg.cli.main`): ``workqueue``,
#: whose threads sleep between kernels. With ``omp`` they spin, and a run under load took up
#: to 1.4x the numpy path's time and 1.8x its CPU (:data:`ENABLED_BY_DEFAULT`). The library
#: does not choose for the process it runs in (a program's own numba functions share the
#: layer, and ``workqueue`` ends a process on concurrent launches): there numba's default
#: applies unless the environment names one.
THREADING_LAYER = "workqueue"

#: Serialises the kernel launches of several Python threads: numba's ``workqueue`` layer
#: (the one ``jacreg run`` selects, :data:`THREADING_LAYER`) ends the process when two threads
#: launch parallel kernels at once; each kernel uses both cores anyway.
_LAUNCH = threading.Lock()
#: Whether this process has said that it compiles the kernels (once per process).
_NOTICE_GIVEN = False


def _notice_if_cold(module, name: str) -> None:
    """One :class:`~jacreg.errors.JacregNotice` when kernel ``name`` is not in numba's cache.

    A machine's first large run compiles the kernels it uses (about 13 s of CPU for
    all of them, once; later runs load them in about 0.6 s): the user is told rather
    than left waiting without a word. Once per process.
    """
    global _NOTICE_GIVEN
    if _NOTICE_GIVEN or not module.cold(name):
        return
    _NOTICE_GIVEN = True
    warnings.warn("compiling jacreg's kernels for this machine (once, about 13 s; later runs "
                  "load them from numba's cache; JACREG_KERNELS=0 skips them)", JacregNotice,
                  stacklevel=3)


@functools.cache
def _kernel(name: str):
    """The compiled kernel ``name``, wrapped so that only one thread launches at a time."""
    module = importlib.import_module("jacreg.core._compiled")
    _notice_if_cold(module, name)
    compiled = getattr(module, name)

    @functools.wraps(compiled)
    def launch(*args):
        with _LAUNCH:
            return compiled(*args)

    return launch


def __getattr__(name: str):
    """The compiled kernels (``evaluate_kernel``, ``rk4_kernel``, ...), imported on first use.

    They live in :mod:`jacreg.core._compiled`, which imports numba; only a run that uses
    a kernel loads it.
    """
    if name.endswith("_kernel"):
        return _kernel(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
