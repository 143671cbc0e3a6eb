"""Regularizers and step filters: what turns each node's own step into its velocity.

METHOD sections 3 and 4. The neighbour term ``r_k`` is one of the kinds of
:data:`REGULARIZERS` (the thesis's weighted 8-neighbour average, springs, or
none, for the Gaussian sigmas alone); after it come the step filters: Gaussian
smoothing of the velocity (fluid) and of the displacement (elastic), keeping
nodes near the image (:func:`clip_inside`), and the fold guard
(:func:`jacreg.core.mesh.fold_guard`); :func:`jacreg.core.optimizer.node_velocity`
applies them in that order. In the local modes neighbours across the nullset
are decoupled. Vectors are complex numbers ``x + iy`` here (see
:func:`jacreg.core.sampling.as_complex`).
"""

from __future__ import annotations

import cv2
import numpy as np

from . import kernels
from .mesh import identity_positions
from .nullset import OFFSETS, Decomposition, crossing_fraction
from .objectives import Evaluation, NodeFeatures
from .sampling import as_complex, as_vectors, row_bands
from .settings import StepSettings

DIST_EPS = 1e-3  # px: floor of |p_n - p_k| in the distance weight


def _pad(array: np.ndarray) -> np.ndarray:
    """``array`` padded by one node on each side (edge-replicated; callers mask the padding)."""
    return np.pad(array, 1, mode="edge")


