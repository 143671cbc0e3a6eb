"""The continuous scatterplot of a pair and its critical curves (thesis section 4.2, table 4.1).

The pair ``(R, M)`` defines a map ``phi: x -> (R(x), M(x))`` from the spatial
domain (the pixel grid) to the data domain (reference value, matching value).
Its continuous scatterplot (CSP) is the density of the image of the spatial
area under ``phi``: where ``phi`` is linear with Jacobian determinant ``d``,
a spatial area element ``dA`` lands on a data-domain element of area
``|d| dA``, so the density there is ``1 / |d|``. The map is made piecewise
linear on the mesh's triangulation (two triangles per pixel cell, the split of
:func:`jacreg.core.mesh.mesh_triangles`); each data-domain triangle is splatted
uniformly with total mass equal to its spatial area.

Where the determinant vanishes the density is infinite: the image of the
nullset ``d = 0`` forms the critical curves of Lehmann and Theisel. As the
thesis does, the vertexwise determinant (central differences, the same ``d``
the registration optimises) is taken as a third coordinate of
``phi = (R, M, d)`` and every triangle is intersected with the plane
``d = 0``; the resulting segments are the critical curves in the data domain
and, back-projected, the feature lines in the spatial domain, which enclose
the same-sign regions the registration decouples (:mod:`jacreg.core.nullset`).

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

from ..core.mesh import mesh_triangles, triangle_batches
from ..core.objectives import determinant_map
from ..core.sampling import image_gradient

#: Spatial area of one mesh triangle (half a pixel cell).
TRIANGLE_AREA = 0.5
_INSIDE_EPS = 1e-9
_CHUNK = 1 << 18  # (triangle, bin row) entries per vectorised batch
#: Bin centres this close (relative to the triangle's size, in bins) to a triangle's edge
#: crossing, or rows this close to its lowest or highest vertex, are tested exactly.
_TIE = 1e-6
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
        weight = np.zeros_like(area)
        weight[large] = TRIANGLE_AREA / area[large]
        _splat(density, hits, large, us, vs, weight, bins)
    # the degenerate and the missed triangles: all their mass into the centroid bin
    rest = np.flatnonzero(hits == 0)
    cu, cv = us[rest].mean(axis=1), vs[rest].mean(axis=1)
    ok = (cu >= 0) & (cu <= bins) & (cv >= 0) & (cv <= bins)  # the window's top edge belongs in
    col = np.minimum(cu[ok].astype(np.int64), bins - 1)
    row = np.minimum(cv[ok].astype(np.int64), bins - 1)
    density += np.bincount(row * bins + col, minlength=bins * bins) * TRIANGLE_AREA
    return density.reshape(bins, bins), extent


def _spans(n: np.ndarray) -> np.ndarray:
    """``[0, .., n_0 - 1, 0, .., n_1 - 1, ...]``: the local index within each repeat."""
    return np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)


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

    Candidates are generated for all triangles of a batch at once with the
    repeat/arange trick of :func:`jacreg.core.mesh.rasterize`, but per bin row
    (scanline) rather than per bounding box: each row's candidate columns are
    the span between the row's crossings with the triangle's edges, widened by
    a hair. Only the bins where a tie can occur are tested exactly
    (barycentric, top-left rule on shared edges): the columns whose centre
    lies within :data:`_TIE` (relative) of a crossing, and every column of a
    bin row whose centre lies that close to the triangle's lowest or highest
    vertex (where a horizontal edge can pass through the bin centres). The
    other columns of a span lie clearly inside the cross-section, so they are
    added as runs into a per-row difference array (a start and an end per run
    instead of one entry per bin: the CSP of a 256 px pair covers millions of
    bins, and testing the two end columns of every row exactly cost seconds).
    ``hits[t]`` counts the bins triangle ``t`` covered. Triangles must be
    counter-clockwise.
    """
    tol = 1e-7
    low, high = vs.min(axis=1), vs.max(axis=1)
    r0 = np.clip(np.ceil(low - 0.5 - tol), 0, bins).astype(np.int64)
    r1 = np.clip(np.floor(high - 0.5 + tol), -1, bins - 1).astype(np.int64)
    rows = np.maximum(r1 - r0 + 1, 0)
    keep = keep[rows[keep] > 0]
    # edge k runs from vertex k+1 to k+2 (opposite vertex k); the shared edge of two
    # CCW triangles runs in opposite directions, so exactly one of them owns it
    du = np.roll(us, -2, axis=1) - np.roll(us, -1, axis=1)
    dv = np.roll(vs, -2, axis=1) - np.roll(vs, -1, axis=1)
    ua, va = np.roll(us, -1, axis=1), np.roll(vs, -1, axis=1)  # start vertex of each edge
    owned = (dv > 0) | ((dv == 0) & (du < 0))
    twice_area = np.abs(du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0])
    span_u, span_v = np.ptp(us, axis=1), high - low
    # each edge's line as u = start + slope * v, split into the left edges (dv < 0, whose
    # crossings bound a row from below) and the right ones (dv > 0); -inf / +inf elsewhere,
    # so a row's span is [max of the left crossings, min of the right ones]
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(dv != 0, du / dv, 0.0)
    start = ua - slope * va
    # one contiguous array per edge: gathering columns of (T, 3) arrays and reducing over
    # their short axis cost five times as much
    left = [(np.where(dv[:, k] < 0, start[:, k], -np.inf), np.where(dv[:, k] < 0, slope[:, k], 0.0))
            for k in range(3)]
    right = [(np.where(dv[:, k] > 0, start[:, k], np.inf), np.where(dv[:, k] > 0, slope[:, k], 0.0))
             for k in range(3)]
    # the interior runs: weight and coverage count per row, differenced along the row
    run_weight = np.zeros(bins * (bins + 1))
    run_count = np.zeros(bins * (bins + 1), dtype=np.int64)
    # batches of whole triangles of about _CHUNK per-row entries
    for batch in triangle_batches(keep, rows[keep] + 4, _CHUNK):
        # one entry per (triangle, bin row): the columns between the edge crossings
        tri = np.repeat(batch, rows[batch])
        row = r0[tri] + _spans(rows[batch])
        pv = row + 0.5
        lo, hi = _crossing(left, tri, pv, np.maximum), _crossing(right, tri, pv, np.minimum)
        margin = tol * (1.0 + span_u[tri])
        c0 = np.clip(np.ceil(lo - 0.5 - margin), 0, bins).astype(np.int64)
        c1 = np.clip(np.floor(hi - 0.5 + margin), -1, bins - 1).astype(np.int64)
        c1 = np.maximum(c1, c0 - 1)
        # the columns clearly inside: d0 .. d1; the ones in c0 .. c1 beside them are tested
        tie = _TIE * (1.0 + span_u[tri])
        d0 = np.clip(np.ceil(lo - 0.5 + tie), c0, c1 + 1).astype(np.int64)
        d1 = np.clip(np.floor(hi - 0.5 - tie), d0 - 1, c1).astype(np.int64)
        # a row through (nearly) the lowest or highest vertex: all its columns are tested
        flat = _TIE * (1.0 + span_v[tri])
        near = (pv - low[tri] <= flat) | (high[tri] - pv <= flat)
        d0, d1 = np.where(near, c1 + 1, d0), np.where(near, c1, d1)
        inner = d1 - d0 + 1
        _add_runs(run_weight, run_count, row, d0, inner, weight[tri], bins)
        hits += np.bincount(tri, weights=inner, minlength=hits.size).astype(np.int64)
        # the columns tested exactly: c0 .. d0 - 1 and d1 + 1 .. c1
        before, after = d0 - c0, c1 - d1
        tested = before + after
        some = tested > 0
        tri, row, c0, d1 = tri[some], row[some], c0[some], d1[some]
        before, tested = before[some], tested[some]
        local = _spans(tested)
        first = np.repeat(before, tested)
        col = np.where(local < first, np.repeat(c0, tested) + local,
                       np.repeat(d1 + 1, tested) + local - first)
        tri, row = np.repeat(tri, tested), np.repeat(row, tested)
        pu, pv = col + 0.5, row + 0.5
        inside = np.ones(tri.size, dtype=bool)
        for k in range(3):
            # barycentric coordinate of vertex k: cross(edge k, p - its start) / (2 area)
            lam = du[tri, k] * (pv - va[tri, k]) - dv[tri, k] * (pu - ua[tri, k])
            lam /= twice_area[tri]
            inside &= (lam > _INSIDE_EPS) | ((lam >= -_INSIDE_EPS) & owned[tri, k])
        tri, flat_bins = tri[inside], row[inside] * bins + col[inside]
        density += np.bincount(flat_bins, weights=weight[tri], minlength=density.size)
        hits += np.bincount(tri, minlength=hits.size)
    covered = np.cumsum(run_count.reshape(bins, bins + 1), axis=1)[:, :bins] > 0
    runs = np.cumsum(run_weight.reshape(bins, bins + 1), axis=1)[:, :bins]
    # where no run covers a bin its sum is exactly 0, not the rounding residue of + w - w
    density += np.where(covered, runs, 0.0).ravel()


