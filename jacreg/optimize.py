"""One optimization cycle at a fixed blur count (METHOD sections 3 and 5).

All functions work on whole ``(H, W)`` / ``(H, W, 2)`` arrays: there is no
Python loop over nodes, only over the eight neighbour directions and over
bands of rows (:func:`jacreg.jacobian.row_bands`). The step is bound by memory
bandwidth, not arithmetic, so the stages that make many temporaries (the RK4
stages, the neighbour term, the triangle areas) run band by band, each band's
temporaries small enough to stay in the core's cache, and 2-vectors are
complex numbers ``x + iy`` so that a vector operation is one pass over
contiguous memory.

    p_k(t+1) = p_k(t) + v_k(t)
    v_k(t)   = g_k(t) + lambda * r_k(t)
    g_k(t)   = w_d * h * RK4_k(p_k(t))
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from .config import OptimizeConfig, StopConfig
from .errors import RunError
from .jacobian import (
    Evaluation,
    NodeFeatures,
    ReferenceFields,
    as_complex,
    as_vectors,
    evaluate,
    evaluate_rows,
    row_bands,
)
from .nullset import (
    OFFSETS,
    Decomposition,
    count_crossings,
    crossing_fraction,
    decompose,
    sign_classes,
)
from .nullset import count_regions as region_count

DIST_EPS = 1e-3  # px: floor of |p_n - p_k| in the distance weight
FOLD_HALVINGS = 4  # fold guard: halve an offending step this often, then zero it


def identity_positions(shape: tuple[int, int]) -> np.ndarray:
    """Node positions of the undeformed mesh, ``(H, W, 2)`` float32 as (x, y)."""
    grid_y, grid_x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)
    return np.stack([grid_x, grid_y], axis=-1)


def damping_weight(cost: np.ndarray, d_ref: float) -> np.ndarray:
    """Determinant damping ``w_d = min(|d| / d_ref, 1)`` (1 everywhere when ``d_ref = 0``)."""
    d_ref = np.float32(d_ref)  # a positive d_ref below float32's range is 0 here
    if d_ref <= 0:
        return np.ones_like(cost)
    return np.minimum(cost / d_ref, np.float32(1.0))


def gradient_step(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    current: Evaluation,
    config: OptimizeConfig,
    lengths: np.ndarray | None = None,
) -> np.ndarray:
    """Each node's own step ``g = w_d * h * RK4(p)`` of the unit descent field.

    One classical Runge–Kutta-4 step of the normalised direction field, so that
    ``h`` is a length in pixels; ``current`` is the evaluation at ``positions``
    (the RK4 stage ``k1``), passed in because the caller has it already.
    ``lengths`` (H, W) gives each node its own ``h`` (adaptive steps); default
    ``config.step`` for all.
    """
    shape = positions.shape[:2]
    positions = np.ascontiguousarray(positions, dtype=np.float32)
    weight = damping_weight(current.cost, config.damping)
    if current.free is not None:
        weight[current.free] = 0.0
    weight *= np.float32(1.0 / 6.0)
    step = np.empty((*shape, 2), dtype=np.float32)
    # RK4 of one node needs only that node's data: run it band by band, so that the
    # stages' temporaries stay in cache and never exist for the whole mesh at once
    for rows in row_bands(shape):
        h = np.float32(config.step) if lengths is None else lengths[rows]
        start = as_complex(positions[rows])
        k1 = as_complex(np.ascontiguousarray(current.direction[rows], dtype=np.float32))
        stage = (fields, nodes, rows, start, config)
        k2 = _stage_direction(*stage, k1, h / np.float32(2.0))
        k3 = _stage_direction(*stage, k2, h / np.float32(2.0))
        rk4 = np.add(k2, k3, out=k2)  # (k1 + 2 k2 + 2 k3 + k4) / 6, in place
        rk4 *= np.float32(2.0)
        rk4 += k1
        rk4 += _stage_direction(*stage, k3, h)
        rk4 *= weight[rows] * h
        step[rows] = as_vectors(rk4)
    return step


def _stage_direction(fields, nodes, rows, start, config, direction, length) -> np.ndarray:
    """Unit direction (complex) of the nodes of ``rows`` at ``start + length * direction``."""
    probe = direction * length
    probe += start
    return evaluate_rows(fields, nodes, rows, as_vectors(probe), config,
                         direction_only=True).direction


#: Adaptive steps: shrink a node's h by this when its step reverses, grow it while it does not.
STEP_SHRINK, STEP_GROW = np.float32(0.5), np.float32(1.2)


def adapt_lengths(lengths: np.ndarray, step: np.ndarray, previous: np.ndarray,
                  h_max: float) -> np.ndarray:
    """Per-node step lengths, Rprop-style: halve where the step reversed, else grow to ``h_max``.

    A node that oscillates around its optimum (the thesis's "restless" mesh)
    takes ever shorter steps; one still travelling keeps the full length.
    """
    turn = (as_complex(step) * np.conjugate(as_complex(previous))).real  # step . previous
    grown = np.minimum(lengths * STEP_GROW, np.float32(h_max))
    return np.where(turn < 0, lengths * STEP_SHRINK, np.where(turn > 0, grown, lengths))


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
    config: OptimizeConfig,
    decomposition: Decomposition | None,
) -> np.ndarray:
    """Regularization ``r_k`` over the 8 neighbours (METHOD sections 3 and 4).

    ``neighbour-average``: ``r_k = sum w_n g_n / sum w_n`` with
    ``w_n = w_dist + w_info``, ``w_dist = 1 / |p_n - p_k|`` and
    ``w_info = |gM_n| / |d_n|``; ``spring``: ``r_k`` pulls the node's displacement
    toward the mean displacement of its coupled neighbours. In the local modes
    a neighbour across the nullset is replaced by its boundary node (weight
    ``w_dist`` to the crossing, zero velocity), so regions do not interact;
    a signed node next to a near-zero one sees the boundary on that node.
    Vectors are complex numbers ``x + iy`` here (see :func:`jacreg.jacobian.evaluate`).
    """
    reg = config.regularization
    shape = step.shape[:2]
    pos = as_complex(np.ascontiguousarray(positions, dtype=np.float32))
    spring = reg.kind == "spring"
    if spring:
        carried = pos - as_complex(identity_positions(shape))
    else:
        carried = as_complex(np.ascontiguousarray(step, dtype=np.float32))
    padded = {"pos": _pad(pos), "carried": _pad(carried)}
    if not spring and reg.information:
        floor = np.float32(max(config.damping, 1e-12))
        info = nodes.grad_norm / np.maximum(current.cost, floor)
        if nodes.information_scale != 1:
            info *= np.float32(nodes.information_scale)
        if current.free is not None:
            info[current.free] = 0
        padded["info"] = _pad(info.astype(np.float32, copy=False))
    boundary = None
    if decomposition is not None:
        padded["classes"] = _pad(decomposition.classes)
        if not spring:
            boundary = boundary_weights(decomposition, pos)
    mean = np.empty(shape, np.complex64)
    # band by band, each band with its padded rows (one halo row above and below),
    # so that the per-direction temporaries stay in cache
    for rows in row_bands(shape):
        block = slice(rows.start, rows.stop + 2)
        mean[rows] = _neighbour_mean(
            {name: array[block] for name, array in padded.items()}, reg,
            top=rows.start == 0, bottom=rows.stop == shape[0],
            boundary=None if boundary is None else boundary[rows])
    if spring:
        mean -= carried
        mean *= np.float32(reg.spring_stiffness)
    return as_vectors(mean)


def _neighbour_mean(padded: dict[str, np.ndarray], reg, top: bool, bottom: bool,
                    boundary: np.ndarray | None = None) -> np.ndarray:
    """The weighted neighbour mean of ``carried`` for one band of rows (complex).

    ``padded`` holds the band's arrays with one row and column of neighbours on
    each side (``_view`` reads the neighbour at an offset); in the local modes
    neighbours of another class are left out and ``boundary`` (the band's rows
    of :func:`boundary_weights`) adds the weights of the boundary nodes, which
    carry no velocity. Spring mode: plain mean (0 where a node has no coupled
    neighbour, so that its pull is zero).
    """
    spring = reg.kind == "spring"
    pos = _view(padded["pos"], 0, 0)
    carried = padded["carried"]
    local = "classes" in padded
    if local:
        classes = _view(padded["classes"], 0, 0)
    distance = _band_distance_weights(padded["pos"], top, bottom) if (
        reg.distance and not spring) else None
    numerator = np.zeros(pos.shape, np.complex64)
    denominator = np.zeros(pos.shape, np.float32)
    for dy, dx in OFFSETS:
        if spring:
            weight = np.ones(pos.shape, np.float32)
        elif distance is not None:
            weight = (distance[dy, dx] + _view(padded["info"], dy, dx) if "info" in padded
                      else distance[dy, dx].copy())
        elif "info" in padded:
            weight = _view(padded["info"], dy, dx).copy()
        else:  # both weights switched off: only boundary nodes (local modes) remain
            weight = np.zeros(pos.shape, np.float32)
        _clear_border(weight, dy, dx, top, bottom)
        if local:  # no pull from a neighbour of another class
            np.copyto(weight, np.float32(0.0), where=classes != _view(padded["classes"], dy, dx))
        numerator += weight * _view(carried, dy, dx)
        denominator += weight
    if boundary is not None:
        denominator += boundary
    if spring:  # no coupled neighbour: the node's own displacement, so that the pull is 0
        numerator[denominator <= 0] = _view(carried, 0, 0)[denominator <= 0]
        denominator[denominator <= 0] = 1
    return np.divide(numerator, denominator, out=np.zeros_like(numerator),
                     where=denominator > 0)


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


def triangle_areas(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed areas (x2) of the mesh's two triangles per grid cell, each ``(H-1, W-1)``.

    Cell corners a=(i, j), b=(i, j+1), c=(i+1, j+1), e=(i+1, j); triangles
    (a, b, c) and (a, c, e). Both are positive for the undeformed mesh.
    """
    z = as_complex(np.ascontiguousarray(positions, dtype=np.float32))
    h, w = z.shape
    upper = np.empty((max(h - 1, 0), max(w - 1, 0)), np.float32)
    lower = np.empty_like(upper)
    for rows in row_bands((h - 1, w)):  # bands of cells keep the temporaries in cache
        block = z[rows.start : rows.stop + 1]
        corner = block[:-1, :-1]
        # edge vectors from corner a as complex numbers; cross(u, v) = Im(conj(u) v)
        ab, ac, ae = block[:-1, 1:] - corner, block[1:, 1:] - corner, block[1:, :-1] - corner
        upper[rows] = np.multiply(np.conjugate(ab, out=ab), ac, out=ab).imag
        lower[rows] = np.multiply(np.conjugate(ac, out=ac), ae, out=ac).imag
    return upper, lower


def _nodes_of(upper: np.ndarray, lower: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nodes that are a corner of a flagged triangle (upper: a, b, c; lower: a, c, e)."""
    nodes = np.zeros(shape, dtype=bool)
    either = upper | lower
    nodes[:-1, :-1] |= either
    nodes[1:, 1:] |= either
    nodes[:-1, 1:] |= upper
    nodes[1:, :-1] |= lower
    return nodes


def _cell_areas(start: np.ndarray, step: np.ndarray, cells: np.ndarray,
                width: int) -> tuple[np.ndarray, np.ndarray]:
    """Signed areas (x2) of both triangles of the given cells after the step.

    ``start`` and ``step`` are flat complex node arrays; ``cells`` flat indices of
    the cells' top-left nodes. Only the cells' corners are read, so a round of
    the fold guard costs in proportion to the cells it checks.
    """
    def moved(nodes: np.ndarray) -> np.ndarray:
        return start[nodes] + step[nodes]

    corner = moved(cells)
    ab = moved(cells + 1) - corner
    ac = moved(cells + width + 1) - corner
    ae = moved(cells + width) - corner
    return (np.conjugate(ab) * ac).imag, (np.conjugate(ac) * ae).imag


def _distinct(parts: list[np.ndarray], scratch: np.ndarray) -> np.ndarray:
    """Sorted distinct flat indices of ``parts``, by marking them in ``scratch``.

    A linear scan of a boolean array is cheaper here than sorting or hashing the
    indices; ``scratch`` is left all False again.
    """
    for part in parts:
        scratch[part] = True
    found = np.flatnonzero(scratch)
    scratch[found] = False
    return found


def fold_guard(positions: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Shorten the steps that would flip a mesh triangle (METHOD section 3).

    A node at a corner of a triangle that the step would flip has its step
    halved, up to four times, then set to zero; only triangles positive before
    the step count, so a mesh that is folded already cannot stall the loop.
    After the first whole-mesh check only the cells around shortened nodes are
    checked again (the other triangles did not change), as flat index arrays,
    so each further round costs in proportion to the offending nodes.
    """
    shape = positions.shape[:2]
    h, w = shape
    ok_upper, ok_lower = (area > 0 for area in triangle_areas(positions))
    upper, lower = triangle_areas(positions + velocity)
    offenders = _nodes_of(ok_upper & (upper <= 0), ok_lower & (lower <= 0), shape)
    if not offenders.any():
        return velocity
    start = as_complex(np.ascontiguousarray(positions, dtype=np.float32)).ravel()
    step = as_complex(np.array(velocity, dtype=np.float32)).ravel()  # a copy we may shorten
    # triangle validity per cell, indexed by the cell's top-left node (flat, width w)
    ok_up = np.zeros(h * w, bool)
    ok_low = np.zeros(h * w, bool)
    ok_up.reshape(shape)[:-1, :-1] = ok_upper
    ok_low.reshape(shape)[:-1, :-1] = ok_lower
    # a cell with a triangle that was positive; never a node of the last row or column,
    # so the flat offsets below cannot wrap around to a cell of another row
    checkable = ok_up | ok_low
    nodes = np.flatnonzero(offenders)
    scratch = np.zeros(h * w, bool)  # marks for de-duplicating index sets, kept all False
    halvings = np.zeros(h * w, np.uint8)  # per node: how often its step was halved
    while nodes.size:
        # each node is halved up to FOLD_HALVINGS times, then stopped, on its own count:
        # a node that first offends late in the loop is halved, not stopped at once
        spent = halvings[nodes] >= FOLD_HALVINGS
        step[nodes] *= np.where(spent, np.float32(0.0), np.float32(0.5))
        halvings[nodes[~spent]] += 1
        # the cells having a shortened node as a corner: top-left at node - (0|1, 0|w)
        cells = np.concatenate([nodes, nodes - 1, nodes - w, nodes - w - 1])
        cells = cells[cells >= 0]
        cells = _distinct([cells[checkable[cells]]], scratch)
        up, low = _cell_areas(start, step, cells, w)
        flip_up = ok_up[cells] & (up <= 0)
        flip_low = ok_low[cells] & (low <= 0)
        either = cells[flip_up | flip_low]
        nodes = _distinct([either, either + w + 1, cells[flip_up] + 1, cells[flip_low] + w],
                          scratch)
    return as_vectors(step.reshape(shape))


def fold_fraction(positions: np.ndarray) -> float:
    """Share of mesh triangles whose orientation is flipped (area <= 0)."""
    upper, lower = triangle_areas(positions)
    return float((np.count_nonzero(upper <= 0) + np.count_nonzero(lower <= 0)) / (2 * upper.size))


def node_velocity(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    current: Evaluation,
    config: OptimizeConfig,
    decomposition: Decomposition | None,
    step: np.ndarray | None = None,
) -> np.ndarray:
    """The velocity ``v = g + lambda r`` of every node for one iteration.

    Then, as configured: Gaussian smoothing of the velocity (fluid) and of the
    resulting displacement (elastic); nodes are kept near the image (``keep_inside``);
    the fold guard. ``decomposition`` is None in global mode; otherwise neighbours across
    the nullset are decoupled.
    ``step`` is the nodes' own steps ``g`` if the caller computed them already.
    """
    reg = config.regularization
    if step is None:
        step = gradient_step(fields, nodes, positions, current, config)
    if reg.weight > 0 and reg.kind != "gaussian":
        velocity = neighbour_term(step, positions, current, nodes, config, decomposition)
        velocity *= np.float32(reg.weight)
        velocity += step
    else:
        velocity = step.copy()  # the caller may keep ``step``; the rest works in place
    classes = decomposition.classes if decomposition is not None else None
    velocity = smooth_field(velocity, reg.fluid_sigma, classes)
    if reg.elastic_sigma > 0:
        velocity += positions
        shift_by_identity(velocity, -1)  # the displacement the step leads to, smoothed
        target = smooth_field(velocity, reg.elastic_sigma, classes)
        shift_by_identity(target, 1)
    else:
        target = np.add(velocity, positions, out=velocity)
    if config.keep_inside:
        target = _clip_inside(target)
    velocity = np.subtract(target, positions, out=target)
    if config.fold_guard:
        velocity = fold_guard(positions, velocity)
    return velocity


def shift_by_identity(vectors: np.ndarray, sign: int) -> np.ndarray:
    """Add (``sign`` 1) or subtract (-1) the undeformed node positions, in place.

    The identity positions are broadcast from two ranges, so no ``(H, W, 2)``
    identity mesh is held.
    """
    h, w = vectors.shape[:2]
    vectors[..., 0] += sign * np.arange(w, dtype=np.float32)
    vectors[..., 1] += sign * np.arange(h, dtype=np.float32)[:, None]
    return vectors


def _clip_inside(target: np.ndarray) -> np.ndarray:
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


# ---------------------------------------------------------------------------
# the cycle loop


@dataclass
class IterationRecord:
    """Logged figures of one iteration (one row of ``sad.csv``)."""

    iteration: int
    sad: float
    md: float
    mad: float
    cost: float
    mean_step: float
    regions: int
    crossings: int


@dataclass
class CycleResult:
    """What one cycle at a fixed blur count produced."""

    positions: np.ndarray
    records: list[IterationRecord]
    stop_reason: str
    det_initial: np.ndarray
    det_final: np.ndarray
    decomposition_initial: Decomposition
    decomposition_final: Decomposition
    snapshots: list[tuple[int, np.ndarray]] = field(default_factory=list)
    optimize_time_s: float = 0.0

    @property
    def iterations(self) -> int:
        """Iterations carried out (the row at iteration 0 is the starting state)."""
        return self.records[-1].iteration if self.records else 0


class SadOscillation:
    """The thesis's "confidential check" (METHOD section 5).

    Counts iterations whose total cost rises above the previous iteration's and
    reports a stop once the count exceeds ``patience``.
    """

    def __init__(self, stop: StopConfig, initial_cost: float) -> None:
        self.stop = stop
        self.previous = initial_cost
        self.rises = 0

    def update(self, iteration: int, cost: float, mean_step: float) -> str | None:
        """Feed one iteration; return the stop reason, or None to go on."""
        if cost > self.previous:
            self.rises += 1
        self.previous = cost
        if self.rises > self.stop.patience:
            return "sad-oscillation"
        if mean_step < self.stop.tol:
            return "converged"
        if iteration >= self.stop.max_iterations:
            return "max-iterations"
        return None


def _record(iteration: int, ev: Evaluation, mean_step: float, classes: np.ndarray,
            with_regions: bool) -> IterationRecord:
    regions = region_count(classes) if with_regions else 0
    abs_det = np.abs(ev.det)
    return IterationRecord(
        iteration=iteration,
        sad=float(abs_det.sum(dtype=np.float64)),
        md=float(np.median(ev.det)),
        mad=float(np.median(abs_det)),
        cost=float(ev.cost.sum(dtype=np.float64)),
        mean_step=mean_step,
        regions=regions,
        crossings=count_crossings(classes),
    )


def _non_finite_message(iteration: int, velocity: np.ndarray) -> str:
    """The one-line reason for stopping a run whose node positions became NaN or infinite."""
    bad = int(np.count_nonzero(~np.isfinite(velocity).all(axis=-1)))
    return (f"the node positions became non-finite (NaN or infinite) at iteration "
            f"{iteration} of a cycle, at {bad} node(s); lower optimize.intensity_weight, "
            "optimize.regularization.weight or optimize.step")


def run_cycle(
    fields: ReferenceFields,
    nodes: NodeFeatures,
    positions: np.ndarray,
    config: OptimizeConfig,
    stop: StopConfig,
    mode: str = "global",
    *,
    snapshot_every: int = 0,
    on_iteration: Callable[[IterationRecord], None] | None = None,
    count_regions: bool = True,
) -> CycleResult:
    """Move the nodes until the stopping rule fires (one multi-scale cycle).

    Parameters
    ----------
    fields, nodes :
        The preprocessed reference's fields and the nodes' matching features.
    positions : ndarray, shape (H, W, 2)
        Start positions (x, y); velocity starts at zero.
    config, stop :
        The ``optimize`` and ``stop`` config sections.
    mode : {'global', 'local-rigid', 'local-non-rigid'}
        Regularization over the whole mesh, or decoupled along the nullset
        (frozen at the cycle start, or recomputed every iteration).
    snapshot_every : int
        Keep a copy of the positions every N iterations (0: none).
    on_iteration : callable, optional
        Called with each :class:`IterationRecord` (progress bars, logging).

    Returns
    -------
    CycleResult
    """
    import time

    positions = positions.astype(np.float32, copy=True)
    current = evaluate(fields, nodes, positions, config)
    decomposition = decompose(current.det, positions, config.near_zero)
    first = decomposition
    local = mode != "global"
    records = [_record(0, current, 0.0, decomposition.classes, count_regions)]
    snapshots = [(0, positions.copy())] if snapshot_every else []
    rule = SadOscillation(stop, records[0].cost)
    det_initial = current.det  # evaluations are new arrays: a reference stays frozen
    started = time.perf_counter()
    iteration = 0
    reason = "max-iterations"
    lengths = None
    if config.adaptive_step:
        lengths = np.full(positions.shape[:2], config.step, np.float32)
    previous = None
    classes = decomposition.classes
    while True:
        iteration += 1
        if mode == "local-non-rigid" and iteration > 1:  # classes: those of the last record
            decomposition = decompose(current.det, positions, config.near_zero, classes)
        step = gradient_step(fields, nodes, positions, current, config, lengths)
        if lengths is not None:
            if previous is not None:
                lengths = adapt_lengths(lengths, step, previous, config.step)
            previous = step
        velocity = node_velocity(fields, nodes, positions, current, config,
                                 decomposition if local else None, step=step)
        positions = positions + velocity
        current = evaluate(fields, nodes, positions, config)
        mean_step = float(np.mean(np.abs(as_complex(velocity)), dtype=np.float64))
        if not np.isfinite(mean_step):  # one NaN or inf node makes the mean non-finite
            raise RunError(_non_finite_message(iteration, velocity))
        classes = (sign_classes(current.det, config.near_zero)
                   if mode != "local-rigid" else decomposition.classes)
        record = _record(iteration, current, mean_step, classes, count_regions)
        records.append(record)
        if on_iteration is not None:
            on_iteration(record)
        if snapshot_every and iteration % snapshot_every == 0:
            snapshots.append((iteration, positions.copy()))
        verdict = rule.update(iteration, record.cost, mean_step)
        if verdict is not None:
            reason = verdict
            break
    elapsed = time.perf_counter() - started
    final = decompose(current.det, positions, config.near_zero,
                      classes if mode != "local-rigid" else None)
    return CycleResult(
        positions=positions,
        records=records,
        stop_reason=reason,
        det_initial=det_initial,
        det_final=current.det.copy(),
        decomposition_initial=first,
        decomposition_final=final if mode != "local-rigid" else decomposition,
        snapshots=snapshots,
        optimize_time_s=elapsed,
    )