def _view(padded: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``padded`` read at each node's ``(dy, dx)`` neighbour: a slice view, no copy."""
    h, w = padded.shape[0] - 2, padded.shape[1] - 2
    return padded[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]


def _clear_border(weight: np.ndarray, dy: int, dx: int, top: bool = True,
                  bottom: bool = True) -> np.ndarray:
    """Zero the weights (or flags) of nodes whose (dy, dx) neighbour lies outside the mesh.

    ``weight`` covers whole mesh rows; ``top`` / ``bottom`` say whether its first
    / last row is the mesh's (a band in the middle has neighbours above and below).
    """
    if dy == 1 and bottom:
        weight[-1, :] = 0
    elif dy == -1 and top:
        weight[0, :] = 0
    if dx == 1:
        weight[:, -1] = 0
    elif dx == -1:
        weight[:, 0] = 0
    return weight


def neighbour_term(
    step: np.ndarray,
    positions: np.ndarray,
    current: Evaluation,
    nodes: NodeFeatures,
    config: StepSettings,
    decomposition: Decomposition | None,
) -> np.ndarray:
    """Regularization ``r_k`` over the 8 neighbours (METHOD sections 3 and 4), ``(H, W, 2)``.

    The kind ``config.regularization.kind`` is looked up in :data:`REGULARIZERS`.
    ``step`` holds the nodes' own steps ``g``; ``decomposition`` is None in
    global mode, else neighbours across its nullset are decoupled.
    """
    return regularizer_of(config).term(step, positions, current, nodes, config, decomposition)


def _banded_mean(padded: dict[str, np.ndarray], shape: tuple[int, int], band_mean) -> np.ndarray:
    """``band_mean(band, rows, top, bottom)`` of every band of rows, as one ``(H, W)`` array.

    Each band gets its padded rows (one halo row above and below), so that the
    per-direction temporaries stay in cache.
    """
    mean = np.empty(shape, np.complex64)
    for rows in row_bands(shape):
        block = slice(rows.start, rows.stop + 2)
        mean[rows] = band_mean({name: array[block] for name, array in padded.items()}, rows,
                               rows.start == 0, rows.stop == shape[0])
    return mean


def _class_mask(weight: np.ndarray, padded: dict[str, np.ndarray], dy: int, dx: int) -> None:
    """Zero, in place, the weights of neighbours of another class (local modes only)."""
    if "classes" in padded:  # no pull from a neighbour of another class
        np.copyto(weight, np.float32(0.0),
                  where=_view(padded["classes"], 0, 0) != _view(padded["classes"], dy, dx))


class NeighbourTerm:
    """A kind of neighbour term ``r_k``: what a node's 8 neighbours add to its velocity.

    ``couples`` is False for a kind without a neighbour term (the Gaussian
    sigmas of :func:`node_velocity` alone).
    """

    couples = True

    def term(self, step: np.ndarray, positions: np.ndarray, current: Evaluation,
             nodes: NodeFeatures, config: StepSettings,
             decomposition: Decomposition | None) -> np.ndarray:
        """``r_k`` of every node, ``(H, W, 2)`` float32."""
        raise NotImplementedError


class NoNeighbourTerm(NeighbourTerm):
    """No neighbour term (``kind: gaussian``): the smoothing sigmas alone regularize."""

    couples = False

    def term(self, step, positions, current, nodes, config, decomposition):
        return np.zeros_like(step, dtype=np.float32)


class NeighbourAverage(NeighbourTerm):
    """The thesis's weighted 8-neighbour average of the neighbours' own steps.

    ``r_k = sum w_n g_n / sum w_n`` with ``w_n = w_dist + w_info``,
    ``w_dist = 1 / |p_n - p_k|`` and ``w_info = |gM_n| / |d_n|``. In the local
    modes a neighbour across the nullset is replaced by its boundary node
    (weight ``w_dist`` to the crossing, zero velocity), so regions do not
    interact; a signed node next to a near-zero one sees the boundary on that node.
    """

    def term(self, step, positions, current, nodes, config, decomposition):
        reg = config.regularization
        shape = step.shape[:2]
        if kernels.available(shape[0] * shape[1]):
            return self._compiled_term(step, positions, current, nodes, config, decomposition)
        pos = as_complex(np.ascontiguousarray(positions, dtype=np.float32))
        carried = as_complex(np.ascontiguousarray(step, dtype=np.float32))
        padded = {"pos": _pad(pos), "carried": _pad(carried)}
        if reg.information:
            padded["info"] = _pad(_information_weight(current, nodes, config))
        boundary = None
        if decomposition is not None:
            padded["classes"] = _pad(decomposition.classes)
            boundary = boundary_weights(decomposition, pos)

        def band_mean(band, rows, top, bottom):
            return self._band_mean(band, reg.distance, top, bottom,
                                   None if boundary is None else boundary[rows])

        return as_vectors(_banded_mean(padded, shape, band_mean))

    @staticmethod
    def _compiled_term(step, positions, current, nodes, config, decomposition) -> np.ndarray:
        """:meth:`term` in one pass (:func:`jacreg.core.kernels.neighbour_average_kernel`)."""
        reg = config.regularization
        positions = np.ascontiguousarray(positions, dtype=np.float32)
        empty = np.zeros((1, 1), np.float32)
        info = _information_weight(current, nodes, config) if reg.information else empty
        local = decomposition is not None
        classes = decomposition.classes if local else np.zeros((1, 1), np.int8)
        boundary = boundary_weights(decomposition, as_complex(positions)) if local else empty
        out = np.empty((*positions.shape[:2], 2), np.float32)
        kernels.neighbour_average_kernel(positions, np.ascontiguousarray(step, np.float32),
                                         info, classes, boundary, bool(reg.distance),
                                         bool(reg.information), local, out)
        return out

    @staticmethod
    def _band_mean(padded: dict[str, np.ndarray], distance_on: bool, top: bool, bottom: bool,
                   boundary: np.ndarray | None) -> np.ndarray:
        """The weighted neighbour mean of ``carried`` for one band of rows (complex).

        ``padded`` holds the band's arrays with one row and column of neighbours on
        each side (``_view`` reads the neighbour at an offset); in the local modes
        neighbours of another class are left out and ``boundary`` (the band's rows
        of :func:`boundary_weights`) adds the weights of the boundary nodes, which
        carry no velocity.
        """
        pos = _view(padded["pos"], 0, 0)
        carried = padded["carried"]
        distance = _band_distance_weights(padded["pos"], top, bottom) if distance_on else None
        numerator = np.zeros(pos.shape, np.complex64)
        denominator = np.zeros(pos.shape, np.float32)
        # one weight and one product buffer for the 8 neighbours: the same ufuncs as
        # fresh arrays (bitwise the same sums), without 16 band-size allocations
        weight = np.empty(pos.shape, np.float32)
        product = np.empty(pos.shape, np.complex64)
        for dy, dx in OFFSETS:
            if distance is not None and "info" in padded:
                np.add(distance[dy, dx], _view(padded["info"], dy, dx), out=weight)
            elif distance is not None:
                np.copyto(weight, distance[dy, dx])
            elif "info" in padded:
                np.copyto(weight, _view(padded["info"], dy, dx))
            else:  # both weights switched off: only boundary nodes (local modes) remain
                weight.fill(0)
            _clear_border(weight, dy, dx, top, bottom)
            _class_mask(weight, padded, dy, dx)
            numerator += np.multiply(weight, _view(carried, dy, dx), out=product)
            denominator += weight
        if boundary is not None:
            denominator += boundary
        return np.divide(numerator, denominator, out=np.zeros_like(numerator),
                         where=denominator > 0)


def _information_weight(current: Evaluation, nodes: NodeFeatures,
                        config: StepSettings) -> np.ndarray:
    """``w_info = |gM| / |d|`` of every node (0 on plateaus), float32 ``(H, W)``."""
    floor = np.float32(max(config.damping, 1e-12))
    info = nodes.grad_norm / np.maximum(current.cost, floor)
    if nodes.information_scale != 1:
        info *= np.float32(nodes.information_scale)
    if current.free is not None:
        info[current.free] = 0
    return info.astype(np.float32, copy=False)


class Springs(NeighbourTerm):
    """Springs: ``r_k`` pulls the node's displacement toward its coupled neighbours' mean."""

    def term(self, step, positions, current, nodes, config, decomposition):
        shape = step.shape[:2]
        pos = as_complex(np.ascontiguousarray(positions, dtype=np.float32))
        carried = pos - as_complex(identity_positions(shape))
        padded = {"carried": _pad(carried)}
        if decomposition is not None:
            padded["classes"] = _pad(decomposition.classes)
        mean = _banded_mean(padded, shape, lambda band, rows, top, bottom:
                            self._band_mean(band, top, bottom))
        mean -= carried
        mean *= np.float32(config.regularization.spring_stiffness)
        return as_vectors(mean)

    @staticmethod
    def _band_mean(padded: dict[str, np.ndarray], top: bool, bottom: bool) -> np.ndarray:
        """Plain mean displacement of a band's coupled neighbours (complex).

        A node without a coupled neighbour gets its own displacement, so that its
        pull is 0.
        """
        carried = padded["carried"]
        own = _view(carried, 0, 0)
        numerator = np.zeros(own.shape, np.complex64)
        denominator = np.zeros(own.shape, np.float32)
        for dy, dx in OFFSETS:
            weight = np.ones(own.shape, np.float32)
            _clear_border(weight, dy, dx, top, bottom)
            _class_mask(weight, padded, dy, dx)
            numerator += weight * _view(carried, dy, dx)
            denominator += weight
        lonely = denominator <= 0
        numerator[lonely] = own[lonely]
        denominator[lonely] = 1
        return np.divide(numerator, denominator, out=np.zeros_like(numerator),
                         where=denominator > 0)


#: The neighbour-term kinds by their config name (``optimize.regularization.kind``).
REGULARIZERS: dict[str, NeighbourTerm] = {
    "neighbour-average": NeighbourAverage(),
    "gaussian": NoNeighbourTerm(),
    "spring": Springs(),
}


def regularizer_of(config: StepSettings) -> NeighbourTerm:
    """The :class:`NeighbourTerm` that ``config.regularization.kind`` names."""
    kind = config.regularization.kind
    try:
        return REGULARIZERS[kind]
    except KeyError:
        raise ValueError(f"unknown regularization kind {kind!r}; one of "
                         f"{', '.join(REGULARIZERS)}") from None


def _band_distance_weights(pad_pos: np.ndarray, top: bool,
                           bottom: bool) -> dict[tuple[int, int], np.ndarray]:
    """``1 / max(|p_n - p_k|, eps)`` of a band's nodes to each of their 8 neighbours.

    ``pad_pos`` is the band with one halo row (or the padding) above and below.
    A connection's weight is the same from both ends, so it is computed once,
    for the forward half of the neighbourhood, for the band's rows and the halo
    row above; the opposite direction reads it back, shifted by one node, from
    a buffer with a margin column on each side. Weights toward nodes outside the
    mesh (the padding) are meaningless here: the caller's ``_clear_border`` zeroes
    exactly those, in both directions.
    """
    rows, width = pad_pos.shape[0] - 2, pad_pos.shape[1] - 2
    # forward weights of block rows 0 .. rows (the halo row above, then the band)
    origin = pad_pos[0 : rows + 1, 1 : width + 1]
    weights = {}
    for (dy, dx), back in zip(OFFSETS[:4], OFFSETS[4:], strict=True):
        buffer = np.zeros((rows + 1, width + 2), np.float32)  # zero margin left and right
        forward = buffer[:, 1 : width + 1]
        np.abs(pad_pos[dy : dy + rows + 1, 1 + dx : 1 + dx + width] - origin, out=forward)
        np.maximum(forward, np.float32(DIST_EPS), out=forward)
        np.divide(np.float32(1.0), forward, out=forward)
        weights[dy, dx] = forward[1:]
        # node k's weight to k - (dy, dx) is that node's forward weight
        weights[back] = buffer[1 - dy : 1 - dy + rows, 1 - dx : 1 - dx + width]
    return weights


def boundary_weights(decomposition: Decomposition, positions: np.ndarray) -> np.ndarray:
    """Each node's summed distance weights ``w_dist(b)`` of its boundary nodes, ``(H, W)``.

    A mesh connection between nodes of different classes holds a boundary node
    for each signed end: at the linear zero crossing of the frozen determinants,
    between the frozen positions, when both ends are signed; on the near-zero end
    otherwise (a near-zero node itself gets none). ``positions`` (complex) are
    where the nodes are now, which the weights measure from. Each connection is
    visited once, from the forward half of the neighbourhood, and only the few
    connections next to the nullset are computed, as flat node indices.
    """
    classes, det = decomposition.classes, decomposition.det
    h, w = classes.shape
    frozen = as_complex(np.ascontiguousarray(decomposition.positions, dtype=np.float32)).ravel()
    here, class_of, det_of = positions.ravel(), classes.ravel(), det.ravel()
    total = np.zeros(h * w, np.float32)
    for dy, dx in OFFSETS[:4]:  # (0, 1), (1, 0), (1, 1), (1, -1)
        first = 1 if dx < 0 else 0  # the first column whose (dy, dx) neighbour exists
        stop = w - max(dx, 0)
        rows, cols = np.nonzero(classes[: h - dy, first:stop]
                                != classes[dy:, first + dx : stop + dx])
        k = rows * w + (cols + first)
        n = k + (dy * w + dx)
        for this, other in ((k, n), (n, k)):  # each end's boundary node, if the end is signed
            signed = class_of[this] != 0
            this, other = this[signed], other[signed]
            t = crossing_fraction(det_of[this], det_of[other]).astype(np.float32)
            t[class_of[other] == 0] = 1.0  # the boundary is on the near-zero neighbour
            at = frozen[this]
            point = at + t * (frozen[other] - at)
            # indices are distinct within one direction and end: += cannot lose a term
            total[this] += 1.0 / np.maximum(np.abs(point - here[this]), np.float32(DIST_EPS))
    return total.reshape(h, w)


def smooth_field(vectors: np.ndarray, sigma: float,
                 classes: np.ndarray | None = None) -> np.ndarray:
    """Gaussian smoothing of a ``(H, W, 2)`` field, each component, border replicated.

    With ``classes`` (the local modes) each sign class is smoothed on its own by
    normalised convolution, ``G * (v m_c) / G * m_c`` for the mask ``m_c`` of
    class ``c``, so no node is moved by nodes on the other side of the nullset.
    """
    if sigma <= 0:
        return vectors

    def blur(a):
        return cv2.GaussianBlur(a, (0, 0), sigmaX=sigma, sigmaY=sigma,
                                borderType=cv2.BORDER_REPLICATE)

    if classes is None:
        return blur(vectors)
    field = as_complex(np.ascontiguousarray(vectors, dtype=np.float32))
    out = np.zeros_like(field)
    for value in (-1, 0, 1):
        mask = (classes == value).astype(np.float32)
        if not mask.any():
            continue
        # each class blurred on its own: deriving one class from the others' totals
        # would cancel most float32 digits at nodes where the class is thin
        weight = blur(mask)
        total = as_complex(blur(as_vectors(field * mask)))
        # m_c * total / weight, where the node is in class c (weight >= the kernel's centre)
        mask /= np.maximum(weight, np.float32(1e-12), out=weight)
        out += total * mask
    return as_vectors(out)




def clip_inside(target: np.ndarray) -> np.ndarray:
    """Clip ``(H, W, 2)`` target positions in place to the image and a margin around it.

    Outside the image the sampled fields are the replicated border, whose
    direction field can carry a node away for ever. The margin (a tenth of each
    side, at least 2 px) lets border nodes follow content that moves out.
    """
    h, w = target.shape[:2]
    margin_x, margin_y = max(2.0, 0.1 * w), max(2.0, 0.1 * h)
    np.clip(target[..., 0], -margin_x, w - 1 + margin_x, out=target[..., 0])
    np.clip(target[..., 1], -margin_y, h - 1 + margin_y, out=target[..., 1])
    return target
