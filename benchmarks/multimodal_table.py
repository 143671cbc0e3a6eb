"""Issue 14's table: mean EPE ratio and wall time per sample kind and size, per variant.

Every ground-truth pair of the sizes (mono- and multi-modal) goes through
:func:`bench.quality_run` in a pool of single-threaded workers, like ``compare.py``;
the table has one row per kind (same intensities = ``phantom_rot10`` and ``elastic``,
the real-image pairs ``mri_elastic`` and ``histology_elastic``, then each remap, the
colour-channel pair and the two-stain pair) and size, and summary rows per modality and
source (manifest ``source``: synthetic or real images).

    python benchmarks/multimodal_table.py                  # the variants of DEFAULT_VARIANTS
    python benchmarks/multimodal_table.py '{"default": {}, "mi": {"optimize.similarity": "mi"}}'
"""
import argparse
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench  # noqa: E402  (the bench's harness, beside this script)

#: The columns without a variants argument: each similarity term of the intensity term,
#: the intensity term off (the gradient-structure objective alone), and two baselines.
DEFAULT_VARIANTS = {
    "default (ssd)": {},
    "similarity ncc": {"optimize.similarity": "ncc"},
    "similarity mi": {"optimize.similarity": "mi"},
    "intensity term off": {"optimize.intensity_weight": 0.0},
    "simpleitk-demons": {"method": "simpleitk-demons"},
    "simpleitk-bspline": {"method": "simpleitk-bspline"},
}

#: Mono-modal real-image pairs of issue 14 (beside the photograph's translation).
REAL_MONO = ("mri_elastic", "histology_elastic")

KINDS = ["same (rot10, elastic)", "real (mri, histology)", "inverted", "nonmonotone", "t2bias",
         "channels", "stains"]


def timed_run(name, overrides, entry):
    started = time.perf_counter()
    row = bench.quality_run(name, overrides, entry, None)
    row["wall"] = time.perf_counter() - started
    row["modality"] = entry.get("modality", "mono")
    row["source"] = entry.get("source", "synthetic")
    return row


def kind(row):
    pair = row["pair"]
    if row["modality"] == "mono":
        if pair in REAL_MONO:
            return "real (mri, histology)"
        return "same (rot10, elastic)" if pair in ("phantom_rot10", "elastic") else None
    named = {"photo_channels": "channels", "histology_stains": "stains"}
    return named.get(pair, pair.rsplit("_", 1)[1])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("variants", nargs="?", default=json.dumps(DEFAULT_VARIANTS),
                        help="JSON mapping of column name -> overrides (default: "
                             "DEFAULT_VARIANTS)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64, 128])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default=None)
    parser.add_argument("--multi-only", action="store_true")
    args = parser.parse_args()
    variants = json.loads(args.variants)
    entries = bench.manifest(args.sizes)
    if args.multi_only:
        entries = [e for e in entries if e.get("modality") == "multi"
                   or e["pair"] in ("phantom_rot10", "elastic", *REAL_MONO)]
    tasks = [(n, o, e) for n, o in variants.items() for e in entries]
    tasks.sort(key=lambda t: -t[2]["size"])
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(args.jobs, mp_context=ctx, initializer=bench._single_thread) as pool:
        rows = list(pool.map(timed_run, *zip(*tasks, strict=True)))
    if args.out:
        Path(args.out).write_text(json.dumps(rows, default=str))
    errors = [r for r in rows if r.get("error")]
    for r in errors[:5]:
        print("ERROR", r["variant"], r["size"], r["pair"], r["error"])
    kinds = KINDS
    names = list(variants)
    print("| kind | size | " + " | ".join(names) + " |")
    print("| --- | --- |" + " --- |" * len(names))
    for k in kinds:
        for size in args.sizes:
            cells = []
            for n in names:
                sel = [r for r in rows if r["variant"] == n and r["size"] == size
                       and kind(r) == k and not r.get("error")]
                if not sel:
                    cells.append("-")
                    continue
                ratio = np.mean([r["epe_ratio"] for r in sel])
                cells.append(f"{ratio:.3f} ({np.mean([r['wall'] for r in sel]):.1f} s)")
            print(f"| {k} | {size} | " + " | ".join(cells) + " |")
    for label, pred in (("mono (the 7 pairs of record)", lambda r: r["modality"] == "mono"
                         and r["pair"] in bench.RECORD_PAIRS),
                        ("mono (synthetic)", lambda r: r["modality"] == "mono"
                         and r["source"] == "synthetic"),
                        ("mono (real images)", lambda r: r["modality"] == "mono"
                         and r["source"] == "real"),
                        ("mono (all)", lambda r: r["modality"] == "mono"),
                        ("multi (synthetic)", lambda r: r["modality"] == "multi"
                         and r["source"] == "synthetic"),
                        ("multi (real images)", lambda r: r["modality"] == "multi"
                         and r["source"] == "real"),
                        ("multi (all)", lambda r: r["modality"] == "multi")):
        cells = []
        for n in names:
            sel = [r["epe_ratio"] for r in rows if r["variant"] == n and pred(r)
                   and not r.get("error")]
            worst = max(sel) if sel else float("nan")
            cells.append(f"{np.mean(sel):.3f} (worst {worst:.2f})" if sel else "-")
        print(f"| {label} | all | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
