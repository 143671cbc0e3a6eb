"""The pictures' common ground (figures, display sizes) and the pictures of the image pair.

The pictures of a run are split by subject: this module (figures, display
sizes, differences, checkerboard), :mod:`.mesh` (the mesh, sign classes,
regions, snapshots), :mod:`.curves` (``sad.png``) and :mod:`.field` (the
displacement field and the map's Jacobian).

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

from pathlib import Path

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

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


#: zlib level of the pictures' PNGs: 1 encodes several times faster than PIL's default 6
#: (the encoding was a third of a picture's time) for files about a fifth larger.
PNG_COMPRESS_LEVEL = 1


#: Margin (inches) around the drawn content of a saved figure (matplotlib's ``pad_inches``).
PAD_INCHES = 0.1


def save_figure(fig: Figure, path: Path) -> None:
    """Save ``fig`` as a PNG at :data:`DPI`, cropped to its content (a tight bounding box).

    What ``savefig(bbox_inches='tight')`` writes, drawn once: the figure is
    drawn on its own canvas and its tight box (plus :data:`PAD_INCHES`, white)
    cut out. ``savefig`` draws twice, once to measure the box and once to save,
    and that first pass was a third of a picture's time. The crop may sit up to
    half a pixel from where ``savefig`` puts the content. When the content
    reaches beyond the canvas, ``savefig`` draws it again into the box already
    measured (two draws, as before, and the same pixels).
    """
    if fig.dpi != DPI:
        fig.savefig(path, dpi=DPI, bbox_inches="tight", pad_inches=PAD_INCHES,
                    pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
        return
    fig.canvas.draw()
    box = fig.get_tightbbox(fig.canvas.get_renderer())
    crop = _crop(fig, box)
    if crop is None:
        fig.savefig(path, dpi=DPI, bbox_inches=box.padded(PAD_INCHES),
                    pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
        return
    bgr = cv2.cvtColor(crop, cv2.COLOR_RGBA2BGR)
    if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESS_LEVEL]):
        raise OSError(f"cannot write {path}")


def _crop(fig: Figure, box) -> np.ndarray | None:
    """The drawn canvas of ``fig`` cut to ``box`` (inches) padded; ``None`` if ``box`` spills.

    ``None`` when the content's box reaches outside the canvas by more than
    half a pixel: a crop would lose what spills over. Padding beyond the
    canvas is filled with the figure's background colour.
    """
    buffer = np.asarray(fig.canvas.buffer_rgba())
    height, width = buffer.shape[:2]
    x0, y0, x1, y1 = (value * fig.dpi for value in box.extents)  # display pixels, y up
    if x0 < -0.5 or y0 < -0.5 or x1 > width + 0.5 or y1 > height + 0.5:
        return None
    pad = PAD_INCHES * fig.dpi
    x0, y0, x1, y1 = x0 - pad, y0 - pad, x1 + pad, y1 + pad
    # savefig's canvas for the box: int(width) x int(height) pixels, the content shifted by
    # the box's corner (rows counted from the top: row = box top - y)
    columns, rows = int(x1 - x0), int(y1 - y0)
    left, top = int(round(x0)), int(round(height - y1))
    out = np.empty((rows, columns, 4), dtype=np.uint8)
    out[...] = np.round(np.asarray(fig.get_facecolor()) * 255).astype(np.uint8)
    inside_top, inside_left = max(top, 0), max(left, 0)
    inside_bottom, inside_right = min(top + rows, height), min(left + columns, width)
    out[inside_top - top:inside_bottom - top, inside_left - left:inside_right - left] = \
        buffer[inside_top:inside_bottom, inside_left:inside_right]
    return out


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


def image_axes(ax, shape: tuple[int, ...]) -> None:
    ax.set_xlim(-0.5, shape[1] - 0.5)
    ax.set_ylim(shape[0] - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def show_image(ax, image: np.ndarray, full_shape: tuple[int, ...], **style):
    """Draw the full-size ``image`` display-sized on the full-size pixel coordinates."""
    style = {"cmap": "gray", "vmin": 0, "vmax": 1, "interpolation": "nearest", **style}
    art = ax.imshow(display_image(image), extent=image_extent(full_shape), **style)
    image_axes(ax, full_shape)
    return art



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


#: Colour of a mask's outline (``reference_mask``) on the pictures: cyan, (B, G, R) for OpenCV.
OUTLINE_COLOUR, OUTLINE_BGR = "cyan", (255, 255, 0)


def draw_outline(ax, mask: np.ndarray) -> None:
    """The outline of ``mask`` (bool, full size) on ``ax``, in full-size pixel coordinates."""
    shown = display_image(mask)
    (h, w), (rows, cols) = mask.shape, shown.shape
    xs = (np.arange(cols) + 0.5) * (w / cols) - 0.5  # display pixel centres, full-size units
    ys = (np.arange(rows) + 0.5) * (h / rows) - 0.5
    ax.contour(xs, ys, shown, levels=[0.5], colors=OUTLINE_COLOUR, linewidths=0.8)


def outline_pixels(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The pixels of a ``shape`` raster on the edge of ``mask`` (inside, next to outside)."""
    inside = (display_image(mask) >= 0.5).astype(np.uint8)
    if inside.shape != tuple(shape):
        inside = cv2.resize(inside, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    # an inside pixel with a 4-neighbour outside; beyond the image counts as inside (as
    # scipy.ndimage.binary_erosion with border_value=1, which a run no longer imports)
    core = cv2.erode(inside, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)),
                     borderType=cv2.BORDER_CONSTANT, borderValue=1)
    return inside.astype(bool) & ~core.astype(bool)


def plot_difference(path: Path, difference: np.ndarray, vmax: float, title: str,
                    covered: np.ndarray | None = None,
                    outline: np.ndarray | None = None) -> None:
    """An absolute difference image on the colour scale ``[0, vmax]``, with its colour bar.

    Pixels outside ``covered`` (no deformed triangle reaches them) are grey;
    ``outline`` (a mask) is drawn as a cyan line.
    """
    shown = display_image(difference).astype(np.float32)
    if covered is not None:
        shown = np.ma.masked_where(display_image(covered) < 0.5, shown)
    fig = new_figure((5.6, 5))
    ax = fig.add_subplot()
    cmap = colormap("magma", bad="0.6")
    art = ax.imshow(shown, cmap=cmap, vmin=0, vmax=vmax, interpolation="nearest",
                    extent=image_extent(difference.shape))
    image_axes(ax, difference.shape)
    if outline is not None:
        draw_outline(ax, outline)
    fig.colorbar(art, ax=ax, fraction=0.046, pad=0.03, label="absolute difference (0..1 scale)")
    ax.set_title(title, fontsize=9)
    save_figure(fig, path)


def colormap(name: str, bad: str | None = None):
    from matplotlib import colormaps

    cmap = colormaps[name]
    return cmap.with_extremes(bad=bad) if bad is not None else cmap


def write_image_picture(path: Path, image: np.ndarray, outline: np.ndarray | None = None
                        ) -> None:
    """A gray [0, 1] image as a display-sized PNG (no axes): enlarged or averaged down.

    With ``outline`` (a mask of the image's size) its edge is drawn in cyan (a colour PNG).
    """
    shown = display_image(np.asarray(image, dtype=np.float32))
    gray = np.clip(np.rint(shown * 255.0), 0, 255).astype(np.uint8)
    if outline is not None:
        gray = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
        gray[outline_pixels(outline, shown.shape[:2])] = OUTLINE_BGR
    if not cv2.imwrite(str(path), gray):
        raise OSError(f"cannot write {path}")
