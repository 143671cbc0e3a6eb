"""The README's multi-modal table, computed from the bench's per-run rows.

Reads ``benchmarks/quality.csv`` (written by ``make bench``) and
``samples/manifest.json`` and prints one Markdown table: the mean EPE ratio of
each method per kind of pair (the contrast of the matching image) and size,
then the means over the multi-modal and the mono-modal pairs of record; with
``--times`` also each method's mean wall time per multi-modal pair by size. Nothing
is measured here; run ``make bench`` first, then::

    python docs/multimodal_summary.py [--times]
"""

from __future__ import annotations

import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: Bench variant -> column heading.
COLUMNS = {
    "default": "defaults",
    "default, no intensity term (ssd pinned)": "defaults, intensity term off",
    "default, ngf-relative alone": "`ngf-relative` alone",
    "default, gradient structure alone (GRADIENT_STRUCTURE_ALONE)": "gradient structure alone",
    "default, similarity mi": "`similarity: mi`",
    "default, similarity ncc": "`similarity: ncc`",
    "simpleitk-demons": "SimpleITK demons",
    "simpleitk-bspline": "SimpleITK B-spline (MI)",
    "opencv-dis": "OpenCV DIS",
}

#: Sample pair -> the kind of pair it is, in the table's order.
KINDS = {
    "phantom_rot10": "same contrast", "elastic": "same contrast",
    "phantom_rot10_inverted": "inverted", "elastic_inverted": "inverted",
    "phantom_rot10_nonmonotone": "non-monotone", "elastic_nonmonotone": "non-monotone",
    "phantom_rot10_t2bias": "T2-like + bias field", "elastic_t2bias": "T2-like + bias field",
    "photo_channels": "red vs blue channel",
    "histology_stains": "two stains",
}


def load_rows(path: Path) -> list[dict[str, str]]:
    """The bench's per-run rows (``quality.csv``), without the runs that failed."""
    with path.open(encoding="utf-8", newline="") as handle:
        return [row for row in csv.DictReader(handle) if not row["error"]]


def modality_of(manifest: Path) -> dict[tuple[int, str], str]:
    """``(size, pair) -> 'mono' | 'multi'`` from the samples' manifest."""
    entries = json.loads(manifest.read_text(encoding="utf-8"))
    return {(e["size"], e["pair"]): e.get("modality", "mono") for e in entries}


def table(rows: list[dict[str, str]], modality: dict[tuple[int, str], str],
          record_pairs: tuple[str, ...]) -> list[str]:
    """Markdown lines: mean EPE ratio per (kind, size) and method, then the summaries."""
    ratios: dict[tuple[str, str], list[float]] = defaultdict(list)
    for row in rows:
        if row["variant"] not in COLUMNS:
            continue
        key = (int(row["size"]), row["pair"])
        value = float(row["epe_ratio"])
        kind = KINDS.get(row["pair"])
        if kind is not None:
            ratios[(f"{kind}|{key[0]}", row["variant"])].append(value)
        if modality.get(key) == "multi":
            ratios[("multi", row["variant"])].append(value)
        elif row["pair"] in record_pairs:
            ratios[("record", row["variant"])].append(value)
    lines = ["| matching image | px | " + " | ".join(COLUMNS.values()) + " |",
             "| --- | ---: |" + " ---: |" * len(COLUMNS)]
    sizes = sorted({int(row["size"]) for row in rows})
    for kind in dict.fromkeys(KINDS.values()):
        for size in sizes:
            cells = [ratios.get((f"{kind}|{size}", v)) for v in COLUMNS]
            if any(cells):
                lines.append(f"| {kind} | {size} | " + " | ".join(_cell(c) for c in cells) + " |")
    for key, label in (("multi", "**all multi-modal pairs** (worst)"),
                       ("record", "**mono-modal pairs of record** (worst)")):
        cells = [ratios.get((key, v)) for v in COLUMNS]
        lines.append(f"| {label} | | " + " | ".join(_cell(c, worst=True) for c in cells) + " |")
    return lines


def time_table(rows: list[dict[str, str]], modality: dict[tuple[int, str], str]) -> list[str]:
    """Markdown lines: mean wall time (s) per run of each method on the multi-modal pairs, by size.

    The bench runs two at a time on 2 cores with one OpenCV / SimpleITK thread each, so the
    seconds compare methods within one run of the bench, not across machines.
    """
    times: dict[tuple[int, str], list[float]] = defaultdict(list)
    for row in rows:
        key = (int(row["size"]), row["pair"])
        if row["variant"] in COLUMNS and modality.get(key) == "multi":
            times[(key[0], row["variant"])].append(float(row["wall_time_s"]))
    sizes = sorted({size for size, _ in times})
    lines = ["| px | " + " | ".join(COLUMNS.values()) + " |",
             "| ---: |" + " ---: |" * len(COLUMNS)]
    for size in sizes:
        cells = [times.get((size, v)) for v in COLUMNS]
        lines.append(f"| {size} | " + " | ".join(
            "–" if not c else f"{np.mean(c):.2f} s" for c in cells) + " |")
    return lines


def _cell(values: list[float] | None, worst: bool = False) -> str:
    if not values:
        return "–"
    mean = f"{np.mean(values):.3f}"
    return f"{mean} ({np.max(values):.2f})" if worst else mean


def main() -> int:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench import RECORD_PAIRS  # the bench's own list of the mono-modal pairs of record

    rows = load_rows(ROOT / "benchmarks" / "quality.csv")
    modality = modality_of(ROOT / "samples" / "manifest.json")
    lines = table(rows, modality, tuple(RECORD_PAIRS))
    if "--times" in sys.argv[1:]:
        lines += ["", *time_table(rows, modality)]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
