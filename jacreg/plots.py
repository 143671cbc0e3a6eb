"""Pictures of a run: mesh over the reference, Jacobian sign classes, curves, fields.

Only drawing lives here; every number drawn is computed elsewhere or by a small
helper of this module that a test checks on its own.

Figures are made with matplotlib's object API (:class:`matplotlib.figure.Figure`
on an Agg canvas), never through ``pyplot``'s global state, so importing jacreg
does not switch a notebook's backend, and a figure that fails half-way leaves
nothing open behind it.

Every picture is drawn at a bounded size: an image longer than
:data:`DISPLAY_MAX` pixels is averaged down (OpenCV's area interpolation)
before it reaches matplotlib, a mesh is drawn as a subsampled set of lines, and
per-node pictures are rasterised onto the display grid. So the picture stage of
a large run costs a few display-sized arrays, not several full-size copies.
Images shorter than :data:`ENLARGE_BELOW` pixels are enlarged by an integer
factor (nearest neighbour), so a 32 px result shows its pixels. The raw-size
PNGs that are data (``warped.png``, ``reference.png``, ``matching.png``) are
written elsewhere, at full size.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import ListedColormap, Normalize, hsv_to_rgb
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter, ScalarFormatter

#: Sign-class colours of the thesis's pictures: negative red, near zero green, positive blue.
SIGN_CMAP = ListedColormap(["#d62728", "#2ca02c", "#1f77b4"])
#: Longest side (px) of an image drawn in a picture; longer images are averaged down.
DISPLAY_MAX = 1024
#: Images shorter than this (longest side, px) are enlarged (nearest neighbour) in pictures.
ENLARGE_BELOW = 256
#: Most points along one drawn mesh line; longer lines are subsampled.
LINE_POINTS = 512
#: Most nullset crossings drawn as dots (the title gives the full count).
MAX_DOTS = 20_000
DPI = 110


def new_figure(figsize: tuple[float, float], dpi: int = DPI, **options) -> Figure:
    """A figure on its own Agg canvas (no pyplot, no global figure registry)."""
    fig = Figure(figsize=figsize, dpi=dpi, **options)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> None:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")


# ---------------------------------------------------------------------------
# display sizes


def display_scale(shape: tuple[int, ...], limit: int = DISPLAY_MAX,
                  enlarge_below: int = ENLARGE_BELOW) -> float:
    """Display pixels per image pixel: < 1 for large images, an integer >= 1 otherwise.

    Images longer than ``limit`` shrink to a longest side of ``limit``; images
    shorter than ``enlarge_below`` grow by the integer factor that brings their
    longest side to at least ``enlarge_below`` (a 32 px image: 8x, 256 px).
    """
    longest = max(int(shape[0]), int(shape[1]), 1)
    if longest > limit:
        return limit / longest
    if longest < enlarge_below:
        return float(int(np.ceil(enlarge_below / longest)))
    return 1.0


def display_shape(shape: tuple[int, ...], scale: float) -> tuple[int, int]:
    """``(rows, columns)`` of the display raster of an image of ``shape`` at ``scale``."""
    return max(1, int(round(shape[0] * scale))), max(1, int(round(shape[1] * scale)))


def display_image(image: np.ndarray, scale: float | None = None) -> np.ndarray:
    """``image`` (H, W) or (H, W, C) resized for display: area-averaged down, or enlarged.

    Enlargement is nearest neighbour (each pixel a square block), shrinking is
    OpenCV's area interpolation (each display pixel the mean of its block), so
    neither invents values between pixels. Bool images come back as the float
    fraction of each block that is True.
    """
    image = np.asarray(image)
    if scale is None:
        scale = display_scale(image.shape)
    if scale == 1.0:
        return image
    if image.dtype == bool:
        image = image.astype(np.float32)
    elif image.dtype not in (np.float32, np.float64, np.uint8):
        image = image.astype(np.float32)
    rows, cols = display_shape(image.shape, scale)
    method = cv2.INTER_NEAREST if scale > 1 else cv2.INTER_AREA
    resized = cv2.resize(np.ascontiguousarray(image), (cols, rows), interpolation=method)
    if image.ndim == 3 and resized.ndim == 2:  # OpenCV drops a single channel axis
        resized = resized[..., None]
    return resized


def image_extent(shape: tuple[int, ...]) -> tuple[float, float, float, float]:
    """``imshow`` extent that puts an image of ``shape`` on its own pixel coordinates.

    A display-sized array drawn with this extent lines up with overlays given in
    the full-size image's pixel coordinates (x right, y down, pixel centres at
    integers).
    """
    return (-0.5, shape[1] - 0.5, shape[0] - 0.5, -0.5)


def _image_axes(ax, shape: tuple[int, ...]) -> None:
    ax.set_xlim(-0.5, shape[1] - 0.5)
    ax.set_ylim(shape[0] - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _show(ax, image: np.ndarray, full_shape: tuple[int, ...], **style):
    """Draw the full-size ``image`` display-sized on the full-size pixel coordinates."""
    style = {"cmap": "gray", "vmin": 0, "vmax": 1, "interpolation": "nearest", **style}
    art = ax.imshow(display_image(image), extent=image_extent(full_shape), **style)
    _image_axes(ax, full_shape)
    return art


# ---------------------------------------------------------------------------
# the mesh


def grid_lines_every(shape: tuple[int, int], target: int = 48) -> int:
    """Stride between drawn mesh lines so that about ``target`` lines show per side."""
    return max(1, int(np.ceil(max(shape) / target)))


def mesh_lines(positions: np.ndarray, stride: int,
               points: int = LINE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Every ``stride``-th row and column of the mesh as polylines ``(lines, n, 2)``.

    Each line keeps at most about ``points`` of its nodes (every k-th, the last
    one always), so the drawing costs the same for any mesh size.
    """
    h, w = positions.shape[:2]
    along_rows = np.unique(np.append(np.arange(0, w, max(1, int(np.ceil(w / points)))), w - 1))
    along_cols = np.unique(np.append(np.arange(0, h, max(1, int(np.ceil(h / points)))), h - 1))
    rows = np.asarray(positions[::stride][:, along_rows], dtype=np.float64)
    cols = np.asarray(positions[along_cols][:, ::stride], dtype=np.float64).transpose(1, 0, 2)
    return rows, cols


