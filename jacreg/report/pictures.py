"""The optional pictures of a run, as jobs that draw one or two PNGs each.

Kept apart from :mod:`.folder` (the numbers and the order of writing) because
this module imports matplotlib: a ``jacreg run`` whose pictures are drawn by a
second process (:mod:`.worker`) never imports it in the first.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..core.nullset import crossing_points, label_regions, sign_classes
from ..result import Registration
from .curves import plot_curves
from .field import plot_field, plot_map_jacobian
from .images import (
    absolute_difference,
    checkerboard,
    display_image,
    plot_difference,
    shared_vmax,
    write_image_picture,
)
from .mesh import plot_grid, plot_regions, plot_sign_classes, snapshot_frames, write_snapshots

#: The pictures of ``output.pictures: basic`` (besides the data PNGs).
BASIC_PICTURES = ("difference_before.png", "difference.png", "grid.png", "sad.png")
#: A picture that failed: its file names and ``"ErrorType: message"``.
Failure = tuple[tuple[str, ...], str]
#: What each picture costs to draw, relative (CPU seconds of each job on the 256 px scaling pair
#: with all pictures, best of two draws under load; ``snapshots.png`` estimated): how
#: :func:`parts_of` shares the pictures between two processes. Unlisted pictures count 0.25.
PICTURE_COST = {
    "csp.png": 1.23, "sad.png": 0.96, "jacobian.png": 0.30, "difference_before.png": 0.28,
    "field.png": 0.24, "map_jacobian.png": 0.24, "difference.png": 0.23, "grid.png": 0.22,
    "regions.png": 0.08, "checkerboard.png": 0.01, "snapshots.png": 1.0,
}


def parts_of(jobs: list[tuple[str, ...]], parts: int) -> list[int]:
    """The part (``0 .. parts - 1``) that draws each job, given by its file names.

    The costliest job first (:data:`PICTURE_COST`), each to the part with the least
    cost so far (ties: the lower part), so that two processes finish at about the
    same time. Deterministic: both processes compute the same shares.
    """
    load = [0.0] * max(1, parts)
    owner = [0] * len(jobs)
    costs = [PICTURE_COST.get(names[0], 0.25) for names in jobs]
    for index in sorted(range(len(jobs)), key=lambda i: (-costs[i], i)):
        part = min(range(len(load)), key=lambda p: (load[p], p))
        owner[index] = part
        load[part] += costs[index]
    return owner


def picture_jobs(result: Registration) -> list[tuple[tuple[str, ...], Callable]]:
    """``(file names, draw(folder))`` of every optional picture of ``result``, in order.

    Each job draws at a bounded size (:mod:`jacreg.report`), so the picture stage
    of a large run needs a few display-sized arrays beside the result.
    """
    ref, warped, covered = result.reference, result.warped, result.rendering.covered
    scale: dict[str, float] = {}
    # the reference mask's outline on the pictures of the reference frame (none: as before)
    outline = {} if result.reference_mask is None else {"outline": result.reference_mask}

    def difference_scale() -> dict[str, float]:
        """One colour scale for both differences (measured on what is drawn), computed once.

        Inside the pictures' guards: if it fails, the two difference pictures are skipped.
        """
        if not scale:
            before = absolute_difference(ref, result.matching)
            after = absolute_difference(ref, warped)
            scale.update(vmax=shared_vmax(display_image(before), display_image(after)),
                         before=_mean(before, covered), after=_mean(after, covered))
        return scale

    jobs: list[tuple[tuple[str, ...], Callable]] = [
        (("difference_before.png",), lambda f: plot_difference(
            f / "difference_before.png", absolute_difference(ref, result.matching),
            difference_scale()["vmax"],
            f"|R - M| before registration, mean {difference_scale()['before']:.4f}",
            **outline)),
        (("difference.png",), lambda f: plot_difference(
            f / "difference.png", absolute_difference(ref, warped), difference_scale()["vmax"],
            f"|R - warped| after registration, mean {difference_scale()['after']:.4f}; "
            "grey: not covered", covered, **outline)),
        (("grid.png",), lambda f: plot_grid(f / "grid.png", result.reference_pre, result.final)),
        (("sad.png",), lambda f: plot_curves(f / "sad.png", result.history)),
        (("checkerboard.png",), lambda f: write_image_picture(
            f / "checkerboard.png", checkerboard(display_image(ref), display_image(warped)),
            **outline)),
        (("field.png",), lambda f: plot_field(f / "field.png", result.field)),
        (("map_jacobian.png",), lambda f: plot_map_jacobian(f / "map_jacobian.png",
                                                            result.field)),
    ]
    if result.decomposition_first is not None:
        jobs += [
            (("jacobian.png",), lambda f: _plot_jacobian(f / "jacobian.png", result)),
            (("regions.png",), lambda f: plot_regions(
                f / "regions.png", *label_regions(result.cycle_classes[-1]))),
            (("csp.png",), lambda f: _plot_csp(f / "csp.png", result)),
        ]
    if result.snapshots:
        cycles = [(c.blur, c.iterations) for c in result.cycles]
        jobs.append((("snapshots.png", "snapshots.gif"), lambda f: write_snapshots(
            f, result.reference_pre, snapshot_frames(result.snapshots, cycles, result.final))))
    return jobs


def _mean(values: np.ndarray, mask: np.ndarray) -> float:
    """Mean of ``values`` where ``mask`` (the figures' covered pixels), NaN if none."""
    return float(values[mask].mean()) if mask.any() else float("nan")


def _plot_jacobian(path: Path, result: Registration) -> None:
    first = result.decomposition_first
    final_classes = sign_classes(result.det_final, result.config.optimize.near_zero)
    plot_sign_classes(path, [
        ("first iteration", first.positions, first.classes, crossing_points(first)),
        ("last iteration", result.final, final_classes, result.cycle_crossings[-1]),
    ])


def _plot_csp(path: Path, result: Registration) -> None:
    """``csp.png`` of the preprocessed pair, averaged down to at most 128 px per side.

    The scatterplot splats two triangles per pixel cell; at full size a 2048 px
    pair needs gigabytes (and minutes) for a picture of 256 x 256 bins. At 128 px
    rather than 256 the picture costs half the CPU time (3.5 -> 1.7 s on the 256 px
    scaling pair, under load) and the feature lines of a textured image (94 000
    segments at 256 px, 23 000 at 128) are told apart instead of covering the panels.
    """
    from .csp import plot_csp

    scale = min(1.0, 128 / max(result.reference_pre.shape))
    plot_csp(path, display_image(result.reference_pre, scale),
             display_image(result.matching_pre, scale))


def draw_pictures(folder: Path, result: Registration, part: int = 0,
                  parts: int = 1) -> list[Failure]:
    """Draw the optional pictures ``output.pictures`` asks for; return the ones that failed.

    ``part`` of ``parts`` (:func:`parts_of`) draws only its share, for one of two workers.

    Every picture is drawn in its own guard: one that fails (a ``MemoryError``,
    any error of matplotlib or OpenCV) has its partial files removed and is
    returned with its reason; the others are still drawn. Nothing is logged or
    warned here (the caller does, in the main process).
    """
    choice = result.config.output.pictures
    if choice == "none":
        return []
    failures: list[Failure] = []
    jobs = [(names, draw) for names, draw in picture_jobs(result)
            if choice != "basic" or names[0] in BASIC_PICTURES]
    owners = parts_of([names for names, _ in jobs], parts)
    for (names, draw), owner in zip(jobs, owners, strict=True):
        if owner != part:
            continue
        try:
            draw(folder)
        except Exception as exc:  # noqa: BLE001 - a picture never costs the numbers
            for name in names:  # a half-written picture of ours must not look complete
                (folder / name).unlink(missing_ok=True)
            failures.append((names, f"{type(exc).__name__}: {exc}"))
    return failures
