"""Regenerate the thesis tables A.1-A.9 of ``docs/thesis-tables.md``.

Run from the repository root (one sweep at a time, one run at a time: the
thesis preset's sweeps are CPU-bound)::

    python docs/make_thesis_tables.py            # the thesis preset as it is
    python docs/make_thesis_tables.py --before   # the preset before issue 16, for comparison

For each ``configs/thesis/table-A*.yaml`` this runs ``jacreg sweep -j 1`` into
``out/thesis-tables/<variant>/table-A*``, copies the montage of the current
preset into ``docs/img/table-A*.png`` and prints, per table, every cell's EPE
ratio, NCC and the mean node motion of the border ring and of the inner
nodes, as Markdown rows. ``--before`` layers the four readings the thesis
preset had before issue 16 over each table (absolute conductance with dt 0.2,
central differences, the information weight on the [0, 1] scale, nodes kept
near the image) and copies no pictures.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs" / "thesis"
IMAGES = ROOT / "docs" / "img"
OUT = ROOT / "out" / "thesis-tables"

#: The thesis preset's readings before issue 16 (layered over a table's config).
BEFORE = {
    "preprocess": {"perona_malik": {"conductance_scale": "absolute", "dt": 0.2}},
    "optimize": {"gradient": "central", "keep_inside": True,
                 "regularization": {"information_unit": "unit"}},
}


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for key, value in top.items():
        out[key] = _merge(out.get(key, {}), value) if isinstance(value, dict) else value
    return out


def table_config(path: Path, before: bool, folder: Path) -> Path:
    """The sweep config to run: the table's own, or a copy with :data:`BEFORE` layered on."""
    if not before:
        return path
    raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    for key in ("reference", "matching", "ground_truth"):
        raw[key] = str((path.parent / raw[key]).resolve())
    folder.mkdir(parents=True, exist_ok=True)
    copy = folder / path.name
    copy.write_text(yaml.safe_dump(_merge(raw, BEFORE), sort_keys=False), encoding="utf-8")
    return copy


def ring_and_inner(run: Path) -> tuple[float, float]:
    """Mean motion (px) of the outermost ring of nodes and of the inner nodes of a run."""
    nodes = np.load(run / "nodes.npz")
    moved = np.hypot(*np.moveaxis(nodes["final"] - nodes["original"], -1, 0))
    ring = np.ones(moved.shape, bool)
    ring[1:-1, 1:-1] = False
    return float(moved[ring].mean()), float(moved[~ring].mean())


def cell_rows(folder: Path) -> list[str]:
    """Markdown rows: mode, multi-scale, iterations, EPE ratio, NCC, ring and inner motion."""
    rows = []
    with open(folder / "summary.csv", encoding="utf-8") as handle:
        for row in csv.DictReader(handle):
            run = folder / row["run_id"]
            ring, inner = ring_and_inner(run) if (run / "nodes.npz").is_file() else (np.nan,) * 2
            rows.append(
                f"| {row['mode']} | {row['multiscale.enabled']} | "
                f"{row['preprocess.perona_malik.iterations']} | {float(row['epe_ratio']):.2f} | "
                f"{float(row['ncc_after']):.2f} ({float(row['ncc_before']):.2f}) | "
                f"{ring:.2f} / {inner:.2f} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", action="store_true", help="the preset before issue 16")
    parser.add_argument("tables", nargs="*", help="table names, e.g. A1 A3 (default: all)")
    args = parser.parse_args()
    variant = "before" if args.before else "after"
    names = args.tables or [p.stem.removeprefix("table-") for p in sorted(CONFIGS.glob("*.yaml"))]
    jacreg = Path(sys.executable).with_name("jacreg")
    for name in names:
        source = CONFIGS / f"table-{name}.yaml"
        folder = OUT / variant / f"table-{name}"
        config = table_config(source, args.before, OUT / variant / "configs")
        # -j 1: the machine's cores are shared; --force replaces only a sweep folder
        # this script (jacreg) wrote before
        subprocess.run([str(jacreg), "sweep", str(config), "-o", str(folder), "-j", "1", "-q",
                        "--force"], check=True)
        if not args.before:
            shutil.copyfile(folder / "montage.png", IMAGES / f"table-{name}.png")
        print(f"\n### {name} ({variant})\n")
        print("| mode | multi-scale | PM iterations | EPE ratio | NCC (before) | "
              "ring / inner px |")
        print("| --- | --- | --- | --- | --- | --- |")
        print("\n".join(cell_rows(folder)), flush=True)


if __name__ == "__main__":
    main()