def draw_mesh(ax, positions: np.ndarray, stride: int, **style) -> None:
    """Draw every ``stride``-th row and column of the mesh (subsampled along each line).

    ``style`` goes to :class:`matplotlib.collections.LineCollection` (``color``,
    ``lw``, ``transform``, ``clip_path``, ...).
    """
    style = {"color": "#ffcc00", "lw": 0.6, **style}
    for lines in mesh_lines(positions, stride):
        ax.add_collection(LineCollection(list(lines), **style), autolim=False)


def plot_grid(path: Path, reference: np.ndarray, positions: np.ndarray,
              title: str = "deformed mesh over the reference") -> None:
    """The deformed mesh drawn over the reference image."""
    fig = new_figure((5, 5))
    ax = fig.add_subplot()
    _show(ax, reference, reference.shape)
    draw_mesh(ax, positions, grid_lines_every(reference.shape))
    ax.set_title(title)
    ax.axis("off")
    _save(fig, path)


# ---------------------------------------------------------------------------
# per-node pictures


def node_raster(positions: np.ndarray, values: np.ndarray, shape: tuple[int, int],
                scale: float, fill: int = -1, band: int = 256) -> np.ndarray:
    """Integer ``values`` (H, W) of the nodes painted where they sit, on a display raster.

    Each node covers a square of ``round(scale)`` display pixels (one more
    when enlarged) centred at its position, so the nodes of an undeformed mesh
    tile the raster; where several nodes meet, the one listed last wins.
    Display pixels no node reaches keep ``fill``. Nodes are processed in bands
    of ``band`` mesh rows, so the temporaries stay a band's size.
    """
    rows, cols = display_shape(shape, scale)
    raster = np.full(rows * cols, fill, dtype=np.int16)
    # one display pixel wider than the node pitch when enlarged, so a mesh stretched by
    # less than 1 / scale shows no cracks between its nodes
    side = max(1, int(round(scale))) + (1 if scale >= 2 else 0)
    for start in range(0, positions.shape[0], band):
        pos = np.asarray(positions[start:start + band], dtype=np.float64).reshape(-1, 2)
        val = np.asarray(values[start:start + band]).ravel().astype(np.int16)
        # first display pixel of each square: pixel i spans [i, i + 1), the node's centre
        # sits at (x + 0.5) * scale
        x0 = np.floor((pos[:, 0] + 0.5) * scale - side / 2 + 0.5).astype(np.int64)
        y0 = np.floor((pos[:, 1] + 0.5) * scale - side / 2 + 0.5).astype(np.int64)
        for oy in range(side):
            py = y0 + oy
            for ox in range(side):
                px = x0 + ox
                inside = (px >= 0) & (px < cols) & (py >= 0) & (py < rows)
                raster[py[inside] * cols + px[inside]] = val[inside]
    return raster.reshape(rows, cols)


