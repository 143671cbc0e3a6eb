"""The output folder of a run: ``config.yaml``, ``sad.csv``, ``nodes.npz``, ``metrics.json``, PNGs.

:func:`write_result` writes them in the order that keeps a partial folder from
looking complete; the pictures come from :mod:`.images`, :mod:`.mesh`,
:mod:`.curves`, :mod:`.field` and :mod:`.csp`.
"""

from __future__ import annotations

import csv
import logging
import os
import warnings
import zipfile
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..config import dump_yaml
from ..core.nullset import crossing_points, label_regions, sign_classes
from ..errors import JacregWarning
from ..io import write_json, write_png
from ..result import HISTORY_COLUMNS, Registration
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


def write_history(path: Path, history: list[dict]) -> None:
    """``sad.csv``: one row per iteration of every cycle."""
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=HISTORY_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(history)


def write_nodes(path: Path, result: Registration) -> None:
    """``nodes.npz``: positions, the dense field, and the decomposition per cycle end."""
    labels = [label_regions(classes)[0] for classes in result.cycle_classes]
    crossings = result.cycle_crossings
    owners = [np.full(len(points), index, dtype=np.int32) for index, points in enumerate(crossings)]
    _savez_fast(
        path,
        original=result.original.astype(np.float32),
        final=result.final.astype(np.float32),
        field=result.field.astype(np.float32),
        covered=result.rendering.covered,
        cycle_positions=np.stack(result.cycle_positions).astype(np.float32),
        cycle_blur=np.array([c.blur for c in result.cycles], dtype=np.int32),
        region_labels=np.stack(labels) if labels else np.zeros((0,) + result.original.shape[:2]),
        crossings=np.concatenate(crossings).astype(np.float32) if crossings else np.zeros((0, 2)),
        crossings_cycle=np.concatenate(owners) if owners else np.zeros(0, np.int32),
    )


def _savez_fast(path: Path, **arrays: np.ndarray) -> None:
    """:func:`numpy.savez_compressed`, but deflating only the arrays that compress.

    The same ``.npz`` for :func:`numpy.load` (a zip may mix stored and
    deflated members). Labels, masks and cycle numbers shrink tenfold at zlib
    level 1; the float positions of a deformed mesh and the crossings barely
    shrink (to about 0.87) and cost half a second of zlib at 256 px, so they
    are stored as they are. :func:`_compresses` decides on a sample.
    """
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as npz:
        for name, array in arrays.items():
            array = np.asanyarray(array)
            # a member named by a string takes the archive's compression when opened
            npz.compression = zipfile.ZIP_DEFLATED if _compresses(array) else zipfile.ZIP_STORED
            with npz.open(f"{name}.npy", "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, array, allow_pickle=False)


#: A member is deflated when a sample of it shrinks below this fraction of its size.
DEFLATE_BELOW = 0.75
#: Bytes of each of three places (start, middle, end) of an array that make the sample.
DEFLATE_SAMPLE = 1 << 15


def _compresses(array: np.ndarray) -> bool:
    """Whether zlib (level 1) shrinks ``array`` below :data:`DEFLATE_BELOW` of its size.

    Judged on three slices of its bytes (start, middle, end), so the test costs
    microseconds whatever the array's size; a small array is always deflated.
    """
    data = np.ascontiguousarray(array).reshape(-1).view(np.uint8)
    if data.size <= 3 * DEFLATE_SAMPLE:
        return True
    middle = data.size // 2
    sample = np.concatenate([data[:DEFLATE_SAMPLE], data[middle:middle + DEFLATE_SAMPLE],
                             data[-DEFLATE_SAMPLE:]]).tobytes()
    return len(zlib.compress(sample, 1)) < DEFLATE_BELOW * len(sample)


#: The pictures of ``output.pictures: basic`` (besides the data PNGs).
BASIC_PICTURES = ("difference_before.png", "difference.png", "grid.png", "sad.png")
#: Raw-size PNGs that are data: ``warped.png`` always, the preprocessed pair unless ``none``.
DATA_PNGS = ("warped.png", "reference.png", "matching.png")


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
    """``csp.png`` of the preprocessed pair, averaged down to at most 256 px per side.

    The scatterplot splats two triangles per pixel cell; at full size a 2048 px
    pair needs gigabytes (and minutes) for a picture of 256 x 256 bins.
    """
    from .csp import plot_csp

    scale = min(1.0, 256 / max(result.reference_pre.shape))
    plot_csp(path, display_image(result.reference_pre, scale),
             display_image(result.matching_pre, scale))


def write_pictures(folder: Path, result: Registration,
                   log: logging.Logger | None = None) -> list[str]:
    """The PNGs of a run (see the README's output list); returns the names skipped.

    ``output.pictures`` picks them: ``all``; ``basic`` (:data:`BASIC_PICTURES`
    and the data PNGs); ``none`` (``warped.png`` only, which is data). Every
    optional picture is drawn in its own guard: one that fails (a
    ``MemoryError``, any error of matplotlib or OpenCV) is logged, reported as
    a warning and skipped, its partial file removed; the run stays complete.
    """
    choice = result.config.output.pictures
    write_png(folder / "warped.png", result.warped)
    if choice == "none":
        return []
    write_png(folder / "reference.png", result.reference_pre)
    write_png(folder / "matching.png", result.matching_pre)
    skipped: list[str] = []
    for names, draw in picture_jobs(result):
        if choice == "basic" and names[0] not in BASIC_PICTURES:
            continue
        try:
            draw(folder)
        except Exception as exc:  # noqa: BLE001 - a picture never costs the numbers
            for name in names:  # a half-written picture of ours must not look complete
                (folder / name).unlink(missing_ok=True)
            _skip(log, names, exc)
            skipped.extend(names)
    return skipped


def _skip(log: logging.Logger | None, names: Sequence[str], exc: BaseException) -> None:
    message = f"picture {', '.join(names)} skipped: {type(exc).__name__}: {exc}"
    if log is not None:
        log.warning("%s", message)
    warnings.warn(message, JacregWarning, stacklevel=3)


def write_result(folder: Path, result: Registration, log: logging.Logger) -> None:
    """Write every output file of a run into ``folder`` (which exists).

    Order matters. ``metrics.json`` is how a sweep recognises a finished run,
    so it is written after the numbers (``config.yaml``, ``sad.csv``,
    ``nodes.npz``) and before the pictures: a picture stage that fails or runs
    out of memory cannot cost the registration. The first ``metrics.json`` has
    ``pictures_skipped: null`` (the pictures are not drawn yet); after the
    pictures it is replaced atomically by the final one with the list of the
    pictures skipped (empty when none). What keeps partial results from ever
    looking complete is the staging folder (:func:`jacreg.io.staged_folder`):
    ``folder`` is a hidden ``.NAME.partial-*`` sibling until every file is
    written, so a run killed mid-way never leaves a ``metrics.json`` under the
    output's own name.
    """
    (folder / "config.yaml").write_text(dump_yaml(result.config), encoding="utf-8")
    write_history(folder / "sad.csv", result.history)
    write_nodes(folder / "nodes.npz", result)
    write_json(folder / "metrics.json", {**result.metrics, "pictures_skipped": None})
    skipped = write_pictures(folder, result, log)
    result.metrics["pictures_skipped"] = skipped
    staged = folder / ".metrics.json.tmp"
    write_json(staged, result.metrics)
    os.replace(staged, folder / "metrics.json")
    log.info("wrote %s", ", ".join(sorted(p.name for p in folder.iterdir())))
