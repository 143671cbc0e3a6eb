"""Couplings: how a mode couples the mesh across the nullset (``mode``, METHOD section 4).

``global`` regularizes over the whole mesh; the local modes decouple the
regions of the nullset decomposition, frozen at the cycle start
(``local-rigid``) or recomputed from the current determinants every iteration
(``local-non-rigid``). The cycle loop (:func:`jacreg.core.optimizer.run_cycle`)
asks its coupling, looked up once in :data:`COUPLINGS`, at the three points
where the modes differ.
"""

from __future__ import annotations

import numpy as np

from .nullset import Decomposition, decompose, sign_classes
from .objectives import Evaluation


class Coupling:
    """The mesh coupled everywhere (``global``); the base of the local modes.

    Attributes
    ----------
    decoupled : bool
        Neighbours across the nullset are decoupled: the regularizers get the
        cycle's decomposition (None otherwise).
    """

    decoupled = False

    def iteration_decomposition(self, decomposition: Decomposition, iteration: int,
                                current: Evaluation, positions: np.ndarray,
                                classes: np.ndarray, near_zero: float) -> Decomposition:
        """The decomposition of iteration ``iteration`` (``classes``: those of the last record)."""
        return decomposition

    def classes_after(self, current: Evaluation, decomposition: Decomposition,
                      near_zero: float) -> np.ndarray:
        """The sign classes after an iteration's move (the ones its record counts)."""
        return sign_classes(current.det, near_zero)

    def final_decomposition(self, current: Evaluation, positions: np.ndarray,
                            classes: np.ndarray, decomposition: Decomposition,
                            near_zero: float) -> Decomposition:
        """The decomposition at the cycle's end (``classes``: those of the last record)."""
        return decompose(current.det, positions, near_zero, classes)


class FrozenNullset(Coupling):
    """``local-rigid``: the regions of the cycle start stay decoupled all cycle."""

    decoupled = True

    def classes_after(self, current, decomposition, near_zero):
        return decomposition.classes

    def final_decomposition(self, current, positions, classes, decomposition, near_zero):
        return decomposition


class MovingNullset(Coupling):
    """``local-non-rigid``: the regions follow the determinants of every iteration."""

    decoupled = True

    def iteration_decomposition(self, decomposition, iteration, current, positions, classes,
                                near_zero):
        if iteration == 1:  # the cycle start's decomposition is the current one
            return decomposition
        return decompose(current.det, positions, near_zero, classes)


#: The couplings by their config name (``mode``).
COUPLINGS: dict[str, Coupling] = {
    "global": Coupling(),
    "local-rigid": FrozenNullset(),
    "local-non-rigid": MovingNullset(),
}


def coupling_of(mode: str) -> Coupling:
    """The :class:`Coupling` of ``mode`` (see :data:`COUPLINGS`)."""
    try:
        return COUPLINGS[mode]
    except KeyError:
        raise ValueError(f"unknown mode {mode!r}; one of {', '.join(COUPLINGS)}") from None