def _every(points: np.ndarray, most: int) -> np.ndarray:
    return points[:: max(1, int(np.ceil(len(points) / most)))] if len(points) else points


def plot_sign_classes(
    path: Path, panels: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]]
) -> None:
    """Sign classes (-1 red, 0 green, +1 blue) at the node positions, with crossing points.

    ``panels`` holds ``(title, positions (H, W, 2), classes (H, W), crossings (N, 2))``;
    each node is painted as a pixel-sized square where it sits
    (:func:`node_raster`), so a deformed mesh shows its classes in the
    reference frame. At most :data:`MAX_DOTS` crossings are drawn.
    """
    palette = np.array([[214, 39, 40], [44, 160, 44], [31, 119, 180], [255, 255, 255]],
                       dtype=np.uint8)  # classes -1, 0, +1, then no node
    fig = new_figure((4.2 * len(panels), 4.6))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (title, positions, classes, crossings) in zip(axes, panels, strict=True):
        shape = classes.shape
        scale = display_scale(shape)
        raster = node_raster(positions, classes.astype(np.int16) + 1, shape, scale, fill=3)
        ax.imshow(palette[raster], extent=image_extent(shape), interpolation="nearest")
        _image_axes(ax, shape)
        shown = _every(np.asarray(crossings), MAX_DOTS)
        if len(shown):
            dot = max(0.3, min(4.0, 200.0 / max(shape)))
            ax.scatter(shown[:, 0], shown[:, 1], s=dot, c="#ffdd00", linewidths=0)
        note = f" ({len(shown)} drawn)" if len(shown) < len(crossings) else ""
        ax.set_title(f"{title}: {len(crossings)} crossings{note}", fontsize=9)
    fig.suptitle("Jacobian sign: negative red, positive blue, near zero green; "
                 "yellow: nullset crossings", fontsize=8, y=0.08, va="bottom")
    _save(fig, path)


def region_colours(count: int) -> np.ndarray:
    """``(count + 1, 3)`` uint8 colours: black for label 0, shuffled bright ones after."""
    rng = np.random.default_rng(0)
    colours = rng.integers(40, 256, size=(max(count, 1) + 1, 3), dtype=np.uint8)
    colours[0] = 0
    return colours