def _crossing(edges: list[tuple[np.ndarray, np.ndarray]], tri: np.ndarray, pv: np.ndarray,
              pick) -> np.ndarray:
    """``pick`` (max or min) over the edges of ``start[tri] + slope[tri] * pv``."""
    out = None
    for start, slope in edges:
        value = start[tri] + slope[tri] * pv
        out = value if out is None else pick(out, value, out=out)
    return out


def _add_runs(run_weight: np.ndarray, run_count: np.ndarray, row: np.ndarray,
              start: np.ndarray, length: np.ndarray, weight: np.ndarray, bins: int) -> None:
    """Difference-array entries of the runs ``row, start .. start + length - 1`` (in place)."""
    some = length > 0
    row, start, length, weight = row[some], start[some], length[some], weight[some]
    first = row * (bins + 1) + start
    size = run_weight.size
    run_weight += np.bincount(first, weights=weight, minlength=size)
    run_weight -= np.bincount(first + length, weights=weight, minlength=size)
    run_count += np.bincount(first, minlength=size)
    run_count -= np.bincount(first + length, minlength=size)


def vertex_determinant(reference: np.ndarray, matching: np.ndarray) -> np.ndarray:
    """The Jacobian distribution ``d = R_x M_y - R_y M_x`` of the pair (central differences)."""
    ref, mat = _check_pair(reference, matching)
    return determinant_map(image_gradient(ref), image_gradient(mat))


