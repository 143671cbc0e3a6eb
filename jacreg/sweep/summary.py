"""The sweep's output folder: ``sweep.yaml``, ``summary.csv``, ``errors/`` and the montages."""

from __future__ import annotations

import csv
import io
import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..core.metrics import ncc
from ..errors import JacregError, OutputExistsError
from ..io import read_image
from ..outputs import (
    refuse_protected,
    refuse_rerun,
    remove_stale_lock,
    remove_stale_staging,
    stamp_kind,
    write_stamp,
    write_text_atomic,
)
from ..report.montage import Axis, Cell, plot_montage
from .spec import GridPoint, Sweep, label, short_names

#: Metrics of ``metrics.json`` copied into every row of ``summary.csv``.
SUMMARY_METRICS = (
    "sad_initial", "sad_final", "ncc_before", "ncc_after", "mse_before", "mse_after",
    "fold_fraction", "iterations", "wall_time_s", "diverged",
)
#: Ground-truth metrics, as columns when any run has them.
EPE_METRICS = ("epe_mean", "epe_identity", "epe_ratio")
#: Header names of the montage for common keys (others show their short name).
DISPLAY_NAMES = {
    "mode": "mode",
    "multiscale.enabled": "multi-scale",
    "preprocess.perona_malik.iterations": "Perona–Malik iterations",
    "preprocess.perona_malik.apply_to": "Perona–Malik on",
    "preprocess.blur.count": "blur count",
    "preprocess.blur.apply_to": "blur on",
}


# ---------------------------------------------------------------------------
# the output folder


def prepare_folder(folder: Path, sweep: Sweep, force: bool, *,
                   inputs: Sequence[str | Path] = ()) -> None:
    """Create or check the sweep's output folder; write ``sweep.yaml`` and the stamp.

    Raises
    ------
    OutputFolderError
        For a folder never used (the current or home folder, one holding ``inputs``, ...).
    OutputExistsError
        If ``folder`` is not a folder, or a non-empty folder of no or another sweep and not
        ``force``, or (with ``force``) a folder jacreg may not rerun a sweep into.
    """
    refuse_protected(folder, inputs)
    if folder.exists() and not folder.is_dir():
        raise OutputExistsError(f"output path exists and is not a folder: {folder}; "
                                "choose another path (jacreg never removes it)")
    if folder.is_dir() and any(folder.iterdir()):
        refuse_rerun(folder, "sweep", sweep.raw, force, units="every grid point",
                     ignore=("table",))
    folder.mkdir(parents=True, exist_ok=True)
    if stamp_kind(folder) != "sweep":
        write_stamp(folder, "sweep")
    write_text_atomic(folder / "sweep.yaml",
                  yaml.safe_dump(sweep.raw, sort_keys=False, allow_unicode=True))


def _remove_partials(folder: Path, points: Sequence[GridPoint]) -> None:
    """Remove half-written run folders and lock files left by stopped (dead) workers."""
    for point in points:
        remove_stale_staging(folder / point.run_id)
        remove_stale_lock(folder / point.run_id)


def _record_error(folder: Path, run_id: str, outcome: dict[str, Any]) -> None:
    path = folder / "errors" / f"{run_id}.txt"
    if outcome["status"] != "failed":
        path.unlink(missing_ok=True)
        return
    path.parent.mkdir(exist_ok=True)
    path.write_text(outcome["error"] + "\n\n" + outcome.get("traceback", ""), encoding="utf-8")


def summary_rows(sweep: Sweep, points: Sequence[GridPoint],
                 outcomes: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One ``summary.csv`` row per grid point, in grid order."""
    rows = []
    for point in points:
        outcome = outcomes[point.run_id]
        metrics = outcome.get("metrics") or {}
        row: dict[str, Any] = {"run_id": point.run_id, "status": outcome["status"]}
        row.update({key: label(value) for key, value in point.values.items()})
        row.update({name: metrics.get(name) for name in SUMMARY_METRICS + EPE_METRICS})
        row["error"] = " ".join(str(outcome.get("error", "")).split())
        rows.append(row)
    return rows


def write_summary(folder: Path, sweep: Sweep, rows: Sequence[dict[str, Any]]) -> None:
    """Write ``summary.csv`` atomically (EPE columns only when some run has them)."""
    has_epe = any(row.get(name) is not None for row in rows for name in EPE_METRICS)
    columns = ["run_id", "status", *sweep.keys, *SUMMARY_METRICS,
               *(EPE_METRICS if has_epe else ()), "error"]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in rows)
    write_text_atomic(folder / "summary.csv", text.getvalue())


# ---------------------------------------------------------------------------
# montages


def _axis(sweep: Sweep, keys: Sequence[str]) -> Axis:
    names = dict(zip(sweep.keys, short_names(sweep.keys), strict=True))
    lists = [sweep.values[sweep.keys.index(k)] for k in keys]
    entries = tuple(tuple(label(v) for v in combo) for combo in itertools.product(*lists))
    return Axis(tuple(DISPLAY_NAMES.get(k, names[k]) for k in keys), entries)


def _position(sweep: Sweep, point: GridPoint, keys: Sequence[str]) -> int:
    if not keys:
        return 0
    shape = [len(sweep.values[sweep.keys.index(k)]) for k in keys]
    index = [point.indices[sweep.keys.index(k)] for k in keys]
    return int(np.ravel_multi_index(index, shape))


def _caption(row: dict[str, Any]) -> str:
    if row["status"] != "finished" or row.get("ncc_after") is None:
        return ""
    text = f"NCC {row['ncc_after']:.3f}"
    if row.get("epe_ratio") is not None:
        text += f"  EPE ×{row['epe_ratio']:.2f}"
    return text


def _side_images(configs: Sequence[dict[str, Any]]) -> list[tuple[str, np.ndarray, str]]:
    """The first resolvable pair of input images, the matching captioned with its NCC."""
    for config in configs:
        try:
            reference, matching = (read_image(config[name], name, notify=False)
                                   for name in ("reference", "matching"))
        except (JacregError, KeyError, TypeError):
            continue
        if reference.shape == matching.shape:
            return [("reference", reference, ""),
                    ("matching", matching, f"NCC {ncc(reference, matching):.3f} unregistered")]
    return []


def write_montages(folder: Path, sweep: Sweep, points: Sequence[GridPoint],
                   rows: Sequence[dict[str, Any]], configs: Sequence[dict[str, Any]]) -> None:
    """``montage.png`` (warped images) and ``montage_grid.png`` (meshes) of the sweep."""
    cells = {}
    for point, row in zip(points, rows, strict=True):
        where = (_position(sweep, point, sweep.rows), _position(sweep, point, sweep.columns))
        cells[where] = Cell(row["status"], folder / point.run_id, _caption(row))
    row_axis, column_axis = _axis(sweep, sweep.rows), _axis(sweep, sweep.columns)
    side = _side_images(configs)
    background = side[0][1] if side else None
    for name, kind, what in (("montage.png", "warped", "warped matching images"),
                             ("montage_grid.png", "grid", "final meshes over the reference")):
        plot_montage(folder / name, row_axis, column_axis, cells, side=side, kind=kind,
                     background=background, title=f"{sweep.path.name}: {what}")
