"""Compare a few settings on the ground-truth samples, quickly, without writing a report.

The figures behind a default choice (README method notes, docs/benchmarks.md) come
from this script: each variant registers every ground-truth pair of the chosen sizes
with :func:`bench.quality_run`, in a pool of worker processes with one OpenCV thread
each, and one line per variant gives the mean EPE ratio over the pairs up to 128 px
and over the larger ones, and the mean iterations and wall time at the largest size.

    python benchmarks/compare.py '{"default": {}, "full": {"multiscale.downsample": false}}'
    python benchmarks/compare.py '{"lnr": {"mode": "local-non-rigid"}}' --sizes 32 64
"""

from __future__ import annotations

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


def timed_run(name: str, overrides: dict, entry: dict) -> dict:
    """One :func:`bench.quality_run` row, with its wall time in this worker."""
    started = time.perf_counter()
    row = bench.quality_run(name, overrides, entry, None)
    row["wall"] = time.perf_counter() - started
    return row


def summary_line(name: str, rows: list[dict]) -> str:
    """Mean EPE ratios (up to 128 px, above), iterations and wall time at the largest size."""
    failed = [r["error"] for r in rows if r.get("error")]
    if failed:
        return f"{name:28s} failed: {failed[0]}"
    small = [r["epe_ratio"] for r in rows if r["size"] <= 128]
    large = [r for r in rows if r["size"] > 128]
    top = max(r["size"] for r in rows)
    at_top = [r for r in rows if r["size"] == top]
    parts = [f"{name:28s} "]
    if small:
        parts.append(f"<=128 px: {np.mean(small):.3f}")
    if large:
        parts.append(f">128 px: {np.mean([r['epe_ratio'] for r in large]):.3f}")
    parts.append(f"at {top} px: {np.mean([r['iterations'] for r in at_top]):.0f} iterations, "
                 f"{np.mean([r['wall'] for r in at_top]):.2f} s")
    return "  ".join(parts)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variants", help="JSON object: name -> jacreg.register overrides")
    parser.add_argument("--sizes", type=int, nargs="+", default=[32, 64, 128, 256])
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        variants = json.loads(args.variants)
        if not isinstance(variants, dict):
            raise ValueError("not an object")
    except ValueError as exc:
        parser.error(f"variants must be a JSON object of name -> overrides ({exc})")
    entries = bench.manifest(args.sizes)
    if not entries:
        parser.error(f"no ground-truth samples at sizes {args.sizes}")
    tasks = [(name, overrides, entry) for name, overrides in variants.items()
             for entry in entries]
    tasks.sort(key=lambda task: -task[2]["size"])  # the long runs first
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(args.jobs, mp_context=context,
                             initializer=bench._single_thread) as pool:
        rows = list(pool.map(timed_run, *zip(*tasks, strict=True)))
    for name in variants:
        print(summary_line(name, [r for r in rows if r["variant"] == name]))


if __name__ == "__main__":
    main()
