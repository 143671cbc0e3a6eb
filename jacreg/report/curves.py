"""``sad.png``: the logged figures of every iteration, cycle by cycle."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.ticker import NullFormatter, ScalarFormatter

from .images import new_figure, save_figure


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
    height = 1.9 * len(curves) + 0.8
    fig = new_figure((7.5, height))
    axes = fig.subplots(len(curves), 1, sharex=True, squeeze=False)[:, 0]
    # fixed margins instead of constrained layout (which cost most of this picture's
    # time); the tight bounding box of save_figure trims or extends them to the labels
    fig.subplots_adjust(left=0.13, right=0.98, bottom=0.45 / height, hspace=0.2)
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
    # the title's lines above the top axes (the margin above holds one line)
    fig.subplots_adjust(top=1 - (0.3 + 0.18 * (title.count("\n") + 1)) / height)
    fig.suptitle(title, fontsize=9)
    axes[-1].set_xlabel("iteration (all cycles)")
    save_figure(fig, path)
