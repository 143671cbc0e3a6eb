"""Decomposition of the mesh along the nullset of the determinant d (METHOD section 4).

Nodes fall into three sign classes of their determinant: negative (-1),
positive (+1) and near zero (0, ``|d| <= near_zero``). A mesh connection whose
two nodes have strictly opposite signs is crossed by the nullset; its boundary
node sits at the linear zero crossing between the two positions. Near-zero
nodes never create crossings, so noise around ``d = 0`` does not shatter the
decomposition.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: The 8-neighbourhood as (dy, dx); the first four are the "forward" half.
OFFSETS: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 0), (1, 1), (1, -1),
    (0, -1), (-1, 0), (-1, -1), (-1, 1),
)


def sign_classes(det: np.ndarray, near_zero: float) -> np.ndarray:
    """Sign class per node: -1, +1, or 0 where ``|d| <= near_zero``."""
    classes = np.sign(det).astype(np.int8)
    classes[np.abs(det) <= near_zero] = 0
    return classes


@dataclass(frozen=True)
class Decomposition:
    """What the regularization needs to decouple regions.

    ``det`` and ``positions`` are the determinants and node positions the
    crossings were computed from: frozen at the cycle start in local-rigid mode,
    the current ones in local-non-rigid mode.
    """

    classes: np.ndarray  # int8 (H, W)
    det: np.ndarray  # (H, W)
    positions: np.ndarray  # (H, W, 2)


def decompose(det: np.ndarray, positions: np.ndarray, near_zero: float,
              classes: np.ndarray | None = None) -> Decomposition:
    """Freeze the sign classes and the data the crossing points are computed from.

    ``det`` and ``positions`` are referenced, not copied: the optimizer makes new
    arrays every iteration and never writes into old ones, so a reference is
    as frozen as a copy and costs no memory. ``classes``: ``sign_classes(det,
    near_zero)`` if the caller has it already.
    """
    if classes is None:
        classes = sign_classes(det, near_zero)
    return Decomposition(classes, det, positions)


def crossing_fraction(det_k: np.ndarray, det_n: np.ndarray) -> np.ndarray:
    """Linear zero crossing ``t = |d_k| / (|d_k| + |d_n|)`` along ``k -> n``."""
    abs_k = np.abs(det_k)
    total = abs_k + np.abs(det_n)
    return np.divide(abs_k, total, out=np.zeros_like(total), where=total > 0)


def crossing_points(decomposition: Decomposition) -> np.ndarray:
    """All boundary nodes, shape ``(N, 2)`` as (x, y), one per crossed connection.

    Each undirected connection is visited once (the forward half of the
    8-neighbourhood), all connections of a direction at once.
    """
    classes, det, pos = decomposition.classes, decomposition.det, decomposition.positions
    points = []
    for (c_k, c_n), (d_k, d_n), (p_k, p_n) in zip(
            forward_pairs(classes), forward_pairs(det), forward_pairs(pos), strict=True):
        crossed = np.multiply(c_k, c_n, dtype=np.int8) < 0
        t = crossing_fraction(d_k[crossed], d_n[crossed])[:, None]
        start = p_k[crossed]
        points.append(start + t * (p_n[crossed] - start))
    return np.concatenate(points, axis=0) if points else np.empty((0, 2))


def forward_pairs(array: np.ndarray):
    """``(a_k, a_n)`` views over the first two axes for every connection of each forward
    direction, (0, 1), (1, 0), (1, 1), (1, -1) as in :data:`OFFSETS` (no padding)."""
    yield array[:, :-1], array[:, 1:]  # (0, 1)
    yield array[:-1, :], array[1:, :]  # (1, 0)
    yield array[:-1, :-1], array[1:, 1:]  # (1, 1)
    yield array[:-1, 1:], array[1:, :-1]  # (1, -1)


def count_crossings(classes: np.ndarray) -> int:
    """Number of mesh connections whose nodes have strictly opposite signs."""
    # classes are -1, 0, 1: the product of the two ends is -1 exactly on a crossing
    return sum(int(np.count_nonzero(np.multiply(a, b, dtype=np.int8) < 0))
               for a, b in forward_pairs(classes))


def count_regions(classes: np.ndarray) -> int:
    """Number of 8-connected regions of same-class nodes, as :func:`label_regions` counts.

    OpenCV's connected-component labelling is several times faster than a full
    :func:`label_regions`, which matters when the count is logged every iteration.
    """
    return sum(cv2.connectedComponents((classes == value).view(np.uint8), connectivity=8,
                                       ltype=cv2.CV_32S)[0] - 1 for value in (-1, 0, 1))


def label_regions(classes: np.ndarray) -> tuple[np.ndarray, int]:
    """Connected components of same-class nodes along the mesh's 8-connections.

    Returns
    -------
    labels : ndarray of int32, shape (H, W)
        Region id per node, 1..count (each class labelled separately, ids disjoint).
    count : int
        Number of regions over all three classes.
    """
    # OpenCV's labelling, renumbered in raster order of each region's first node as
    # scipy.ndimage.label numbers them (tested): a run need not import scipy for it
    labels = np.zeros(classes.shape, dtype=np.int32)
    count = 0
    for value in (-1, 0, 1):
        found, lab = cv2.connectedComponents((classes == value).view(np.uint8),
                                             connectivity=8, ltype=cv2.CV_32S)
        inside = lab > 0
        labels[inside] = _in_raster_order(lab, found)[inside] + count
        count += found - 1
    return labels, count


def _in_raster_order(lab: np.ndarray, found: int) -> np.ndarray:
    """``lab`` (labels 0 .. found - 1, 0 the background) renumbered in order of first pixel.

    The background keeps 0, also where there is none (one class on every node: the mesh
    of a run without folds).
    """
    ids, first = np.unique(lab, return_index=True)
    regions = ids > 0
    rank = np.zeros(found, dtype=np.int32)
    rank[ids[regions][np.argsort(first[regions])]] = np.arange(1, np.count_nonzero(regions) + 1,
                                                               dtype=np.int32)
    return rank[lab]