def critical_curves(reference: np.ndarray, matching: np.ndarray) -> CriticalCurves:
    """Critical curves (data domain) and back-projected feature lines (spatial domain).

    Each mesh triangle is intersected with the plane ``d = 0`` of the third
    coordinate of ``phi = (R, M, d)``, ``d`` the vertexwise determinant of
    :func:`vertex_determinant`, interpolated linearly over the triangle
    (marching triangles). A triangle with a vertex of each sign gives the
    segment between the zeros of ``d`` on its edges: the linear zero
    ``t = d_a / (d_a - d_b)`` of an edge ``a -> b`` with strictly opposite
    signs, or a vertex with ``d = 0`` exactly.

    Where ``d`` is exactly zero at vertices (a zero line through grid nodes,
    or a plateau of ``d = 0`` over an area, e.g. a constant background), the
    outlines of the sets ``d > 0`` and ``d < 0`` are drawn as well: an edge
    with ``d = 0`` at both ends bounding a triangle whose third vertex is
    nonzero is a segment (once, however many triangles share it). So the
    feature lines enclose every region of one strict sign, whether its
    neighbour has the other sign or ``d = 0``. Areas of ``d = 0`` contain no
    segments. ``R`` and ``M`` are interpolated at the same points, which maps
    every segment to the data domain.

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
    h, w = ref.shape
    # per vertex: x, y, R, M
    attr = np.stack([np.tile(np.arange(w, dtype=np.float64), h),
                     np.repeat(np.arange(h, dtype=np.float64), w), ref.ravel(), mat.ravel()],
                    axis=-1)
    positive, negative = d > 0, d < 0
    # the boundary of {d > 0} in every triangle it crosses, and that of {d < 0} where no
    # vertex is positive (where one is, both boundaries are the same segment)
    parts = [_contour(tris, d, positive, attr, positive.any(axis=1)),
             _contour(tris, d, negative, attr, ~positive.any(axis=1))]
    points = np.concatenate([p for p, _ in parts])  # (N, 2, 4)
    ids = np.concatenate([i for _, i in parts])  # (N, 2) vertex id of an end point, else -1
    on_vertices = (ids >= 0).all(axis=1)
    keep = ~on_vertices | (ids[:, 0] != ids[:, 1])  # drop points (a triangle touching 0)
    # an edge with d = 0 at both ends may come from both of its triangles: keep it once
    pairs = np.sort(ids, axis=1)
    edge_rows = np.flatnonzero(on_vertices & keep)
    _, first = np.unique(pairs[edge_rows], axis=0, return_index=True)
    keep[edge_rows] = False
    keep[edge_rows[first]] = True
    points = points[keep]
    return CriticalCurves(points[..., :2].copy(), points[..., 2:].copy())


def _contour(
    tris: np.ndarray, d: np.ndarray, side: np.ndarray, attr: np.ndarray, where: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Boundary segments of the vertex set ``side`` (T, 3) in the triangles ``where`` selects.

    Returns the end points ``(N, 2, 4)`` (x, y, R, M), linearly interpolated at
    the zero of ``d`` on each of the two edges that change class, and the
    vertex id of an end point that is a vertex (``d = 0`` there), else -1.
    """
    active = np.flatnonzero(where & side.any(axis=1) & ~side.all(axis=1))
    tri, d, side = tris[active], d[active], side[active]
    nxt = [1, 2, 0]
    d_b = d[:, nxt]
    crossed = side != side[:, nxt]  # edge k -> k+1; exactly two per active triangle
    t = np.divide(d, d - d_b, out=np.zeros_like(d), where=crossed)
    pick = np.argsort(~crossed, axis=1, kind="stable")[:, :2]
    a = np.take_along_axis(tri, pick, axis=1)
    b = np.take_along_axis(tri[:, nxt], pick, axis=1)
    t = np.take_along_axis(t, pick, axis=1)
    points = attr[a] + t[..., None] * (attr[b] - attr[a])
    ids = np.where(t == 0, a, np.where(t == 1, b, -1))
    return points, ids


