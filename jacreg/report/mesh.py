"""Pictures of the mesh: the grid over the reference, sign classes, regions, snapshots."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection

from .images import (
    DISPLAY_MAX,
    LINE_POINTS,
    MAX_DOTS,
    display_image,
    display_scale,
    display_shape,
    image_axes,
    image_extent,
    new_figure,
    save_figure,
    show_image,
)


def grid_lines_every(shape: tuple[int, int], target: int = 48) -> int:
    """Stride between drawn mesh lines so that about ``target`` lines show per side.

    With the border line that :func:`mesh_lines` always adds, a side shows at
    most ``target + 1`` lines.
    """
    return max(1, int(np.ceil(max(shape) / target)))


def line_indices(count: int, stride: int) -> np.ndarray:
    """Every ``stride``-th of ``count`` mesh lines, and the last one (the mesh's border)."""
    return np.unique(np.append(np.arange(0, count, max(1, stride)), count - 1))


def mesh_lines(positions: np.ndarray, stride: int,
               points: int = LINE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Every ``stride``-th row and column of the mesh as polylines ``(lines, n, 2)``.

    The last row and column are always among them, so a subsampled mesh still
    shows its whole outer border. Each line keeps at most about ``points`` of
    its nodes (every k-th, the last one always), so the drawing costs the same
    for any mesh size.
    """
    h, w = positions.shape[:2]
    along_rows = line_indices(w, int(np.ceil(w / points)))
    along_cols = line_indices(h, int(np.ceil(h / points)))
    rows = np.asarray(positions[line_indices(h, stride)][:, along_rows], dtype=np.float64)
    cols = np.asarray(positions[along_cols][:, line_indices(w, stride)],
                      dtype=np.float64).transpose(1, 0, 2)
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
    """The deformed mesh drawn over the reference image.

    A mesh of more than 48 nodes a side is drawn every k-th line (and its
    border), at most 49 lines a side; the title then says so.
    """
    fig = new_figure((5, 5))
    ax = fig.add_subplot()
    show_image(ax, reference, reference.shape)
    stride = grid_lines_every(reference.shape)
    draw_mesh(ax, positions, stride)
    if stride > 1:
        title += (f"\n(one mesh line in {stride} drawn, and the border; "
                  f"mesh {positions.shape[1]} x {positions.shape[0]})")
    ax.set_title(title)
    ax.axis("off")
    save_figure(fig, path)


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
        image_axes(ax, shape)
        shown = _every(np.asarray(crossings), MAX_DOTS)
        if len(shown):
            dot = max(0.3, min(4.0, 200.0 / max(shape)))
            ax.scatter(shown[:, 0], shown[:, 1], s=dot, c="#ffdd00", linewidths=0)
        note = f" ({len(shown)} drawn)" if len(shown) < len(crossings) else ""
        ax.set_title(f"{title}: {len(crossings)} crossings{note}", fontsize=9)
    fig.suptitle("Jacobian sign: negative red, positive blue, near zero green; "
                 "yellow: nullset crossings", fontsize=8, y=0.08, va="bottom")
    save_figure(fig, path)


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
    image_axes(ax, shape)
    ax.set_title(f"{count} regions")
    ax.axis("off")
    save_figure(fig, path)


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
    """RGB frames (uint8) of the mesh over the reference, one per titled snapshot.

    One figure is drawn for all frames: only the mesh and the title change
    between them (a new figure per frame cost ten times the drawing).
    """
    background = display_image(reference)
    fig = new_figure((3, 3), dpi=80 * scale // 4)
    ax = fig.add_subplot()
    ax.imshow(background, cmap="gray", vmin=0, vmax=1, interpolation="nearest",
              extent=image_extent(reference.shape))
    image_axes(ax, reference.shape)
    ax.axis("off")
    stride = grid_lines_every(reference.shape, 24)
    rendered = []
    for title, positions in frames:
        for collection in list(ax.collections):  # the previous frame's mesh
            collection.remove()
        draw_mesh(ax, positions, stride)
        ax.set_title(title, fontsize=7)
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
    # zlib level 1: the strip of many frames spent more time compressing than drawing
    Image.fromarray(strip).save(folder / "snapshots.png", compress_level=1)
    gif = [Image.fromarray(f) for f in images]
    gif[0].save(folder / "snapshots.gif", save_all=True, append_images=gif[1:],
                duration=150, loop=0)
