"""Pictures of a run: mesh over the reference, Jacobian sign classes, curves.

Only drawing lives here; every number drawn is computed elsewhere.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

#: Sign-class colours of the thesis's pictures: negative red, near zero green, positive blue.
SIGN_CMAP = ListedColormap(["#d62728", "#2ca02c", "#1f77b4"])


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def grid_lines_every(shape: tuple[int, int], target: int = 48) -> int:
    """Stride between drawn mesh lines so that about ``target`` lines show per side."""
    return max(1, int(np.ceil(max(shape) / target)))


def draw_mesh(ax, positions: np.ndarray, stride: int, **style) -> None:
    """Draw every ``stride``-th row and column of the mesh as polylines."""
    style = {"color": "#ffcc00", "lw": 0.6, **style}
    for row in positions[::stride]:
        ax.plot(row[:, 0], row[:, 1], **style)
    for col in positions[:, ::stride].transpose(1, 0, 2):
        ax.plot(col[:, 0], col[:, 1], **style)


def plot_grid(path: Path, reference: np.ndarray, positions: np.ndarray,
              title: str = "deformed mesh over the reference") -> None:
    """The deformed mesh drawn over the reference image."""
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(reference, cmap="gray", vmin=0, vmax=1)
    draw_mesh(ax, positions, grid_lines_every(reference.shape))
    ax.set_xlim(-0.5, reference.shape[1] - 0.5)
    ax.set_ylim(reference.shape[0] - 0.5, -0.5)
    ax.set_title(title)
    ax.axis("off")
    _save(fig, path)


def plot_sign_classes(
    path: Path, panels: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]]
) -> None:
    """Sign classes (-1 red, 0 green, +1 blue) at the node positions, with crossing points.

    ``panels`` holds ``(title, positions (H, W, 2), classes (H, W), crossings (N, 2))``;
    each node is drawn as a pixel-sized square where it sits, so a deformed
    mesh shows its classes in the reference frame.
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.6), squeeze=False)
    for ax, (title, positions, classes, crossings) in zip(axes[0], panels, strict=True):
        h, w = classes.shape
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_aspect("equal")
        # marker size in points^2 so that one node covers about one pixel
        side = ax.get_window_extent().width / w * 72.0 / fig.dpi
        ax.scatter(positions[..., 0].ravel(), positions[..., 1].ravel(), c=classes.ravel(),
                   cmap=SIGN_CMAP, vmin=-1, vmax=1, marker="s", s=side**2, linewidths=0)
        if len(crossings):
            ax.scatter(crossings[:, 0], crossings[:, 1], s=max(1.0, side**2 / 6), c="#ffdd00",
                       linewidths=0)
        ax.set_title(f"{title}: {len(crossings)} crossings", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Jacobian sign: negative red, positive blue, near zero green; "
                 "yellow: nullset crossings", fontsize=8, y=0.08, va="bottom")
    _save(fig, path)


def plot_regions(path: Path, labels: np.ndarray, count: int) -> None:
    """Region labels (connected same-sign components) in shuffled colours."""
    rng = np.random.default_rng(0)
    colours = rng.uniform(0.15, 1.0, size=(max(count, 1) + 1, 3))
    colours[0] = 0.0
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(colours[labels], interpolation="nearest")
    ax.set_title(f"{count} regions")
    ax.axis("off")
    _save(fig, path)


def plot_curves(path: Path, history: Sequence[dict]) -> None:
    """SAD, MD and MAD per iteration with the cycle boundaries marked."""
    total = np.array([row["total_iteration"] for row in history])
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    for ax, key, label in zip(axes, ("sad", "md", "mad"),
                              ("SAD = sum |d|", "MD = median d", "MAD = median |d|"), strict=True):
        ax.plot(total, [row[key] for row in history], lw=1)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if key != "md" and min(row[key] for row in history) > 0:
            ax.set_yscale("log")
    starts = [row["total_iteration"] for row in history if row["iteration"] == 0]
    blurs = [row["blur"] for row in history if row["iteration"] == 0]
    for ax in axes:
        for start in starts[1:]:
            ax.axvline(start, color="0.5", lw=0.8, ls="--")
    factors = [row["downsample"] for row in history if row["iteration"] == 0]
    ends = [*starts[1:], total[-1]]
    for start, end, blur, factor in zip(starts, ends, blurs, factors, strict=True):
        axes[0].annotate(f"b={blur}", (start, 1), xycoords=("data", "axes fraction"),
                         fontsize=7, va="top", ha="left", color="0.35")
        if factor > 1:  # a coarser mesh: its SAD sums over fewer nodes
            for ax in axes:
                ax.axvspan(start, end, color="0.9", lw=0, zorder=0)
    if max(factors) > 1:
        sizes = ", ".join(f"{f}x{f}" for f in sorted(set(factors) - {1}))
        axes[0].set_title(f"shaded: cycles on a downsampled mesh, a node per {sizes} px "
                          "(SAD sums over fewer nodes)", fontsize=8, color="0.35")
    axes[-1].set_xlabel("iteration (all cycles)")
    _save(fig, path)


def checkerboard(a: np.ndarray, b: np.ndarray, tiles: int = 8) -> np.ndarray:
    """Alternate square tiles of ``a`` and ``b`` (about ``tiles`` per side)."""
    size = max(1, int(np.ceil(max(a.shape) / tiles)))
    rows, cols = np.indices(a.shape)
    pick = ((rows // size) + (cols // size)) % 2 == 0
    return np.where(pick, a, b)


def difference_image(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed difference ``a - b`` mapped to [0, 1] around mid-gray."""
    return np.clip(0.5 + 0.5 * (np.asarray(a) - np.asarray(b)), 0.0, 1.0)


def mesh_frames(reference: np.ndarray, snapshots: Sequence[tuple[int, np.ndarray]],
                scale: int = 4) -> list[np.ndarray]:
    """RGB frames (uint8) of the mesh over the reference, one per snapshot."""
    frames = []
    for iteration, positions in snapshots:
        fig, ax = plt.subplots(figsize=(3, 3), dpi=80 * scale // 4)
        ax.imshow(reference, cmap="gray", vmin=0, vmax=1)
        draw_mesh(ax, positions, grid_lines_every(reference.shape, 24))
        ax.set_xlim(-0.5, reference.shape[1] - 0.5)
        ax.set_ylim(reference.shape[0] - 0.5, -0.5)
        ax.set_title(f"iteration {iteration}", fontsize=8)
        ax.axis("off")
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        plt.close(fig)
    return frames


def write_snapshots(folder: Path, reference: np.ndarray,
                    snapshots: Sequence[tuple[int, np.ndarray]]) -> None:
    """``snapshots.png`` (a strip of frames) and ``snapshots.gif`` (animated)."""
    from PIL import Image

    frames = mesh_frames(reference, snapshots)
    if not frames:
        return
    per_row = 8
    h, w = frames[0].shape[:2]
    rows = int(np.ceil(len(frames) / per_row))
    strip = np.full((rows * h, min(len(frames), per_row) * w, 3), 255, dtype=np.uint8)
    for i, frame in enumerate(frames):
        r, c = divmod(i, per_row)
        strip[r * h : (r + 1) * h, c * w : (c + 1) * w] = frame
    Image.fromarray(strip).save(folder / "snapshots.png")
    images = [Image.fromarray(f) for f in frames]
    images[0].save(folder / "snapshots.gif", save_all=True, append_images=images[1:],
                   duration=150, loop=0)
