"""The batch's output folder: checks, ``batch.yaml``, ``summary.csv``."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from ..errors import OutputExistsError
from ..outputs import (
    refuse_protected,
    refuse_rerun,
    remove_stale_lock,
    remove_stale_staging,
    stamp_kind,
    write_stamp,
    write_text_atomic,
)
from ..sweep.summary import EPE_METRICS, SUMMARY_METRICS
from .spec import Batch, _write_pages

#: Columns of ``summary.csv`` besides the metrics.
FIELD_COLUMNS = ("field_mean_x", "field_mean_y")



def prepare_folder(folder: Path, batch: Batch, force: bool, inputs: Sequence[str | Path]) -> None:
    """Create or check the batch folder; write the stamp, ``batch.yaml`` and stack pages."""
    refuse_protected(folder, inputs)
    if folder.exists() and not folder.is_dir():
        raise OutputExistsError(f"output path exists and is not a folder: {folder}; "
                                "choose another path (jacreg never removes it)")
    if folder.is_dir() and any(folder.iterdir()):
        refuse_rerun(folder, "batch", batch.raw, force, units="every frame")
    folder.mkdir(parents=True, exist_ok=True)
    if stamp_kind(folder) == "batch":
        # what a finished batch writes last must not outlive a rerun that stops early
        # (removed only from a folder stamped as a batch: then jacreg wrote them)
        for name in ("registered.tif", "fields.npy"):
            (folder / name).unlink(missing_ok=True)
    else:
        write_stamp(folder, "batch")
    write_text_atomic(folder / "batch.yaml",
                  yaml.safe_dump(batch.raw, sort_keys=False, allow_unicode=True))
    _write_pages(batch, folder)


def _remove_partials(folder: Path, ids: Sequence[str]) -> None:
    for run_id in ids:
        remove_stale_staging(folder / run_id)
        remove_stale_lock(folder / run_id)


def summary_rows(batch: Batch, ids: Sequence[str], outcomes: dict[str, dict[str, Any]],
                 means: dict[str, tuple[float, float]] | None = None) -> list[dict[str, Any]]:
    """One ``summary.csv`` row per frame, in frame order."""
    rows = []
    for index, run_id in enumerate(ids):
        outcome = outcomes[run_id]
        metrics = outcome.get("metrics") or {}
        page = batch.pages[index]
        image = batch.frames[index] + ("" if page is None else f"#{page}")
        row: dict[str, Any] = {"run_id": run_id, "index": index, "image": image,
                               "status": outcome["status"]}
        row.update({name: metrics.get(name) for name in SUMMARY_METRICS + EPE_METRICS})
        mean = (means or {}).get(run_id)
        row.update(zip(FIELD_COLUMNS, mean or (None, None), strict=True))
        row["error"] = " ".join(str(outcome.get("error", "")).split())
        rows.append(row)
    return rows


def write_summary(folder: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Write ``summary.csv`` atomically (EPE columns only when some frame has them)."""
    has_epe = any(row.get(name) is not None for row in rows for name in EPE_METRICS)
    columns = ["run_id", "index", "image", "status", *SUMMARY_METRICS,
               *(EPE_METRICS if has_epe else ()), *FIELD_COLUMNS, "error"]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: ("" if v is None else v) for k, v in row.items()} for row in rows)
    write_text_atomic(folder / "summary.csv", text.getvalue())

