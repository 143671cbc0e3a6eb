"""The continuous scatterplot of a pair and its critical curves (thesis section 4.2, table 4.1).

The pair ``(R, M)`` defines a map ``phi: x -> (R(x), M(x))`` from the spatial
domain (the pixel grid) to the data domain (reference value, matching value).
Its continuous scatterplot (CSP) is the density of the image of the spatial
area under ``phi``: where ``phi`` is linear with Jacobian determinant ``d``,
a spatial area element ``dA`` lands on a data-domain element of area
``|d| dA``, so the density there is ``1 / |d|``. The map is made piecewise
linear on the mesh's triangulation (two triangles per pixel cell, the split of
:func:`jacreg.render.mesh_triangles`); each data-domain triangle is splatted
uniformly with total mass equal to its spatial area.

Where the determinant vanishes the density is infinite: the image of the
nullset ``d = 0`` forms the critical curves of Lehmann and Theisel. As the
thesis does, the vertexwise determinant (central differences, the same ``d``
the registration optimises) is taken as a third coordinate of
``phi = (R, M, d)`` and every triangle is intersected with the plane
``d = 0``; the resulting segments are the critical curves in the data domain
and, back-projected, the feature lines in the spatial domain, which enclose
the same-sign regions the registration decouples (:mod:`jacreg.nullset`).

References
----------
S. Bachthaler, D. Weiskopf, "Continuous Scatterplots", IEEE TVCG 14(6), 2008.
D. Lehmann, H. Theisel, "Discontinuities in continuous scatter plots",
IEEE TVCG 16(6), 2010.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from .jacobian import determinant_map, image_gradient
from .render import mesh_triangles

#: Spatial area of one mesh triangle (half a pixel cell).
TRIANGLE_AREA = 0.5
_INSIDE_EPS = 1e-9
_CHUNK = 1 << 22  # candidate bins per vectorised batch
#: Data-domain triangles smaller than this (in bins^2) deposit their mass at the centroid bin.
_MIN_BIN_AREA = 1.0


class CriticalCurves(NamedTuple):
    """Segments of the nullset ``d = 0``, one per crossed mesh triangle.

    ``spatial[i]`` and ``data[i]`` are the same segment: its two end points as
    (x, y) pixel positions, and as (reference value, matching value).
    """

    spatial: np.ndarray  # (N, 2, 2)
    data: np.ndarray  # (N, 2, 2)


def _check_pair(reference: np.ndarray, matching: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.asarray(reference, dtype=np.float64)
    mat = np.asarray(matching, dtype=np.float64)
    if ref.ndim != 2 or ref.shape != mat.shape:
        raise ValueError(f"expected two 2D images of one shape, got {ref.shape} and {mat.shape}")
    return ref, mat


def data_extent(
    reference: np.ndarray, matching: np.ndarray
) -> tuple[float, float, float, float]:
    """Data-domain window ``(r_min, r_max, m_min, m_max)``: each image's value range.

    A constant image gets a window of width 1 centred on its value.
    """
    bounds = []
    for image in (reference, matching):
        low, high = float(np.min(image)), float(np.max(image))
        if high <= low:
            low, high = low - 0.5, high + 0.5
        bounds += [low, high]
    return tuple(bounds)


def continuous_scatterplot(
    reference: np.ndarray,
    matching: np.ndarray,
    *,
    bins: int = 256,
    extent: tuple[float, float, float, float] | None = None,
) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Continuous scatterplot of a pair on a ``bins x bins`` grid (Bachthaler and Weiskopf).

    Every mesh triangle (two per pixel cell) is mapped linearly to the data
    domain by its vertex values ``(R, M)`` and splatted there with the
    constant density ``spatial area / data area = 1 / |d_T|`` (``d_T`` the
    determinant of the triangle's linear map), measured in bins: a bin whose
    centre lies in the data-domain triangle receives that density. Shared
    edges are owned by one triangle only (a top-left rule), so the plot of
    a bijective map has no seams. Triangles whose image is smaller than one
    bin (the near-singular ones, ``|d_T| ~ 0``, that pile up along the
    critical curves) and slivers that cover no bin centre deposit their
    whole mass into the bin of their centroid, so that no mass is lost.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)
        The pair; ``reference`` gives the horizontal data axis, ``matching``
        the vertical one.
    bins : int
        Bins per data axis.
    extent : (r_min, r_max, m_min, m_max), optional
        Data-domain window; default :func:`data_extent`. Mass mapped outside
        it is dropped.

    Returns
    -------
    density : ndarray, shape (bins, bins)
        Spatial area (pixels^2) per bin; row ``i`` is matching-value bin
        ``i`` from ``m_min`` up (draw with ``origin='lower'``), column ``j``
        reference-value bin ``j``. Its sum is the spatial area of the mesh,
        ``(H - 1) * (W - 1)``, up to the error of sampling bin centres.
    extent : (r_min, r_max, m_min, m_max)
        The window, in the order :func:`matplotlib.pyplot.imshow` expects.

    References
    ----------
    S. Bachthaler, D. Weiskopf, "Continuous Scatterplots", IEEE TVCG 14(6), 2008.
    """
    ref, mat = _check_pair(reference, matching)
    bins = int(bins)
    if bins < 1:
        raise ValueError(f"bins must be positive, got {bins}")
    extent = tuple(float(v) for v in (extent or data_extent(ref, mat)))
    r0, r1, m0, m1 = extent
    density = np.zeros(bins * bins)
    if min(ref.shape) < 2:
        return density.reshape(bins, bins), extent
    tris = mesh_triangles(ref.shape)
    # vertex coordinates in bin units: bin (i, j) has its centre at (j + 0.5, i + 0.5)
    us = ((ref.ravel() - r0) * (bins / (r1 - r0)))[tris]  # (T, 3)
    vs = ((mat.ravel() - m0) * (bins / (m1 - m0)))[tris]
    signed = 0.5 * ((us[:, 1] - us[:, 0]) * (vs[:, 2] - vs[:, 0])
                    - (us[:, 2] - us[:, 0]) * (vs[:, 1] - vs[:, 0]))
    # orient every data-domain triangle counter-clockwise (swap vertices 1 and 2 if not)
    flip = signed < 0
    us[flip, 1:] = us[flip, :0:-1]
    vs[flip, 1:] = vs[flip, :0:-1]
    area = np.abs(signed)
    hits = np.zeros(len(tris), dtype=np.int64)
    large = np.flatnonzero(area >= _MIN_BIN_AREA)
    if large.size:
        _splat(density, hits, large, us, vs, TRIANGLE_AREA / area, bins)
    # the degenerate and the missed triangles: all their mass into the centroid bin
    rest = np.flatnonzero(hits == 0)
    col = np.floor(us[rest].mean(axis=1)).astype(np.int64)
    row = np.floor(vs[rest].mean(axis=1)).astype(np.int64)
    ok = (col >= 0) & (col < bins) & (row >= 0) & (row < bins)
    density += np.bincount(row[ok] * bins + col[ok], minlength=bins * bins) * TRIANGLE_AREA
    return density.reshape(bins, bins), extent


