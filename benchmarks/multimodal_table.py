"""Issue 14's table: mean EPE ratio and wall time per sample kind and size, per variant.

Every ground-truth pair of the sizes (mono- and multi-modal) goes through
:func:`bench.quality_run` in a pool of single-threaded workers, like ``compare.py``;
the table has one row per kind (same intensities = ``phantom_rot10`` and ``elastic``,
then each remap and the colour-channel pair) and size, and summary rows.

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


def timed_run(name, overrides, entry):
    started = time.perf_counter()
    row = bench.quality_run(name, overrides, entry, None)
    row["wall"] = time.perf_counter() - started
    row["modality"] = entry.get("modality", "mono")
    return row


def kind(row):
    pair = row["pair"]
    if row["modality"] == "mono":
        return "same (rot10, elastic)" if pair in ("phantom_rot10", "elastic") else None
    return "channels" if pair == "photo_channels" else pair.rsplit("_", 1)[1]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("variants")
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64, 128])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default=None)
    parser.add_argument("--multi-only", action="store_true")
    args = parser.parse_args()
    variants = json.loads(args.variants)
    entries = bench.manifest(args.sizes)
    if args.multi_only:
        entries = [e for e in entries if e.get("modality") == "multi"
                   or e["pair"] in ("phantom_rot10", "elastic")]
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
    kinds = ["same (rot10, elastic)", "inverted", "nonmonotone", "t2bias", "channels"]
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
    for label, pred in (("mono (all 7 pairs)", lambda r: r["modality"] == "mono"),
                        ("mono (18 old: no photo)", lambda r: r["modality"] == "mono"
                         and r["pair"] != "photo_translation"),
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