def plot_regions(path: Path, labels: np.ndarray, count: int) -> None:
    """Region labels (connected same-sign components) in shuffled colours.

    Labels are picked, not averaged, for display: every ``k``-th node of a
    large mesh, each node an enlarged block of a small one.
    """
    shape = labels.shape
    step = max(1, int(np.ceil(max(shape) / DISPLAY_MAX)))
    picked = labels[::step, ::step]
    scale = display_scale(picked.shape)
    if scale > 1:
        picked = np.repeat(np.repeat(picked, int(scale), axis=0), int(scale), axis=1)
    fig = new_figure((5, 5))
    ax = fig.add_subplot()
    ax.imshow(region_colours(count)[picked], extent=image_extent(shape), interpolation="nearest")
    _image_axes(ax, shape)
    ax.set_title(f"{count} regions")
    ax.axis("off")
    _save(fig, path)


# ---------------------------------------------------------------------------
# curves


def _value_axis(ax, values: np.ndarray, signed: bool) -> None:
    """A y axis suited to the data's range: log for a positive span of decades, else linear.

    Float residue around an exact zero (a median of 1e-44 where the data is 0)
    is not a scale: values below ``1e-9`` of the curve's largest magnitude
    count as zero, and a curve that is all zero gets a plain 0 axis.
    """
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return
    biggest = float(np.abs(finite).max())
    if not signed and finite.min() > 0 and finite.max() / finite.min() >= 30:
        ax.set_yscale("log")
        ax.yaxis.set_minor_formatter(NullFormatter())
        return
    if biggest < 1e-300 or np.all(np.abs(finite) <= 1e-9 * max(biggest, 1e-300)):
        ax.set_ylim(-1, 1)
        ax.set_yticks([0])
        return
    formatter = ScalarFormatter(useMathText=True)
    formatter.set_powerlimits((-3, 4))
    ax.yaxis.set_major_formatter(formatter)


def _clean(values: np.ndarray) -> np.ndarray:
    """``values`` with entries below 1e-9 of the largest magnitude set to exactly 0."""
    values = np.asarray(values, dtype=np.float64)
    finite = np.abs(values[np.isfinite(values)])
    if finite.size:
        values = np.where(np.abs(values) <= 1e-9 * finite.max(), 0.0, values)
    return values


def label_rows(starts: Sequence[float], texts: Sequence[str], span: tuple[float, float],
               char_width: float = 0.011, rows: int = 3) -> list[int | None]:
    """Row (0 = top) of each label at axes position ``starts`` so that none overlap.

    A label occupies ``len(text) * char_width`` of the axes width from its
    start; it goes to the first row whose previous label has ended, or is
    left out (``None``) when all ``rows`` rows are taken there.
    """
    low, high = span
    width = max(high - low, 1e-12)
    ends = [-np.inf] * rows
    placed: list[int | None] = []
    for start, text in zip(starts, texts, strict=True):
        left = (start - low) / width
        right = left + len(text) * char_width
        row = next((r for r in range(rows) if ends[r] <= left), None)
        if row is not None:
            ends[row] = right + 0.004
        placed.append(row)
    return placed


#: The curves of ``sad.png``: column, axis label, signed.
CURVES = (
    ("cost", "optimized cost\n(objective total)", False),
    ("sad", "SAD: sum |d|", False),
    ("md", "median determinant\n(MD, median of d)", True),
    ("mad", "median absolute\ndeterminant (MAD)", False),
)


