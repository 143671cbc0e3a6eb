"""Pictures of the dense displacement field: colour wheel, arrows, the map's Jacobian."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.colors import Normalize, hsv_to_rgb

from .images import display_image, image_axes, image_extent, new_figure, save_figure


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
    image_axes(ax_c, shape)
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
    image_axes(ax_q, shape)
    ax_q.set_title(f"displacement u (arrows x{factor:.3g}; longest {longest:.3g} px)",
                   fontsize=9)
    fig.suptitle("displacement field in the reference frame: reference(x) = matching(x + u(x))",
                 fontsize=9)
    save_figure(fig, path)


def map_jacobian(field: np.ndarray, band: int = 256) -> np.ndarray:
    """Determinant of the Jacobian of the map ``x -> x + u(x)``, float32 ``(H, W)``.

    ``det(I + grad u) = (1 + du_x/dx)(1 + du_y/dy) - du_x/dy du_y/dx`` with
    central differences (one-sided at the border, :func:`numpy.gradient`),
    the formula of :func:`jacreg.core.metrics.map_jacobian_min`. Below 1 the map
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
    image_axes(ax, shape)
    fig.colorbar(art, ax=ax, fraction=0.046, pad=0.03,
                 label="det(I + grad u): < 1 compresses, > 1 expands")
    ax.set_title(f"Jacobian determinant of the map x -> x + u(x), min {low:.3g}\n"
                 f"black: folds (det <= 0), {fold_count} px ({fold_count / det.size:.2%})",
                 fontsize=9)
    save_figure(fig, path)