def _csp_colormap():
    from matplotlib.colors import LinearSegmentedColormap

    return LinearSegmentedColormap.from_list(
        "csp_magenta", ["#fbe3f6", "#f27fd8", "#d100a8", "#7a0068", "#2b0026"]
    ).with_extremes(bad="white")


def segments_artist(segments: np.ndarray, colour: str, width: float):
    """Line segments ``(N, 2, 2)`` as one path artist (a move and a line per segment).

    Drawn like a :class:`~matplotlib.collections.LineCollection` of the same
    segments, width and colour, but as a single path: a collection makes a
    path object per segment, which for the ~100 000 segments of a 256 px pair
    cost seconds of the picture's time.
    """
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    segments = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    codes = np.tile(np.array([MplPath.MOVETO, MplPath.LINETO], dtype=MplPath.code_type),
                    len(segments))
    return PathPatch(MplPath(segments.reshape(-1, 2), codes), fill=False, edgecolor=colour,
                     linewidth=width, capstyle="butt")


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
    from matplotlib.colors import LogNorm

    from .images import SIGN_CMAP, new_figure, save_figure

    ref, mat = _check_pair(reference, matching)
    density, extent = continuous_scatterplot(ref, mat, bins=bins)
    curves = critical_curves(ref, mat)
    det = vertex_determinant(ref, mat)
    h, w = ref.shape
    width = 0.9 if max(h, w) <= 64 else 0.6

    fig = new_figure((12.6, 8.4))
    axes = fig.subplots(2, 3)
    (ax_r, ax_m, ax_c), (ax_fr, ax_fm, ax_d) = axes
    images = [(ax_r, ref, "(a) reference"), (ax_m, mat, "(b) matching")]
    images += [(ax_fr, ref, "(d) feature lines over the reference"),
               (ax_fm, mat, "(e) feature lines over the matching image")]
    for ax, image, title in images:
        ax.imshow(image, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(title, fontsize=9, y=1.0)
    classes = np.sign(det)
    ax_d.imshow(classes, cmap=SIGN_CMAP, vmin=-1, vmax=1, interpolation="nearest")
    ax_d.set_title("(f) Jacobian sign: negative red, zero green, positive blue", fontsize=9,
                  y=1.0)
    for ax, colour in ((ax_fr, line_color), (ax_fm, line_color), (ax_d, "#ffdd00")):
        ax.add_artist(segments_artist(curves.spatial, colour, width))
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
    ax_c.add_artist(segments_artist(curves.data, line_color, width))
    ax_c.set_xlim(extent[0], extent[1])
    ax_c.set_ylim(extent[2], extent[3])
    ax_c.set_xlabel("reference value")
    ax_c.set_ylabel("matching value")
    ax_c.set_title(f"(c) continuous scatterplot, {len(curves.data)} critical segments",
                   fontsize=9, y=1.0)
    fig.suptitle("continuous scatterplot of the pair and the image of the nullset d = 0",
                 fontsize=10)
    save_figure(fig, Path(path))
