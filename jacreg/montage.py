"""Montages of a sweep: one picture per grid point, laid out as a labelled table.

The layout follows the thesis's appendix tables: the swept values of the row
keys label the rows, those of the column keys the columns (one header line per
key, so two column keys give a two-level header whose upper labels span their
groups), and the two input images stand beside the table. A cell shows either
the run's warped image (``montage.png``) or its deformed mesh over the
reference (``montage_grid.png``); a grid point that failed or has not run is a
grey cell saying so.

Only drawing lives here; the sweep decides what goes in which cell.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .plots import draw_mesh, grid_lines_every  # noqa: E402

CELL = 0.95  # in: side of one picture
GAP = 0.06  # in: space between cells
CAPTION = 0.16  # in: height of the figure line under each cell
BAND = 0.24  # in: height of one column-header line
LABEL = 1.05  # in: width of one row-label column
TITLE = 0.3  # in: height of the title line
MARGIN = 0.08  # in: frame around everything
FONT = 7.5
GREY = "0.82"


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
    """Positions in inches from the top-left corner, turned into figure fractions."""

    def __init__(self, rows: Axis, columns: Axis, side: int, title: bool):
        self.rows, self.columns = rows, columns
        self.pitch_x = CELL + GAP
        self.pitch_y = CELL + CAPTION + GAP
        self.side_width = (self.pitch_x + GAP) if side else 0.0
        self.labels_width = LABEL * rows.levels
        self.top = MARGIN + (TITLE if title else 0.0)
        self.header = BAND * (columns.levels + (1 if rows.levels else 0))
        self.x0 = MARGIN + self.side_width + self.labels_width  # left edge of the cells
        self.y0 = self.top + self.header  # top edge of the cells
        table_height = self.header + len(rows) * self.pitch_y
        side_height = side * self.pitch_y + BAND
        self.width = self.x0 + len(columns) * self.pitch_x + MARGIN
        self.height = self.top + max(table_height, side_height) + MARGIN

    def rect(self, x: float, y: float, w: float, h: float) -> list[float]:
        """Figure-fraction rectangle of a box given in inches from the top-left."""
        return [x / self.width, 1.0 - (y + h) / self.height, w / self.width, h / self.height]

    def cell(self, row: int, column: int) -> tuple[float, float]:
        """Top-left corner (in) of the picture of cell ``(row, column)``."""
        return self.x0 + column * self.pitch_x, self.y0 + row * self.pitch_y


def _text_box(fig, layout: _Layout, box: tuple[float, float, float, float], text: str,
              *, align: str = "center", shade: bool = False, clip: bool = True,
              **style) -> None:
    ax = fig.add_axes(layout.rect(*box))
    ax.set_axis_off()
    if shade:
        ax.add_patch(plt.Rectangle((0.01, 0.06), 0.98, 0.88, color="0.93", lw=0,
                                   transform=ax.transAxes))
    x = {"center": 0.5, "right": 0.97, "left": 0.03}[align]
    ax.text(x, 0.5, text, ha=align, va="center", fontsize=FONT, transform=ax.transAxes,
            clip_on=clip, **style)


def _column_header(fig, layout: _Layout) -> None:
    columns, rows = layout.columns, layout.rows
    left = MARGIN + layout.side_width
    for level in range(columns.levels):
        y = layout.top + level * BAND
        _text_box(fig, layout, (left, y, layout.labels_width, BAND), columns.names[level],
                  align="right", clip=False, style="italic")
        for first, count, label in columns.spans(level):
            x = layout.x0 + first * layout.pitch_x
            _text_box(fig, layout, (x, y, count * layout.pitch_x - GAP, BAND), label,
                      shade=True)
    if rows.levels:
        y = layout.top + columns.levels * BAND
        for level, name in enumerate(rows.names):
            _text_box(fig, layout, (left + level * LABEL, y, LABEL, BAND), name,
                      style="italic")


def _row_header(fig, layout: _Layout) -> None:
    rows = layout.rows
    left = MARGIN + layout.side_width
    for level in range(rows.levels):
        for first, count, label in rows.spans(level):
            y = layout.y0 + first * layout.pitch_y
            box = (left + level * LABEL, y, LABEL - GAP, count * layout.pitch_y - GAP)
            _text_box(fig, layout, box, label.replace("-", "-\n", 1) if len(label) > 12
                      else label, shade=True)


def _image_axes(fig, layout: _Layout, x: float, y: float):
    ax = fig.add_axes(layout.rect(x, y, CELL, CELL))
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_linewidth(0.4)
        spine.set_color("0.6")
    return ax


def _read_gray(path: Path) -> np.ndarray | None:
    data = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
    return None if data is None else data.astype(np.float64) / 255.0


def _draw_missing(ax, word: str) -> None:
    ax.set_facecolor(GREY)
    ax.text(0.5, 0.5, word, ha="center", va="center", fontsize=FONT, color="0.25",
            transform=ax.transAxes)


def _draw_warped(ax, folder: Path) -> bool:
    image = _read_gray(folder / "warped.png")
    if image is None:
        return False
    ax.imshow(image, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    return True


def _draw_mesh_cell(ax, folder: Path) -> bool:
    background = _read_gray(folder / "reference.png")
    nodes = folder / "nodes.npz"
    if background is None or not nodes.is_file():
        return False
    with np.load(nodes) as data:
        positions = data["final"]
    ax.imshow(background, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    draw_mesh(ax, positions, grid_lines_every(background.shape, 16), lw=0.35)
    ax.set_xlim(-0.5, background.shape[1] - 0.5)
    ax.set_ylim(background.shape[0] - 0.5, -0.5)
    return True


def _cells(fig, layout: _Layout, cells: dict[tuple[int, int], Cell], kind: str) -> None:
    draw = _draw_mesh_cell if kind == "grid" else _draw_warped
    for row in range(len(layout.rows)):
        for column in range(len(layout.columns)):
            x, y = layout.cell(row, column)
            ax = _image_axes(fig, layout, x, y)
            cell = cells.get((row, column), Cell("missing"))
            if cell.status != "finished" or cell.folder is None:
                _draw_missing(ax, cell.status)
            elif not draw(ax, cell.folder):
                _draw_missing(ax, "no picture")
            if cell.caption:
                _text_box(fig, layout, (x - GAP / 2, y + CELL, CELL + GAP, CAPTION),
                          cell.caption, fontsize=FONT - 1.5, color="0.2")


def _side(fig, layout: _Layout, side: Sequence[tuple[str, np.ndarray]]) -> None:
    for index, (name, image) in enumerate(side):
        y = layout.y0 + index * layout.pitch_y
        _text_box(fig, layout, (MARGIN, y - BAND, CELL, BAND), name, style="italic")
        ax = _image_axes(fig, layout, MARGIN, y)
        ax.imshow(image, cmap="gray", vmin=0, vmax=1, interpolation="nearest")


def plot_montage(
    path: Path,
    rows: Axis,
    columns: Axis,
    cells: dict[tuple[int, int], Cell],
    *,
    side: Sequence[tuple[str, np.ndarray]] = (),
    kind: str = "warped",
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
    side : sequence of (str, ndarray)
        Named images shown beside the table (the reference and matching inputs).
    kind : {"warped", "grid"}
        Draw each run's ``warped.png``, or its final mesh over its ``reference.png``.
    title : str, optional
        A line above everything.
    dpi : int
        Resolution of the PNG.
    """
    if kind not in ("warped", "grid"):
        raise ValueError(f"kind must be 'warped' or 'grid', got {kind!r}")
    layout = _Layout(rows, columns, len(side), title is not None)
    fig = plt.figure(figsize=(layout.width, layout.height))
    if title is not None:
        _text_box(fig, layout, (MARGIN, MARGIN, layout.width - 2 * MARGIN, TITLE), title,
                  align="left", fontweight="bold")
    _column_header(fig, layout)
    _row_header(fig, layout)
    _cells(fig, layout, cells, kind)
    _side(fig, layout, side)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
