"""Montages of a sweep: one picture per grid point, laid out as a labelled table.

The layout follows the thesis's appendix tables: the swept values of the row
keys label the rows, those of the column keys the columns (one header line per
key, so two column keys give a two-level header whose upper labels span their
groups), and the two input images stand beside the table. A cell shows either
the run's warped image (``montage.png``) or its deformed mesh over the
reference image (``montage_grid.png``); a grid point that failed or has not run is a
grey cell saying so.

Only drawing lives here; the sweep decides what goes in which cell.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from matplotlib.patches import Polygon, Rectangle
from matplotlib.transforms import Affine2D

from .images import new_figure
from .mesh import draw_mesh, grid_lines_every

CELL = 0.95  # in: side of one picture
GAP = 0.06  # in: space between cells
CAPTION = 0.16  # in: height of the figure line under each cell
BAND = 0.24  # in: height of one column-header line
LABEL = 1.05  # in: width of one row-label column
TITLE = 0.3  # in: height of the title line
MARGIN = 0.08  # in: frame around everything
FONT = 7.5
GREY = "0.82"
#: Widest table band (in); more columns wrap into further bands below.
MAX_WIDTH = 16.0
#: Longest side of the PNG (px); a taller table is drawn at a lower resolution.
MAX_PIXELS = 8000
#: Longest side (px) of a run's image kept for its cell.
THUMB = 256


@dataclass(frozen=True)
class Axis:
    """One side of the table: its keys and, per row or column, the labels of their values.

    Attributes
    ----------
    names : tuple of str
        The keys' display names, outermost first.
    entries : tuple of tuple of str
        One tuple of value labels per row (or column), in display order.
    """

    names: tuple[str, ...]
    entries: tuple[tuple[str, ...], ...]

    @property
    def levels(self) -> int:
        """Number of keys (header lines) on this side."""
        return len(self.names)

    def __len__(self) -> int:
        return max(1, len(self.entries))

    def spans(self, level: int) -> list[tuple[int, int, str]]:
        """``(first, count, label)`` of the groups of equal values up to ``level``."""
        groups: list[tuple[int, int, str]] = []
        for index, entry in enumerate(self.entries):
            prefix = entry[: level + 1]
            if groups and self.entries[groups[-1][0]][: level + 1] == prefix:
                first, count, label = groups[-1]
                groups[-1] = (first, count + 1, label)
            else:
                groups.append((index, 1, entry[level]))
        return groups


@dataclass(frozen=True)
class Cell:
    """What one table cell shows.

    Attributes
    ----------
    status : str
        ``finished`` (draw the run), anything else is drawn as a grey cell with the word.
    folder : Path, optional
        The run's output folder (holds ``warped.png``, ``reference.png``, ``nodes.npz``).
    caption : str
        A short line of figures drawn under the cell.
    """

    status: str
    folder: Path | None = None
    caption: str = ""


class _Layout:
    """Where everything goes, in inches from the top-left corner of the figure."""

    def __init__(self, rows: Axis, columns: Axis, side: int, title: bool, offset: float = 0.0,
                 first_column: int = 0):
        self.rows, self.columns = rows, columns
        self.first_column = first_column  # index in the whole table of this band's column 0
        self.pitch_x = CELL + GAP
        self.pitch_y = CELL + CAPTION + GAP
        self.side_x = MARGIN
        self.labels_x = MARGIN + ((self.pitch_x + GAP) if side else 0.0)
        self.labels_width = LABEL * rows.levels
        self.top = MARGIN + offset + (TITLE if title else 0.0)
        self.x0 = self.labels_x + self.labels_width  # left edge of the cells
        self.y0 = self.top + BAND * (columns.levels + (1 if rows.levels else 0))  # top edge
        table_bottom = self.y0 + len(rows) * self.pitch_y
        side_bottom = self.y0 + side * self.pitch_y
        self.width = self.x0 + len(columns) * self.pitch_x + MARGIN
        self.height = max(table_bottom, side_bottom) + MARGIN

    def cell(self, row: int, column: int) -> tuple[float, float]:
        """Top-left corner of the picture of cell ``(row, column)``."""
        return self.x0 + column * self.pitch_x, self.y0 + row * self.pitch_y


def _box(ax, x: float, y: float, w: float, h: float, text: str, *, shade: bool = False,
         align: str = "center", **style) -> None:
    """A text label centred (or aligned) in a box, on a light background if ``shade``."""
    if shade:
        ax.add_patch(Rectangle((x, y), w, h, facecolor="0.93", edgecolor="none"))
    tx = {"center": x + w / 2, "right": x + w - 0.04, "left": x + 0.04}[align]
    style = {"fontsize": FONT, **style}
    ax.text(tx, y + h / 2, text, ha=align, va="center", **style)


def _column_header(ax, layout: _Layout) -> None:
    columns, rows = layout.columns, layout.rows
    for level in range(columns.levels):
        y = layout.top + level * BAND
        _box(ax, layout.labels_x, y, layout.labels_width, BAND, columns.names[level],
             align="right", style="italic")
        for first, count, label in columns.spans(level):
            x = layout.x0 + first * layout.pitch_x
            _box(ax, x, y + GAP / 2, count * layout.pitch_x - GAP, BAND - GAP, label,
                 shade=True)
    y = layout.top + columns.levels * BAND
    for level, name in enumerate(rows.names):
        _box(ax, layout.labels_x + level * LABEL, y, LABEL, BAND, name, style="italic")


def _row_header(ax, layout: _Layout) -> None:
    rows = layout.rows
    for level in range(rows.levels):
        for first, count, label in rows.spans(level):
            x = layout.labels_x + level * LABEL
            y = layout.y0 + first * layout.pitch_y
            text = label.replace("-", "-\n", 1) if len(label) > 12 else label
            _box(ax, x, y, LABEL - GAP, count * layout.pitch_y - GAP, text, shade=True)


def _read_gray(path: Path) -> np.ndarray | None:
    """A run's gray PNG on [0, 1], averaged down to at most :data:`THUMB` px per side.

    A cell is about a hundred pixels wide; keeping every run's full-size image
    until the figure is saved would cost the montage of a large sweep gigabytes.
    """
    data = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
    return None if data is None else _thumbnail(data.astype(np.float32) / 255.0)


def _thumbnail(image: np.ndarray) -> np.ndarray:
    scale = THUMB / max(image.shape)
    if scale >= 1:
        return image
    size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
    return cv2.resize(np.asarray(image, dtype=np.float32), size, interpolation=cv2.INTER_AREA)


def _image(ax, image: np.ndarray, x: float, y: float) -> Polygon:
    """Draw ``image`` into the cell at ``(x, y)`` with a thin frame; return the frame.

    The frame is a polygon, not a rectangle, so that it can clip lines drawn with
    ``ax.plot(clip_path=frame)`` (a rectangle becomes a clip box the axes then replaces).
    """
    ax.imshow(image, cmap="gray", vmin=0, vmax=1, interpolation="nearest", aspect="auto",
              extent=(x, x + CELL, y + CELL, y))
    corners = [(x, y), (x + CELL, y), (x + CELL, y + CELL), (x, y + CELL)]
    frame = Polygon(corners, closed=True, fill=False, edgecolor="0.6", lw=0.4)
    ax.add_patch(frame)
    return frame


def _missing(ax, x: float, y: float, word: str) -> None:
    ax.add_patch(Rectangle((x, y), CELL, CELL, facecolor=GREY, edgecolor="0.6", lw=0.4))
    ax.text(x + CELL / 2, y + CELL / 2, word, ha="center", va="center", fontsize=FONT,
            color="0.25")


def _pixels_to_cell(ax, shape: tuple[int, int], x: float, y: float):
    """Transform from pixel coordinates of an image of ``shape`` to its cell at ``(x, y)``."""
    scale = Affine2D().translate(0.5, 0.5).scale(CELL / shape[1], CELL / shape[0])
    return scale.translate(x, y) + ax.transData


def _draw_warped(ax, folder: Path, x: float, y: float, background: np.ndarray | None) -> bool:
    image = _read_gray(folder / "warped.png")
    if image is None:
        return False
    _image(ax, image, x, y)
    return True


def _draw_mesh(ax, folder: Path, x: float, y: float, background: np.ndarray | None) -> bool:
    if background is None:
        background = _read_gray(folder / "reference.png")
    nodes = folder / "nodes.npz"
    if background is None or not nodes.is_file():
        return False
    with np.load(nodes) as data:
        positions = data["final"]
    shape = positions.shape[:2]  # the run's full-size pixel grid (the background may be smaller)
    frame = _image(ax, background, x, y)
    draw_mesh(ax, positions, grid_lines_every(shape, 16), lw=0.35, clip_path=frame,
              transform=_pixels_to_cell(ax, shape, x, y))
    return True


def _cells(ax, layout: _Layout, cells: dict[tuple[int, int], Cell], kind: str,
           background: np.ndarray | None) -> None:
    draw = _draw_mesh if kind == "grid" else _draw_warped
    for row in range(len(layout.rows)):
        for column in range(len(layout.columns)):
            x, y = layout.cell(row, column)
            cell = cells.get((row, layout.first_column + column), Cell("missing"))
            if cell.status != "finished" or cell.folder is None:
                _missing(ax, x, y, cell.status)
            elif not draw(ax, cell.folder, x, y, background):
                _missing(ax, x, y, "no picture")
            if cell.caption:
                ax.text(x + CELL / 2, y + CELL + CAPTION / 2, cell.caption, ha="center",
                        va="center", fontsize=FONT - 1.5, color="0.2")


def _side(ax, layout: _Layout, side: Sequence[tuple[str, np.ndarray, str]]) -> None:
    for index, (name, image, caption) in enumerate(side):
        x, y = layout.side_x, layout.y0 + index * layout.pitch_y
        _box(ax, x, y - BAND, CELL, BAND, name, style="italic")
        _image(ax, image, x, y)
        if caption:
            ax.text(x + CELL / 2, y + CELL + CAPTION / 2, caption, ha="center", va="center",
                    fontsize=FONT - 1.5, color="0.2")


def plot_montage(
    path: Path,
    rows: Axis,
    columns: Axis,
    cells: dict[tuple[int, int], Cell],
    *,
    side: Sequence[tuple[str, np.ndarray, str]] = (),
    kind: str = "warped",
    background: np.ndarray | None = None,
    title: str | None = None,
    dpi: int = 100,
) -> None:
    """Draw the sweep's table of runs into ``path`` (PNG).

    Parameters
    ----------
    path : Path
        The picture to write.
    rows, columns : Axis
        Keys and value labels of the table's rows and columns.
    cells : dict
        ``(row, column) -> Cell``; a missing entry is drawn as a grey ``missing`` cell.
    side : sequence of (str, ndarray, str)
        Name, image and caption of pictures shown beside the table (the two inputs).
    kind : {"warped", "grid"}
        Draw each run's ``warped.png``, or its final mesh (``nodes.npz``) over ``background``.
    background : ndarray, optional
        The image under every mesh (default: each run's preprocessed ``reference.png``).
    title : str, optional
        A line above everything.
    dpi : int
        Resolution of the PNG.
    """
    if kind not in ("warped", "grid"):
        raise ValueError(f"kind must be 'warped' or 'grid', got {kind!r}")
    if background is not None:
        background = _thumbnail(background)
    side = [(name, _thumbnail(image), caption) for name, image, caption in side]
    layouts = table_bands(rows, columns, len(side), title is not None)
    width = max(layout.width for layout in layouts)
    height = layouts[-1].height
    fig = new_figure((width, height), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, 1))  # one axes in inches from the top-left corner
    ax.set_axis_off()
    if title is not None:
        _box(ax, MARGIN, MARGIN, width - 2 * MARGIN, TITLE, title, align="left",
             fontweight="bold")
    for layout in layouts:
        _column_header(ax, layout)
        _row_header(ax, layout)
        _cells(ax, layout, cells, kind, background)
    _side(ax, layouts[0], side)
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    fig.savefig(path, dpi=min(dpi, MAX_PIXELS / max(width, height)))


def table_bands(rows: Axis, columns: Axis, side: int, title: bool,
                max_width: float = MAX_WIDTH) -> list[_Layout]:
    """The table cut into bands of columns stacked top to bottom, each at most ``max_width``.

    Every band repeats the column header (of its own columns) and the row
    labels; the side pictures stand beside the first band. Bands hold equal
    numbers of columns (the last one fewer), at least one.
    """
    probe = _Layout(rows, columns, side, title)
    fits = max(1, int((max_width - probe.x0 - MARGIN + GAP) // probe.pitch_x))
    count = len(columns)
    bands = int(np.ceil(count / fits))
    per_band = int(np.ceil(count / bands))
    layouts: list[_Layout] = []
    offset = 0.0
    for first in range(0, count, per_band):
        part = Axis(columns.names, columns.entries[first:first + per_band])
        layout = _Layout(rows, part, side if not layouts else 0, title and not layouts,
                         offset, first)
        # later bands keep the first band's left edge, so their columns line up
        layout.labels_x, layout.x0 = probe.labels_x, probe.x0
        layout.width = probe.x0 + len(part) * probe.pitch_x + MARGIN
        layouts.append(layout)
        offset = layout.height - MARGIN
    return layouts
