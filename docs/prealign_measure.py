"""Measure the pre-alignment of :mod:`jacreg.core.prealign` on the bundled samples.

Run from the repository root: ``.venv/bin/python docs/prealign_measure.py``. Prints a
Markdown table: per pair and estimator the mean end-point error (px, interior: a 10 %
border left out) of the estimated affine map against the ground-truth field, also with the
matching image inverted (255 - M, a stand-in for another modality), and the EPE of not
moving. The elastic part of the large-rotation pairs stays in the ground truth, so their
floor is the EPE of the exact similarity ("exact").

``.venv/bin/python docs/prealign_measure.py --registration [--jobs 1]`` measures what the
``prealign:`` values give the registration instead: every pair of ``samples/prealign/``
(12 large rotation + scale pairs) and the 21 mono-modal and 21 multi-modal pairs of
``samples/manifest.json`` up to 128 px, registered with the defaults and ``prealign:`` none,
rigid, similarity and auto by the bench's per-pair runner (``benchmarks/bench.py``
``quality_run``, one OpenCV thread), so the EPE ratios compare with the README's. Prints
one row per pair (the EPE ratio of each value and the model ``auto`` kept) and a summary
per set: mean and worst EPE ratio, and the pairs worse than ``none`` by more than noise
(``NOISE``). ``--config '{"optimize.intensity_weight": 0, ...}'`` sets the base settings
(the multi-modal ones, say) and ``--sets multi`` picks the sets.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from jacreg.core import prealign

SAMPLES = Path(__file__).resolve().parents[1] / "samples"
PAIRS = ("phantom_rot30_scale095", "phantom_rot45_scale110", "photo_rot25_scale090",
         "photo_rot40_scale105", "phantom_rot15", "photo_translation")
EXACT = {"phantom_rot30_scale095": (30, 0.95), "phantom_rot45_scale110": (45, 1.10),
         "photo_rot25_scale090": (25, 0.90), "photo_rot40_scale105": (40, 1.05),
         "phantom_rot15": (15, 1.0)}
VARIANTS = [("multistart", "gradient"), ("phase+ecc", "gradient"), ("ecc", "gradient"),
            ("phase", "gradient"), ("multistart", "intensity"), ("ecc", "intensity")]
INVERTED = VARIANTS[:3] + [("multistart", "intensity")]


def epe(matrix: np.ndarray, field: np.ndarray) -> float:
    """Mean end-point error of ``A x - x`` against ``field`` over the interior."""
    border = field.shape[0] // 10
    error = np.hypot(*(prealign.affine_field(matrix, field.shape[:2]) - field).transpose(2, 0, 1))
    return float(error[border:-border, border:-border].mean())


#: The ``prealign:`` values the registration table compares.
SETTINGS = ("none", "rigid", "similarity", "auto")
#: Worse than ``none`` by more than noise: EPE ratio above ``none``'s by more than this
#: (absolute, in EPE-ratio units) and by more than 10 % of it.
NOISE = 0.02


def registration_entries(sets: list[str]) -> list[dict]:
    """Ground-truth entries of the chosen sets, paths relative to ``samples/``."""
    entries = []
    if "large" in sets:
        for entry in json.loads((SAMPLES / "prealign" / "manifest.json").read_text()):
            paths = {key: f"prealign/{entry[key]}" for key in ("reference", "matching", "field")}
            entries.append({**entry, **paths, "set": "large"})
    for entry in json.loads((SAMPLES / "manifest.json").read_text()):
        if entry["size"] <= 128 and entry.get("field") and entry["modality"] in sets:
            entries.append({**entry, "set": entry["modality"]})
    return entries


def _bench():
    sys.path.insert(0, str(SAMPLES.parent / "benchmarks"))
    import bench

    return bench


def _registration_run(setting: str, base: dict, entry: dict) -> dict:
    """One ``bench.quality_run`` row of ``entry`` with ``prealign: setting``, and what was kept."""
    import warnings

    bench = _bench()
    bench._single_thread()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the guard's "kept ..." and "less similar" lines
        row = bench.quality_run(setting, {**base, "prealign": setting}, entry, None)
        if setting == "auto":  # the kept model: the guard alone, cheap
            from jacreg.methods import as_config, prealign_inputs  # as register decides

            reference, matching = (image / 255.0 for image in bench.load_sample(entry)[:2])
            judged, models = prealign_inputs(reference, matching,
                                             as_config({**base, "prealign": "auto"}))
            row["kept"] = prealign.guarded_estimate(*judged, models).kept
    return {**row, "set": entry["set"]}


def registration_table(sets: list[str], base: dict, jobs: int) -> None:
    """Print the per-pair and summary tables of ``--registration``."""
    entries = registration_entries(sets)
    tasks = [(setting, base, entry) for entry in entries for setting in SETTINGS]
    with ProcessPoolExecutor(jobs) as pool:
        rows = list(pool.map(_registration_run, *zip(*tasks, strict=True)))
    table = {}
    for row in rows:
        if row.get("error"):
            raise SystemExit(f"{row['variant']} {row['size']}/{row['pair']}: {row['error']}")
        table.setdefault((row["set"], row["size"], row["pair"]), {})[row["variant"]] = row
    print("| set | size | pair | " + " | ".join(SETTINGS) + " | auto kept |")
    print("| --- | ---: | --- |" + " ---: |" * len(SETTINGS) + " --- |")
    for (name, size, pair), by in table.items():
        ratios = " | ".join(f"{by[s]['epe_ratio']:.3f}" for s in SETTINGS)
        print(f"| {name} | {size} | {pair} | {ratios} | {by['auto']['kept']} |")
    print("\n| set | pairs | " + " | ".join(f"{s}: mean (worst)" for s in SETTINGS)
          + " | worse than none (of auto) |")
    print("| --- | ---: |" + " ---: |" * len(SETTINGS) + " --- |")
    for name in sets:
        group = [by for (n, _, _), by in table.items() if n == name]
        cells = []
        for setting in SETTINGS:
            ratios = [by[setting]["epe_ratio"] for by in group]
            cells.append(f"{np.mean(ratios):.3f} ({max(ratios):.3f})")
        worse = [f"{by['auto']['size']}/{by['auto']['pair']} {by['none']['epe_ratio']:.3f} -> "
                 f"{by['auto']['epe_ratio']:.3f}" for by in group
                 if by["auto"]["epe_ratio"] > by["none"]["epe_ratio"]
                 + max(NOISE, 0.1 * by["none"]["epe_ratio"])]
        print(f"| {name} | {len(group)} | " + " | ".join(cells) + f" | {', '.join(worse) or '-'} |")


def main() -> None:
    header = ["size", "pair", "kind", "identity", "exact"]
    header += [f"{m} ({o[:4]})" for m, o in VARIANTS]
    header += [f"{m} ({o[:4]}), inverted" for m, o in INVERTED]
    print("| " + " | ".join(header) + " |")
    print("|" + " --- |" * len(header))
    seconds = []
    for size in (32, 64, 128):
        for pair in PAIRS:
            folder = SAMPLES / ("prealign" if "_scale" in pair else "") / str(size) / pair
            ref = cv2.imread(str(folder / "reference.png"), cv2.IMREAD_GRAYSCALE)
            mat = cv2.imread(str(folder / "matching.png"), cv2.IMREAD_GRAYSCALE)
            field = np.load(folder / "field.npy")
            kind = "translation" if pair == "photo_translation" else "similarity"
            exact = (prealign.similarity_matrix(*EXACT[pair], (0, 0), ref.shape)
                     if pair in EXACT else prealign.estimate(ref, mat, "none"))
            if pair == "photo_translation":
                exact = np.array([[1, 0, 1.5 * size / 32], [0, 1, -1.0 * size / 32]])
            row = [str(size), pair, kind, f"{epe(np.eye(2, 3), field):.2f}",
                   f"{epe(exact, field):.2f}"]
            for image, variants in ((mat, VARIANTS), (255 - mat, INVERTED)):
                for method, on in variants:
                    started = time.perf_counter()
                    matrix = prealign.estimate(ref, image, kind, method=method, on=on)
                    seconds.append((method, size, time.perf_counter() - started))
                    row.append(f"{epe(matrix, field):.2f}")
            print("| " + " | ".join(row) + " |")
    for method in ("multistart", "phase+ecc", "ecc", "phase"):
        for size in (32, 64, 128):
            times = [t for m, s, t in seconds if m == method and s == size]
            print(f"# {method} at {size} px: {1000 * np.mean(times):.1f} ms per estimate")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--registration", action="store_true",
                        help="the registration table instead of the estimators'")
    parser.add_argument("--sets", nargs="+", default=["large", "mono", "multi"],
                        choices=["large", "mono", "multi"])
    parser.add_argument("--config", default="{}", help="JSON base overrides of the defaults")
    parser.add_argument("--jobs", type=int, default=1)
    args = parser.parse_args()
    if args.registration:
        registration_table(args.sets, json.loads(args.config), args.jobs)
    else:
        main()
