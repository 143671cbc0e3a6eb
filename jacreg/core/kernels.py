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
where :func:`available` says so (numba importable, ``JACREG_KERNELS=1``,
meshes of at least :data:`MIN_NODES` nodes), and only for the
built-in objectives (:data:`OBJECTIVE_CODES`), which they reproduce to float32
rounding (``tests/test_kernels.py``). The arithmetic is float32, as on the
numpy path, with the operations in another order. Kernels compile on their
first call (so a run compiles only the kernels it uses) and are cached on disk
(``cache=True``).
"""

from __future__ import annotations

import importlib
import importlib.util
import os

#: Whether numba is installed (found without importing it: importing numba costs about half a
#: second, which a run on the numpy path, the default, need not pay).
HAVE_NUMBA = importlib.util.find_spec("numba") is not None

#: Objective codes of the kernels, by the class name of the objective.
NGF, NORMALIZED_DETERMINANT, DETERMINANT = 0, 1, 2
OBJECTIVE_CODES = {"NormalizedGradientField": NGF,
                   "NormalizedDeterminant": NORMALIZED_DETERMINANT,
                   "Determinant": DETERMINANT}


#: Meshes with fewer nodes take the numpy path: there a kernel's fixed costs (waking the
#: threads, and compiling it on a machine's first run) outweigh what fusing saves, and
#: small runs (``make run``'s 32 px example, the samples up to 128 px) compile nothing.
MIN_NODES = 1 << 15


#: Whether the kernels run when ``JACREG_KERNELS`` is not set. Off for now: on the idle
#: 2-core machine two threads made an iteration at 512 px 1.3-1.6x faster than the numpy
#: path, but while other jobs kept the load above the cores they were 1.5-2x slower (one
#: thread at par), and their float32 operation order lets long chaotic runs (the thesis
#: preset at 256 px) drift apart; off keeps the default results bit for bit.
ENABLED_BY_DEFAULT = False


def available(nodes: int | None = None) -> bool:
    """Whether the compiled kernels are used (for a mesh of ``nodes`` nodes).

    numba must be importable and ``JACREG_KERNELS=1`` set (or unset with
    :data:`ENABLED_BY_DEFAULT`), and the mesh at least :data:`MIN_NODES` nodes;
    ``JACREG_KERNELS=0`` keeps the numpy path.
    """
    setting = os.environ.get("JACREG_KERNELS", "")
    if not HAVE_NUMBA or setting == "0" or (setting != "1" and not ENABLED_BY_DEFAULT):
        return False
    return nodes is None or nodes >= MIN_NODES


def objective_code(objective) -> int:
    """The kernel code of ``objective``, or -1 where only the numpy path knows it.

    Matched on the exact class, so a subclass with its own arithmetic (a new
    objective appended to the registry) never runs a kernel meant for its base.
    """
    return OBJECTIVE_CODES.get(type(objective).__name__, -1) if type(objective).__module__ \
        == "jacreg.core.objectives" else -1


def __getattr__(name: str):
    """The compiled kernels (``evaluate_kernel``, ``rk4_kernel``, ...), imported on first use.

    They live in :mod:`jacreg.core._compiled`, which imports numba; only a run that uses
    a kernel loads it.
    """
    if name.endswith("_kernel"):
        return getattr(importlib.import_module("jacreg.core._compiled"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