def plot_curves(path: Path, history: Sequence[dict]) -> None:
    """The optimized cost, SAD, MD and MAD per iteration, cycle boundaries and blurs marked."""
    total = np.array([row["total_iteration"] for row in history], dtype=np.float64)
    curves = [c for c in CURVES if any(row.get(c[0]) is not None for row in history)]
    fig = new_figure((7.5, 1.9 * len(curves) + 0.8), layout="constrained")
    axes = fig.subplots(len(curves), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (key, label, signed) in zip(axes, curves, strict=True):
        values = _clean([np.nan if row.get(key) is None else row[key] for row in history])
        ax.plot(total, values, lw=1)
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
        _value_axis(ax, values, signed)
    starts = [row["total_iteration"] for row in history if row["iteration"] == 0]
    blurs = [row["blur"] for row in history if row["iteration"] == 0]
    factors = [row.get("downsample", 1) for row in history if row["iteration"] == 0]
    for ax in axes:
        for start in starts[1:]:
            ax.axvline(start, color="0.5", lw=0.8, ls="--")
    ends = [*starts[1:], total[-1]]
    for start, end, factor in zip(starts, ends, factors, strict=True):
        if factor > 1:  # a coarser mesh: its SAD sums over fewer nodes
            for ax in axes:
                ax.axvspan(start, end, color="0.9", lw=0, zorder=0)
    texts = [f"b={blur}" for blur in blurs]
    span = (float(total.min()), float(max(total.max(), total.min() + 1)))
    axes[0].set_xlim(*span)
    for start, text, row in zip(starts, texts, label_rows(starts, texts, span), strict=True):
        if row is not None:
            axes[0].annotate(text, (start, 1 - 0.11 * row), xycoords=("data", "axes fraction"),
                             fontsize=7, va="top", ha="left", color="0.35")
    title = "registration progress: cost, SAD, MD, MAD per iteration (b = blur count)"
    if max(factors, default=1) > 1:
        sizes = ", ".join(f"{f}x{f}" for f in sorted(set(factors) - {1}))
        title += (f"\nshaded: cycles on a downsampled mesh, a node per {sizes} px "
                  "(SAD sums over fewer nodes)")
    fig.suptitle(title, fontsize=9)
    axes[-1].set_xlabel("iteration (all cycles)")
    _save(fig, path)


# ---------------------------------------------------------------------------
# images of the pair


def checkerboard(a: np.ndarray, b: np.ndarray, tiles: int = 8) -> np.ndarray:
    """Alternate square tiles of ``a`` and ``b`` (about ``tiles`` per side)."""
    size = max(1, int(np.ceil(max(a.shape) / tiles)))
    rows = (np.arange(a.shape[0]) // size)[:, None]
    cols = (np.arange(a.shape[1]) // size)[None, :]
    return np.where((rows + cols) % 2 == 0, a, b)


def difference_image(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed difference ``a - b`` mapped to [0, 1] around mid-gray."""
    return np.clip(0.5 + 0.5 * (np.asarray(a) - np.asarray(b)), 0.0, 1.0)


def absolute_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``|a - b|`` in float32 (half the memory of float64; pictures need no more)."""
    return np.abs(np.asarray(a, dtype=np.float32) - np.asarray(b, dtype=np.float32))


def shared_vmax(*differences: np.ndarray, percentile: float = 99.5) -> float:
    """One colour-scale top for several difference images, so that they compare.

    The largest of their ``percentile``-th percentiles (finite values), so one
    hot pixel does not wash the picture out; at least 1/255, so identical
    images show black rather than noise.
    """
    tops = [float(np.percentile(d[np.isfinite(d)], percentile))
            for d in differences if np.isfinite(d).any()]
    return max([1.0 / 255.0, *tops])


def plot_difference(path: Path, difference: np.ndarray, vmax: float, title: str,
                    covered: np.ndarray | None = None) -> None:
    """An absolute difference image on the colour scale ``[0, vmax]``, with its colour bar.

    Pixels outside ``covered`` (no deformed triangle reaches them) are grey.
    """
    shown = display_image(difference).astype(np.float32)
    if covered is not None:
        shown = np.ma.masked_where(display_image(covered) < 0.5, shown)
    fig = new_figure((5.6, 5))
    ax = fig.add_subplot()
    cmap = _colormap("magma", bad="0.6")
    art = ax.imshow(shown, cmap=cmap, vmin=0, vmax=vmax, interpolation="nearest",
                    extent=image_extent(difference.shape))
    _image_axes(ax, difference.shape)
    fig.colorbar(art, ax=ax, fraction=0.046, pad=0.03, label="absolute difference (0..1 scale)")
    ax.set_title(title, fontsize=9)
    _save(fig, path)


def _colormap(name: str, bad: str | None = None):
    from matplotlib import colormaps

    cmap = colormaps[name]
    return cmap.with_extremes(bad=bad) if bad is not None else cmap


def write_image_picture(path: Path, image: np.ndarray) -> None:
    """A gray [0, 1] image as a display-sized PNG (no axes): enlarged or averaged down."""
    shown = display_image(np.asarray(image, dtype=np.float32))
    if not cv2.imwrite(str(path), np.clip(np.rint(shown * 255.0), 0, 255).astype(np.uint8)):
        raise OSError(f"cannot write {path}")


# ---------------------------------------------------------------------------
# the displacement field


def field_hsv(field: np.ndarray, vmax: float | None = None) -> tuple[np.ndarray, float]:
    """Colour-wheel coding of a displacement field ``(H, W, 2)`` as HSV in [0, 1].

    Hue is the direction, ``atan2(dy, dx)`` in image coordinates (x right,
    y down) as a fraction of a turn; value is the length over ``vmax`` (default
    the 99th percentile of the lengths), clipped at 1; saturation is 1.

    Returns
    -------
    hsv : ndarray, shape (H, W, 3)
    vmax : float
        The length shown at full value.
    """
    dx = np.asarray(field[..., 0], dtype=np.float64)
    dy = np.asarray(field[..., 1], dtype=np.float64)
    length = np.hypot(dx, dy)
    if vmax is None:
        vmax = float(np.percentile(length, 99)) if length.size else 0.0
        vmax = vmax if vmax > 0 else max(float(length.max(initial=0.0)), 1e-12)
    hue = (np.arctan2(dy, dx) / (2 * np.pi)) % 1.0
    hsv = np.stack([hue, np.ones_like(hue), np.clip(length / vmax, 0.0, 1.0)], axis=-1)
    return hsv, vmax


def colour_wheel(size: int = 81) -> np.ndarray:
    """RGBA legend of :func:`field_hsv`: the colour of each direction and length up to 1."""
    y, x = np.mgrid[-1:1:size * 1j, -1:1:size * 1j]
    hsv, _ = field_hsv(np.stack([x, y], axis=-1), vmax=1.0)
    rgba = np.concatenate([hsv_to_rgb(hsv), np.ones(x.shape + (1,))], axis=-1)
    rgba[np.hypot(x, y) > 1, 3] = 0.0
    return rgba


def quiver_grid(shape: tuple[int, int], per_side: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the arrows: about ``per_side`` per side, centred."""
    step = max(1, int(np.ceil(max(shape) / per_side)))
    return (np.arange(step // 2, shape[0], step), np.arange(step // 2, shape[1], step))


def plot_field(path: Path, field: np.ndarray) -> None:
    """The displacement as a colour wheel (with its legend) beside a quiver plot.

    ``field`` is the dense field in the reference frame,
    ``reference(x) = matching(x + u(x))``. The arrows are scaled so that the
    longest spans 0.9 of their spacing; the title gives the factor.
    """
    shape = field.shape[:2]
    small = display_image(np.asarray(field, dtype=np.float32))
    hsv, vmax = field_hsv(small)
    fig = new_figure((10, 5))
    ax_c, ax_q = fig.subplots(1, 2)
    ax_c.imshow(hsv_to_rgb(hsv), extent=image_extent(shape), interpolation="nearest")
    _image_axes(ax_c, shape)
    ax_c.set_title(f"direction (hue) and length (value; full at {vmax:.3g} px)", fontsize=9)
    legend = ax_c.inset_axes((0.78, 0.78, 0.2, 0.2))
    legend.imshow(colour_wheel(), extent=(-1, 1, 1, -1))
    legend.set_axis_off()
    rows, cols = quiver_grid(shape)
    u = np.asarray(field[rows][:, cols], dtype=np.float64)
    spacing = rows[1] - rows[0] if len(rows) > 1 else max(shape)
    longest = float(np.hypot(u[..., 0], u[..., 1]).max(initial=0.0))
    factor = 0.9 * spacing / longest if longest > 0 else 1.0
    gx, gy = np.meshgrid(cols, rows)
    ax_q.quiver(gx, gy, u[..., 0] * factor, u[..., 1] * factor, angles="xy",
                scale_units="xy", scale=1, width=0.004, color="#1f3b73")
    _image_axes(ax_q, shape)
    ax_q.set_title(f"displacement u (arrows x{factor:.3g}; longest {longest:.3g} px)",
                   fontsize=9)
    fig.suptitle("displacement field in the reference frame: reference(x) = matching(x + u(x))",
                 fontsize=9)
    _save(fig, path)


def map_jacobian(field: np.ndarray, band: int = 256) -> np.ndarray:
    """Determinant of the Jacobian of the map ``x -> x + u(x)``, float32 ``(H, W)``.

    ``det(I + grad u) = (1 + du_x/dx)(1 + du_y/dy) - du_x/dy du_y/dx`` with
    central differences (one-sided at the border, :func:`numpy.gradient`),
    the formula of :func:`jacreg.metrics.map_jacobian_min`. Below 1 the map
    compresses, above 1 it expands, at or below 0 it folds. This is the map's
    Jacobian, not the "Jacobian" determinant ``d`` of the gradient pair that
    the method optimises. Computed in bands of ``band`` rows with a one-row
    halo, which gives the same numbers as the whole array at a band's memory.
    """
    h = field.shape[0]
    det = np.empty(field.shape[:2], dtype=np.float32)
    for start in range(0, h, band):
        stop = min(h, start + band)
        lo, hi = max(0, start - 1), min(h, stop + 1)  # a halo row keeps differences central
        part = np.asarray(field[lo:hi], dtype=np.float32)
        dux_dy, dux_dx = _gradient2(part[..., 0])
        duy_dy, duy_dx = _gradient2(part[..., 1])
        full = (1.0 + dux_dx) * (1.0 + duy_dy) - dux_dy * duy_dx
        det[start:stop] = full[start - lo:stop - lo]
    return det


def _gradient2(plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d/dy, d/dx)`` of a plane; zero along an axis of length 1."""
    dy = np.gradient(plane, axis=0) if plane.shape[0] > 1 else np.zeros_like(plane)
    dx = np.gradient(plane, axis=1) if plane.shape[1] > 1 else np.zeros_like(plane)
    return dy, dx


def fold_display(det: np.ndarray) -> np.ndarray:
    """Bool display raster: True where any pixel of the block folds (``det <= 0``).

    Averaging would hide a one-pixel fold in a large image; a block is marked
    when any of its pixels folds.
    """
    return display_image((det <= 0).astype(np.float32)) > 0


def plot_map_jacobian(path: Path, field: np.ndarray) -> None:
    """The map's Jacobian determinant, diverging colours centred on 1, folds in black."""
    det = map_jacobian(field)
    shape = det.shape
    shown = display_image(det)
    folds = fold_display(det)
    fold_count = int(np.count_nonzero(det <= 0))
    low, high = float(det.min()), float(det.max())
    width = max(abs(1.0 - low), abs(high - 1.0), 1e-3)
    fig = new_figure((5.8, 5))
    ax = fig.add_subplot()
    art = ax.imshow(shown, cmap="RdBu_r", norm=Normalize(1.0 - width, 1.0 + width),
                    interpolation="nearest", extent=image_extent(shape))
    overlay = np.zeros(folds.shape + (4,), dtype=np.uint8)
    overlay[folds, 3] = 255  # opaque black where the map folds
    ax.imshow(overlay, interpolation="nearest", extent=image_extent(shape))
    _image_axes(ax, shape)
    fig.colorbar(art, ax=ax, fraction=0.046, pad=0.03,
                 label="det(I + grad u): < 1 compresses, > 1 expands")
    ax.set_title(f"Jacobian determinant of the map x -> x + u(x), min {low:.3g}\n"
                 f"black: folds (det <= 0), {fold_count} px ({fold_count / det.size:.2%})",
                 fontsize=9)
    _save(fig, path)


# ---------------------------------------------------------------------------
# snapshots


def snapshot_frames(snapshots: Sequence[tuple[int, np.ndarray]],
                    cycles: Sequence[tuple[int, int]],
                    final: np.ndarray | None = None) -> list[tuple[str, np.ndarray]]:
    """Titled frames of the mesh snapshots: one per iteration, the final state last.

    Parameters
    ----------
    snapshots : sequence of (int, ndarray)
        ``(total iteration, positions)`` in run order; a cycle's iteration 0 is
        the previous cycle's end, so a total iteration seen twice is drawn once.
    cycles : sequence of (int, int)
        ``(blur, iterations)`` of every cycle, in order.
    final : ndarray, optional
        The final positions, appended when the last snapshot is not the end.

    Returns
    -------
    list of (str, ndarray)
        ``(title, positions)``; the title names the cycle (numbered as in
        ``sad.csv``), its blur count and the iteration within the cycle.
    """
    ends = np.cumsum([iterations for _, iterations in cycles])
    total_end = int(ends[-1]) if len(ends) else 0
    seen: set[int] = set()
    frames = []
    items = list(snapshots)
    if final is not None and (not items or items[-1][0] < total_end or not cycles):
        items.append((total_end, final))
    for total, positions in items:
        if total in seen:
            continue
        seen.add(total)
        if cycles:
            # the cycle that produced this state: a boundary belongs to the cycle it ended
            index = int(min(np.searchsorted(ends, total, side="left"), len(cycles) - 1))
            start = int(ends[index - 1]) if index else 0
            blur = cycles[index][0]
            end = " (end)" if total == total_end and final is not None else ""
            title = f"cycle {index}, blur {blur}, iteration {total - start}{end}"
        else:
            title = f"iteration {total}"
        frames.append((title, positions))
    return frames


def mesh_frames(reference: np.ndarray, frames: Sequence[tuple[str, np.ndarray]],
                scale: int = 4) -> list[np.ndarray]:
    """RGB frames (uint8) of the mesh over the reference, one per titled snapshot."""
    background = display_image(reference)
    rendered = []
    for title, positions in frames:
        fig = new_figure((3, 3), dpi=80 * scale // 4)
        ax = fig.add_subplot()
        ax.imshow(background, cmap="gray", vmin=0, vmax=1, interpolation="nearest",
                  extent=image_extent(reference.shape))
        draw_mesh(ax, positions, grid_lines_every(reference.shape, 24))
        _image_axes(ax, reference.shape)
        ax.set_title(title, fontsize=7)
        ax.axis("off")
        fig.canvas.draw()
        rendered.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    return rendered


def write_snapshots(folder: Path, reference: np.ndarray,
                    frames: Sequence[tuple[str, np.ndarray]]) -> None:
    """``snapshots.png`` (a strip of frames) and ``snapshots.gif`` (animated)."""
    from PIL import Image

    images = mesh_frames(reference, frames)
    if not images:
        return
    per_row = 8
    h, w = images[0].shape[:2]
    rows = int(np.ceil(len(images) / per_row))
    strip = np.full((rows * h, min(len(images), per_row) * w, 3), 255, dtype=np.uint8)
    for i, frame in enumerate(images):
        r, c = divmod(i, per_row)
        strip[r * h : (r + 1) * h, c * w : (c + 1) * w] = frame
    Image.fromarray(strip).save(folder / "snapshots.png")
    gif = [Image.fromarray(f) for f in images]
    gif[0].save(folder / "snapshots.gif", save_all=True, append_images=gif[1:],
                duration=150, loop=0)
