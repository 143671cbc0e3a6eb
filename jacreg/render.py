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
_CHUNK = 1 << 18  # candidate pixels per vectorised batch (bounds the temporaries)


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
    total = np.cumsum(costs)
    stops = np.searchsorted(total, np.arange(chunk, total[-1] + chunk, chunk))
    start = 0
    for stop in np.unique(np.append(stops, keep.size)):
        stop = max(int(stop), start + 1)
        if start >= keep.size:
            return
        yield keep[start:stop]
        start = stop


def rasterize(
    positions: np.ndarray, attributes: np.ndarray, out_shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise the deformed mesh, interpolating vertex attributes barycentrically.

    Parameters
    ----------
    positions : ndarray, shape (H, W, 2)
        Node positions (x, y) in the output frame.
    attributes : ndarray, shape (H, W, C)
        Values carried by the nodes.
    out_shape : (int, int)
        Output raster shape (rows, columns).

    Returns
    -------
    values : ndarray, shape (out_shape + (C,))
        Interpolated attributes (0 where uncovered). Where folded triangles
        overlap, the triangle listed last wins.
    covered : ndarray of bool, shape out_shape
    """
    h_out, w_out = out_shape
    pts = positions.reshape(-1, 2).astype(np.float64)
    attr = attributes.reshape(-1, attributes.shape[-1]).astype(np.float64)
    tris = mesh_triangles(positions.shape[:2])
    xs, ys = pts[tris, 0], pts[tris, 1]  # (T, 3)
    x0 = np.clip(np.ceil(xs.min(axis=1) - _INSIDE_EPS), 0, w_out).astype(np.int64)
    x1 = np.clip(np.floor(xs.max(axis=1) + _INSIDE_EPS), -1, w_out - 1).astype(np.int64)
    y0 = np.clip(np.ceil(ys.min(axis=1) - _INSIDE_EPS), 0, h_out).astype(np.int64)
    y1 = np.clip(np.floor(ys.max(axis=1) + _INSIDE_EPS), -1, h_out - 1).astype(np.int64)
    widths = np.maximum(x1 - x0 + 1, 0)
    counts = widths * np.maximum(y1 - y0 + 1, 0)
    denom = (ys[:, 1] - ys[:, 2]) * (xs[:, 0] - xs[:, 2]) + (xs[:, 2] - xs[:, 1]) * (
        ys[:, 0] - ys[:, 2]
    )
    keep = np.flatnonzero((counts > 0) & (denom != 0))
    values = np.zeros((h_out * w_out, attr.shape[1]))
    covered = np.zeros(h_out * w_out, dtype=bool)
    for batch in triangle_batches(keep, counts[keep], _CHUNK):
        n = counts[batch]
        tri = np.repeat(batch, n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        px = x0[tri] + local % widths[tri]
        py = y0[tri] + local // widths[tri]
        tx, ty = xs[tri], ys[tri]
        l0 = ((ty[:, 1] - ty[:, 2]) * (px - tx[:, 2]) + (tx[:, 2] - tx[:, 1]) * (py - ty[:, 2]))
        l1 = ((ty[:, 2] - ty[:, 0]) * (px - tx[:, 2]) + (tx[:, 0] - tx[:, 2]) * (py - ty[:, 2]))
        l0 = l0 / denom[tri]
        l1 = l1 / denom[tri]
        l2 = 1.0 - l0 - l1
        hit = (l0 >= -_INSIDE_EPS) & (l1 >= -_INSIDE_EPS) & (l2 >= -_INSIDE_EPS)
        vid = tris[tri[hit]]
        weights = np.stack([l0[hit], l1[hit], l2[hit]], axis=-1)
        mixed = np.einsum("nk,nkc->nc", weights, attr[vid])
        flat = py[hit] * w_out + px[hit]
        values[flat] = mixed
        covered[flat] = True
    return values.reshape(h_out, w_out, -1), covered.reshape(h_out, w_out)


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
    grid_y, grid_x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    attributes = np.stack([matching, grid_x, grid_y], axis=-1)
    values, covered = rasterize(positions, attributes, shape)
    warped = np.where(covered, values[..., 0], FILL_VALUE)
    field = np.stack([values[..., 1] - grid_x, values[..., 2] - grid_y], axis=-1)
    if not covered.all() and covered.any():
        _, (iy, ix) = ndimage.distance_transform_edt(~covered, return_indices=True)
        field = field[iy, ix]
    elif not covered.any():
        field = np.zeros_like(field)
    return Rendering(warped=warped, field=field.astype(np.float32), covered=covered)
