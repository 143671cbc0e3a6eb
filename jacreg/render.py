"""Carrying the matching image by the deformed mesh (METHOD section 7).

The mesh is rasterised with its own triangles (two per grid cell, the same
split as :func:`jacreg.optimize.triangle_areas`): every reference pixel whose
centre lies in a deformed triangle gets the barycentric interpolation of that
triangle's vertex attributes (the matching intensity, and the node's original
pixel for the inverse map). The identity mesh therefore reproduces the
matching image exactly, and an integer shift reproduces the shifted image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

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
        iy, ix = ndimage.distance_transform_edt(~covered, return_distances=False,
                                                return_indices=True)
        field = field[iy, ix]
    elif not covered.any():
        field = np.zeros_like(field)
    return Rendering(warped=warped, field=field, covered=covered)
