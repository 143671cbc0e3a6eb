"""The mesh, this method's transform: geometry, fold guard, levels and rasterising.

A node per pixel (or per coarse pixel of a downsampled level), two triangles
per grid cell (corners a=(i, j), b=(i, j+1), c=(i+1, j+1), e=(i+1, j);
triangles (a, b, c) and (a, c, e)). Here: the identity positions, the
triangles' signed areas, the fold guard and fold fraction (METHOD section 3),
resampling node positions between levels, and carrying the matching image by
the deformed mesh (METHOD section 7).

The mesh is rasterised with its own triangles (two per grid cell, the same
split as :func:`triangle_areas`): every reference pixel whose
centre lies in a deformed triangle gets the barycentric interpolation of that
triangle's vertex attributes (the matching intensity, and the node's original
pixel for the inverse map). The identity mesh therefore reproduces the
matching image exactly, and an integer shift reproduces the shifted image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import kernels
from .masks import fill_outside
from .sampling import as_complex, as_vectors, row_bands

#: Intensity of reference pixels that no deformed triangle covers.
FILL_VALUE = 0.0
_INSIDE_EPS = 1e-9
_CHUNK = 1 << 16  # candidate pixels per vectorised batch (bounds the temporaries)


def mesh_triangles(shape: tuple[int, int]) -> np.ndarray:
    """Vertex indices (flattened node ids) of the mesh triangles, shape ``(T, 3)``."""
    h, w = shape
    ids = np.arange(h * w).reshape(h, w)
    a, b, c, e = ids[:-1, :-1], ids[:-1, 1:], ids[1:, 1:], ids[1:, :-1]
    upper = np.stack([a, b, c], axis=-1).reshape(-1, 3)
    lower = np.stack([a, c, e], axis=-1).reshape(-1, 3)
    return np.concatenate([upper, lower], axis=0)


def triangle_batches(keep: np.ndarray, costs: np.ndarray, chunk: int):
    """Split the triangle ids ``keep`` into consecutive batches of about ``chunk`` work.

    ``costs[i]`` is the work (candidate pixels) of triangle ``keep[i]``; every
    batch holds whole triangles, at least one, so the vectorised temporaries of
    a batch stay near ``chunk`` elements.
    """
    if keep.size == 0:
        return
    total = np.cumsum(costs, dtype=np.int64)
    stops = np.searchsorted(total, np.arange(chunk, total[-1] + chunk, chunk))
    start = 0
    for stop in np.unique(np.append(stops, keep.size)):
        stop = max(int(stop), start + 1)
        if start >= keep.size:
            return
        yield keep[start:stop]
        start = stop


def triangle_vertices(ids: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Vertex ids ``(N, 3)`` of triangle ids, in the order of :func:`mesh_triangles`."""
    h, w = shape
    cells = (h - 1) * (w - 1)
    lower = ids >= cells
    row, col = np.divmod(ids - cells * lower, w - 1)
    a = row * w + col
    return np.stack([a, np.where(lower, a + w + 1, a + 1), np.where(lower, a + w, a + w + 1)],
                    axis=-1)


def _corner_bounds(v: np.ndarray, low: bool) -> np.ndarray:
    """Per-triangle min (or max) of one coordinate plane ``(H, W)``, triangles flattened."""
    pick = np.minimum if low else np.maximum
    a, b, c, e = v[:-1, :-1], v[:-1, 1:], v[1:, 1:], v[1:, :-1]
    return np.concatenate([pick(pick(a, b), c).ravel(), pick(pick(a, c), e).ravel()])