def _splat(
    density: np.ndarray,
    hits: np.ndarray,
    keep: np.ndarray,
    us: np.ndarray,
    vs: np.ndarray,
    weight: np.ndarray,
    bins: int,
) -> None:
    """Add ``weight[t]`` to every bin whose centre lies in triangle ``t`` (in place).

    The candidates are each triangle's bounding box of bin centres, generated
    for all triangles of a batch at once (the trick of :func:`jacreg.render.rasterize`);
    ``hits[t]`` counts the bins triangle ``t`` covered. Triangles are CCW.
    """
    c0 = np.clip(np.ceil(us.min(axis=1) - 0.5 - _INSIDE_EPS), 0, bins).astype(np.int64)
    c1 = np.clip(np.floor(us.max(axis=1) - 0.5 + _INSIDE_EPS), -1, bins - 1).astype(np.int64)
    r0 = np.clip(np.ceil(vs.min(axis=1) - 0.5 - _INSIDE_EPS), 0, bins).astype(np.int64)
    r1 = np.clip(np.floor(vs.max(axis=1) - 0.5 + _INSIDE_EPS), -1, bins - 1).astype(np.int64)
    widths = np.maximum(c1 - c0 + 1, 0)
    counts = widths * np.maximum(r1 - r0 + 1, 0)
    keep = keep[counts[keep] > 0]
    # edge k runs from vertex k+1 to k+2 (opposite vertex k); the shared edge of two
    # CCW triangles runs in opposite directions, so exactly one of them owns it
    du = np.roll(us, -2, axis=1) - np.roll(us, -1, axis=1)
    dv = np.roll(vs, -2, axis=1) - np.roll(vs, -1, axis=1)
    owned = (dv > 0) | ((dv == 0) & (du < 0))
    twice_area = np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0])
    cum = np.cumsum(counts[keep])
    stops = np.searchsorted(cum, np.arange(_CHUNK, cum[-1] + _CHUNK, _CHUNK)) if cum.size else []
    start = 0
    for stop in np.unique(np.append(stops, keep.size)):
        batch = keep[start : max(stop, start + 1)]
        start = max(stop, start + 1)
        if batch.size == 0:
            continue
        n = counts[batch]
        tri = np.repeat(batch, n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        col = c0[tri] + local % widths[tri]
        row = r0[tri] + local // widths[tri]
        pu, pv = col + 0.5, row + 0.5
        inside = np.ones(tri.size, dtype=bool)
        for k in range(3):
            a = (k + 1) % 3
            # barycentric coordinate of vertex k: cross(edge, p - start) / (2 area)
            lam = (du[tri, k] * (pv - vs[tri, a]) - dv[tri, k] * (pu - us[tri, a]))
            lam /= twice_area[tri]
            inside &= (lam > _INSIDE_EPS) | ((lam >= -_INSIDE_EPS) & owned[tri, k])
        tri, flat = tri[inside], row[inside] * bins + col[inside]
        density += np.bincount(flat, weights=weight[tri], minlength=density.size)
        hits += np.bincount(tri, minlength=hits.size)


def vertex_determinant(reference: np.ndarray, matching: np.ndarray) -> np.ndarray:
    """The Jacobian distribution ``d = R_x M_y - R_y M_x`` of the pair (central differences)."""
    ref, mat = _check_pair(reference, matching)
    return determinant_map(image_gradient(ref), image_gradient(mat))


def critical_curves(reference: np.ndarray, matching: np.ndarray) -> CriticalCurves:
    """Critical curves (data domain) and back-projected feature lines (spatial domain).

    Each mesh triangle is intersected with the plane ``d = 0`` of the third
    coordinate of ``phi = (R, M, d)``, ``d`` the vertexwise determinant of
    :func:`vertex_determinant`, interpolated linearly over the triangle. A
    triangle is crossed when it has a vertex with ``d > 0`` and one with
    ``d < 0``; its segment joins the two zero crossings, each either the
    linear zero ``t = d_a / (d_a - d_b)`` on an edge with strictly opposite
    signs or a vertex with ``d = 0`` exactly. Triangles without both signs
    give none, so, as in :mod:`jacreg.nullset`, plateaus (``d = 0`` over an
    area) are not outlined. ``R`` and ``M`` are interpolated at the same
    points, which maps every segment to the data domain.

    Parameters
    ----------
    reference, matching : ndarray, shape (H, W)

    Returns
    -------
    CriticalCurves
        ``spatial`` (N, 2, 2) end points (x, y) in pixels, the feature lines;
        ``data`` (N, 2, 2) end points (reference value, matching value), the
        critical curves.

    References
    ----------
    D. Lehmann, H. Theisel, "Discontinuities in continuous scatter plots",
    IEEE TVCG 16(6), 2010.
    """
    ref, mat = _check_pair(reference, matching)
    empty = np.empty((0, 2, 2))
    if min(ref.shape) < 2:
        return CriticalCurves(empty, empty.copy())
    det = vertex_determinant(ref, mat).ravel()
    tris = mesh_triangles(ref.shape)
    d = det[tris]
    crossed = np.flatnonzero((d > 0).any(axis=1) & (d < 0).any(axis=1))
    tris, d = tris[crossed], d[crossed]
    h, w = ref.shape
    # per vertex: x, y, R, M
    attr = np.stack([np.tile(np.arange(w, dtype=np.float64), h),
                     np.repeat(np.arange(h, dtype=np.float64), w), ref.ravel(), mat.ravel()],
                    axis=-1)[tris]  # (N, 3, 4)
    nxt = [1, 2, 0]
    d_b, attr_b = d[:, nxt], attr[:, nxt]
    strict = d * d_b < 0
    t = np.divide(d, d - d_b, out=np.zeros_like(d), where=strict)
    edge_points = attr + t[..., None] * (attr_b - attr)  # on edge k -> k+1
    candidates = np.concatenate([edge_points, attr], axis=1)  # (N, 6, 4)
    valid = np.concatenate([strict, d == 0], axis=1)
    # exactly two candidates are valid per crossed triangle: take them (stable order)
    pick = np.argsort(~valid, axis=1, kind="stable")[:, :2]
    points = np.take_along_axis(candidates, pick[..., None], axis=1)  # (N, 2, 4)
    return CriticalCurves(points[..., :2].copy(), points[..., 2:].copy())


def _csp_colormap():
    from matplotlib.colors import LinearSegmentedColormap

    cmap = LinearSegmentedColormap.from_list(
        "csp_magenta", ["#fbe3f6", "#f27fd8", "#d100a8", "#7a0068", "#2b0026"]
    )
    cmap.set_bad("white")
    return cmap


def plot_csp(
    path: str | Path,
    reference: np.ndarray,
    matching: np.ndarray,
    *,
    bins: int = 256,
    line_color: str = "#00d000",
) -> None:
    """Draw the thesis's table 4.1 for a pair and save it as a PNG.

    Panels: (a) reference, (b) matching, (c) the continuous scatterplot
    (log density, magenta) with the critical curves (green), (d) and (e) the
    back-projected feature lines over the reference and over the matching
    image, (f) the Jacobian distribution's sign (negative red, zero green,
    positive blue) with the feature lines, which enclose its regions.

    Parameters
    ----------
    path : path
        Output PNG.
    reference, matching : ndarray, shape (H, W)
        The pair on [0, 1] (e.g. the preprocessed images of a cycle).
    bins : int
        Bins per axis of the scatterplot.
    line_color : str
        Colour of the critical curves and feature lines.

    References
    ----------
    S. Bachthaler, D. Weiskopf, "Continuous Scatterplots", IEEE TVCG 14(6), 2008.
    D. Lehmann, H. Theisel, "Discontinuities in continuous scatter plots",
    IEEE TVCG 16(6), 2010.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm

    from . import plots  # selects the Agg backend before it imports pyplot

    plt = plots.plt

    ref, mat = _check_pair(reference, matching)
    density, extent = continuous_scatterplot(ref, mat, bins=bins)
    curves = critical_curves(ref, mat)
    det = vertex_determinant(ref, mat)
    h, w = ref.shape
    width = 0.9 if max(h, w) <= 64 else 0.6

    fig, axes = plt.subplots(2, 3, figsize=(12.6, 8.4))
    (ax_r, ax_m, ax_c), (ax_fr, ax_fm, ax_d) = axes
    images = [(ax_r, ref, "(a) reference"), (ax_m, mat, "(b) matching")]
    images += [(ax_fr, ref, "(d) feature lines over the reference"),
               (ax_fm, mat, "(e) feature lines over the matching image")]
    for ax, image, title in images:
        ax.imshow(image, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(title, fontsize=9)
    classes = np.sign(det)
    ax_d.imshow(classes, cmap=plots.SIGN_CMAP, vmin=-1, vmax=1, interpolation="nearest")
    ax_d.set_title("(f) Jacobian sign: negative red, zero green, positive blue", fontsize=9)
    for ax in (ax_fr, ax_fm, ax_d):
        ax.add_collection(LineCollection(curves.spatial, colors=line_color, linewidths=width))
    for ax in (ax_r, ax_m, ax_fr, ax_fm, ax_d):
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.axis("off")

    positive = density[density > 0]
    shown = np.ma.masked_less_equal(density, 0)
    if positive.size:
        norm = LogNorm(vmin=max(positive.min(), positive.max() * 1e-6), vmax=positive.max())
        art = ax_c.imshow(shown, origin="lower", extent=extent, cmap=_csp_colormap(), norm=norm,
                          interpolation="nearest", aspect="auto")
        fig.colorbar(art, ax=ax_c, fraction=0.046, pad=0.04, label="pixels$^2$ per bin (log)")
    ax_c.add_collection(LineCollection(curves.data, colors=line_color, linewidths=width))
    ax_c.set_xlim(extent[0], extent[1])
    ax_c.set_ylim(extent[2], extent[3])
    ax_c.set_xlabel("reference value")
    ax_c.set_ylabel("matching value")
    ax_c.set_title(f"(c) continuous scatterplot, {len(curves.data)} critical segments",
                   fontsize=9)
    fig.suptitle("continuous scatterplot of the pair and the image of the nullset d = 0",
                 fontsize=10)
    plots._save(fig, Path(path))