def rasterize(
    positions: np.ndarray, values: np.ndarray, out_shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterise the deformed mesh, interpolating vertex data barycentrically.

    Parameters
    ----------
    positions : ndarray, shape (H, W, 2)
        Node positions (x, y) in the output frame.
    values : ndarray, shape (H, W)
        A value carried by each node (the matching intensity).
    out_shape : (int, int)
        Output raster shape (rows, columns).

    Returns
    -------
    interpolated : ndarray, shape out_shape
        ``values`` interpolated at every covered pixel (0 elsewhere).
    source : ndarray, shape out_shape + (2,)
        The original pixel (x, y) each covered pixel comes from (0 elsewhere).
    covered : ndarray of bool, shape out_shape
        Where folded triangles overlap, the triangle listed last wins.

    Notes
    -----
    Memory stays near 100 bytes per node: triangle bounds are computed from the
    coordinate planes, vertex ids and coordinates only per batch.
    """
    h_out, w_out = out_shape
    shape = positions.shape[:2]
    # float32 planes are exact copies of the positions; bounds and batches widen to float64
    xs_plane = np.ascontiguousarray(positions[..., 0], dtype=np.float32)
    ys_plane = np.ascontiguousarray(positions[..., 1], dtype=np.float32)

    def pixel_bound(plane: np.ndarray, low: bool, limit: int) -> np.ndarray:
        bound = _corner_bounds(plane, low).astype(np.float64)
        if low:
            return np.clip(np.ceil(bound - _INSIDE_EPS), 0, limit).astype(np.int32)
        return np.clip(np.floor(bound + _INSIDE_EPS), -1, limit - 1).astype(np.int32)

    x0 = pixel_bound(xs_plane, True, w_out)
    widths = np.maximum(pixel_bound(xs_plane, False, w_out) - x0 + 1, 0)
    y0 = pixel_bound(ys_plane, True, h_out)
    heights = np.maximum(pixel_bound(ys_plane, False, h_out) - y0 + 1, 0)
    counts = widths * heights  # int32: a triangle's bounding box fits
    del heights
    keep = np.flatnonzero(counts > 0).astype(np.int32)
    xs_flat, ys_flat = xs_plane.ravel(), ys_plane.ravel()
    flat_values = np.asarray(values, dtype=np.float64).ravel()
    interpolated = np.zeros(h_out * w_out)
    source = np.zeros((h_out * w_out, 2), dtype=np.float32)
    covered = np.zeros(h_out * w_out, dtype=bool)
    for batch in triangle_batches(keep, counts[keep], _CHUNK):
        n = counts[batch]
        tri = np.repeat(batch, n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        px = x0[tri] + local % widths[tri]
        py = y0[tri] + local // widths[tri]
        vid = triangle_vertices(tri, shape)
        tx, ty = xs_flat[vid].astype(np.float64), ys_flat[vid].astype(np.float64)
        denom = (ty[:, 1] - ty[:, 2]) * (tx[:, 0] - tx[:, 2]) + (tx[:, 2] - tx[:, 1]) * (
            ty[:, 0] - ty[:, 2])
        with np.errstate(divide="ignore", invalid="ignore"):  # degenerate: no pixel hit
            l0 = ((ty[:, 1] - ty[:, 2]) * (px - tx[:, 2]) + (tx[:, 2] - tx[:, 1]) * (py - ty[:, 2]))
            l1 = ((ty[:, 2] - ty[:, 0]) * (px - tx[:, 2]) + (tx[:, 0] - tx[:, 2]) * (py - ty[:, 2]))
            l0 = l0 / denom
            l1 = l1 / denom
        l2 = 1.0 - l0 - l1
        hit = (l0 >= -_INSIDE_EPS) & (l1 >= -_INSIDE_EPS) & (l2 >= -_INSIDE_EPS) & (denom != 0)
        vid = vid[hit]
        weights = np.stack([l0[hit], l1[hit], l2[hit]], axis=-1)
        flat = py[hit] * w_out + px[hit]
        interpolated[flat] = (weights * flat_values[vid]).sum(axis=1)
        row, col = np.divmod(vid, shape[1])
        source[flat, 0] = (weights * col).sum(axis=1)
        source[flat, 1] = (weights * row).sum(axis=1)
        covered[flat] = True
    return (interpolated.reshape(h_out, w_out), source.reshape(h_out, w_out, 2),
            covered.reshape(h_out, w_out))


@dataclass
class Rendering:
    """The registration carried into the reference frame."""

    warped: np.ndarray  # (H, W) matching image carried by the mesh, FILL_VALUE where uncovered
    field: np.ndarray  # (H, W, 2) dense inverse displacement (dx, dy), float32
    covered: np.ndarray  # (H, W) bool: pixels inside the deformed mesh


def render(matching: np.ndarray, positions: np.ndarray) -> Rendering:
    """Warp ``matching`` by the mesh and derive the dense displacement field.

    ``field`` is defined in the reference frame such that
    ``cv2.remap(matching, gx + field[..., 0], gy + field[..., 1], cv2.INTER_LINEAR)``
    reproduces ``warped`` up to interpolation (bilinear there, linear per
    triangle here). Pixels outside the deformed mesh take the field of the
    nearest covered pixel, so the field can be applied to whole images.
    """
    shape = matching.shape
    interpolated, source, covered = rasterize(positions, matching, shape)
    warped = np.where(covered, interpolated, FILL_VALUE)
    field = source  # float32, turned into the displacement in place
    field[..., 0] -= np.arange(shape[1], dtype=np.float32)
    field[..., 1] -= np.arange(shape[0], dtype=np.float32)[:, None]
    if not covered.all() and covered.any():
        field = fill_outside(field, covered)
    elif not covered.any():
        field = np.zeros_like(field)
    return Rendering(warped=warped, field=field, covered=covered)


FOLD_HALVINGS = 4  # fold guard: halve an offending step this often, then zero it


def identity_positions(shape: tuple[int, int]) -> np.ndarray:
    """Node positions of the undeformed mesh, ``(H, W, 2)`` float32 as (x, y)."""
    grid_y, grid_x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)
    return np.stack([grid_x, grid_y], axis=-1)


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


def _first_check(positions: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(ok_upper, ok_lower, flip_upper, flip_lower)`` per cell: positive before, flipped after."""
    if kernels.available(positions[..., 0].size) and min(positions.shape[:2]) > 1:
        cells = (positions.shape[0] - 1, positions.shape[1] - 1)
        flags = [np.empty(cells, bool) for _ in range(4)]
        kernels.fold_check_kernel(np.ascontiguousarray(positions, dtype=np.float32),
                                  np.ascontiguousarray(velocity, dtype=np.float32), *flags)
        return tuple(flags)
    ok_upper, ok_lower = (area > 0 for area in triangle_areas(positions))
    upper, lower = triangle_areas(positions + velocity)
    return ok_upper, ok_lower, ok_upper & (upper <= 0), ok_lower & (lower <= 0)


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
    ok_upper, ok_lower, flip_upper, flip_lower = _first_check(positions, velocity)
    if not (flip_upper.any() or flip_lower.any()):
        return velocity
    offenders = _nodes_of(flip_upper, flip_lower, shape)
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


def shift_by_identity(vectors: np.ndarray, sign: int) -> np.ndarray:
    """Add (``sign`` 1) or subtract (-1) the undeformed node positions, in place.

    The identity positions are broadcast from two ranges, so no ``(H, W, 2)``
    identity mesh is held.
    """
    h, w = vectors.shape[:2]
    vectors[..., 0] += sign * np.arange(w, dtype=np.float32)
    vectors[..., 1] += sign * np.arange(h, dtype=np.float32)[:, None]
    return vectors


def clip_near_identity(target: np.ndarray, fraction: float) -> np.ndarray:
    """Clip ``(H, W, 2)`` targets in place to ``fraction * max(H, W)`` px from the nodes' pixels.

    ``optimize.max_displacement``: a term that does not fit the pair (an SSD on
    two contrasts) can drive nodes across the image; the bound keeps every node
    within a fraction of the side of where it started. Being a fraction of the
    level's side, it needs no conversion at downsampled levels. The identity is
    broadcast from two ranges, as in :func:`shift_by_identity`: an ``(H, W)`` grid
    of each coordinate built on every call was 7 % of a default 2048 px run.
    """
    h, w = target.shape[:2]
    bound = np.float32(fraction * max(h, w))
    cols = np.arange(w, dtype=np.float32)[None, :]
    rows = np.arange(h, dtype=np.float32)[:, None]
    for axis, origin in ((0, cols), (1, rows)):
        np.clip(target[..., axis], origin - bound, origin + bound, out=target[..., axis])
    return target


def resample_displacement(displacement: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A ``(h, w, 2)`` displacement field (px of its grid) on a grid of ``shape``, in its px.

    Area averaging down (``cv2.resize``, pixel centres aligned); up, linear
    interpolation on the mesh's own triangles (:func:`interpolate_on_mesh`).
    The components are rescaled to the new pixel size.
    """
    old = displacement.shape[:2]
    if old == tuple(shape):
        return displacement
    field = np.ascontiguousarray(displacement, dtype=np.float32)
    if shape[0] < old[0]:
        resized = cv2.resize(field, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    else:
        resized = interpolate_on_mesh(field, shape)
    resized[..., 0] *= np.float32(shape[1] / old[1])
    resized[..., 1] *= np.float32(shape[0] / old[0])
    return resized


def interpolate_on_mesh(values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Per-node ``(h, w, C)`` values at the pixel centres of a finer grid of ``shape``.

    Linear on the two triangles of each cell (corners a = (i, j), b = (i, j+1),
    c = (i+1, j+1), e = (i+1, j); triangles (a, b, c) and (a, c, e), as the
    mesh and its fold guard use them), extended linearly beyond the outer
    nodes. Each coarse triangle is mapped affinely, so finer triangles inside
    one keep their orientation; bilinear interpolation of each cell instead
    folds the finer mesh wherever a coarse cell is not convex. (A finer
    triangle across two coarse ones can still flip where the mesh bends
    sharply: in local-mode runs 3 to 6 in 100 000 triangles, ten times fewer
    than with bilinear interpolation.) ``values`` is ``(h, w, C)``.
    """
    if values.ndim != 3:
        raise ValueError(f"expected (h, w, C) values, got shape {values.shape}")
    h, w = values.shape[:2]

    def coords(size: int, old: int) -> tuple[np.ndarray, np.ndarray]:
        # a fine pixel centre in the coarse grid's pixel units (centres aligned)
        x = (np.arange(size, dtype=np.float64) + 0.5) * (old / size) - 0.5
        cell = np.clip(np.floor(x), 0, max(old - 2, 0)).astype(np.intp)
        return cell, (x - cell).astype(np.float32)

    rows, t_all = coords(shape[0], h)
    cols, s = coords(shape[1], w)
    factor = shape[0] // h
    if (min(h, w) >= 2 and factor >= 2 and factor % 2 == 0 and values.shape[2] <= 4
            and tuple(shape) == (h * factor, w * factor)):
        return _interpolate_by_factor(np.asarray(values, np.float32), factor, rows, t_all,
                                      cols, s)
    out = np.empty((*shape, *values.shape[2:]), np.float32)
    for band in row_bands(shape):  # bands keep the temporaries small at any size
        out[band] = _on_triangles(values, rows[band], t_all[band], cols, s)
    return out


def _on_triangles(values: np.ndarray, rows: np.ndarray, t: np.ndarray, cols: np.ndarray,
                  s: np.ndarray) -> np.ndarray:
    """:func:`interpolate_on_mesh` at the fine pixels ``rows x cols``: cells and fractions."""
    h, w = values.shape[:2]
    row, t = rows[:, None], t[:, None, None]
    right, down = np.minimum(cols + 1, w - 1)[None, :], np.minimum(row + 1, h - 1)
    col, s = cols[None, :], s[None, :, None]
    a, b = values[row, col], values[row, right]
    c, e = values[down, right], values[down, col]
    # in (a, b, c) where s >= t: a + s (b - a) + t (c - b); else in (a, c, e)
    return np.where(s >= t, a + s * (b - a) + t * (c - b), a + t * (e - a) + s * (c - e))


def _interpolate_by_factor(values: np.ndarray, factor: int, rows: np.ndarray, t: np.ndarray,
                           cols: np.ndarray, s: np.ndarray) -> np.ndarray:
    """:func:`interpolate_on_mesh` onto a grid ``factor`` (even) times finer, by whole passes.

    On a cell at fractions ``(s, t)`` the two triangles' interpolant is the
    bilinear one plus ``D min(t (1 - s), s (1 - t))``, with the cell's
    non-planarity ``D = a - b + c - e`` (the first term where ``s >= t``, the
    second elsewhere). Inside the outer nodes that is OpenCV's bilinear resize
    plus ``D`` repeated over each cell times one ``factor x factor`` pattern of
    weights; the ``factor / 2`` pixels along each edge, beyond the outer nodes,
    take the corner-by-corner formula (:func:`_on_triangles`). Gathering four
    corners per fine pixel made the cycle ends' resampling 15 % of a default
    2048 px run.
    """
    h, w, channels = values.shape
    height, width, half = h * factor, w * factor, factor // 2
    out = cv2.resize(values, (width, height), interpolation=cv2.INTER_LINEAR)
    out = out.reshape(height, width, channels)  # OpenCV drops a single channel's axis
    bend = values[:-1, :-1] - values[:-1, 1:] + values[1:, 1:] - values[1:, :-1]
    # each cell's D over its factor x factor pixels (nearest: source floor(j / factor), exact)
    bend = cv2.resize(bend, ((w - 1) * factor, (h - 1) * factor), interpolation=cv2.INTER_NEAREST)
    bend = bend.reshape((h - 1) * factor, (w - 1) * factor, channels)
    phase = (np.arange(factor, dtype=np.float32) + np.float32(0.5)) / np.float32(factor)
    one = np.float32(1.0)
    pattern = np.minimum(phase[:, None] * (one - phase[None, :]),
                         phase[None, :] * (one - phase[:, None]))  # rows: t, columns: s
    bend *= np.tile(pattern, (h - 1, w - 1))[..., None]
    out[half:height - half, half:width - half] += bend
    edge = np.r_[0:half, width - half:width]
    for strip in (np.r_[0:half], np.r_[height - half:height]):
        out[strip] = _on_triangles(values, rows[strip], t[strip], cols, s)
    inner = np.arange(half, height - half)
    out[half:height - half][:, edge] = _on_triangles(values, rows[inner], t[inner], cols[edge],
                                                     s[edge])
    return out


def full_size_points(points: np.ndarray, level: tuple[int, int],
                     shape: tuple[int, int]) -> np.ndarray:
    """``(N, 2)`` points (x, y) in a level's pixels, in full-size pixels (centres aligned)."""
    if tuple(level) == tuple(shape):
        return points
    scale = np.array([shape[1] / level[1], shape[0] / level[0]], dtype=np.float64)
    return ((np.asarray(points, dtype=np.float64) + 0.5) * scale - 0.5).astype(points.dtype)


def full_size_labels(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Per-node labels (sign classes) of a level on the full-size grid (nearest node)."""
    if labels.shape == tuple(shape):
        return labels
    wide = labels.astype(np.int16, copy=False)  # cv2.resize takes no int8
    # INTER_NEAREST_EXACT aligns pixel centres as the other resizes here do
    return cv2.resize(wide, (shape[1], shape[0]),
                      interpolation=cv2.INTER_NEAREST_EXACT).astype(labels.dtype)


def resample_positions(positions: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Node positions ``(h, w, 2)`` of one level as the positions of a mesh of ``shape``.

    The displacement from the level's own grid is resampled (see
    :func:`resample_displacement`), then added to the new grid.
    """
    old = positions.shape[:2]
    if old == tuple(shape):
        return positions
    # the identity is added and taken away in place, so no identity mesh is allocated
    displacement = shift_by_identity(np.array(positions, dtype=np.float32), -1)
    return shift_by_identity(resample_displacement(displacement, shape), 1)
