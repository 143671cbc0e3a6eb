"""Measure the ``diverged`` flag of ``metrics.json`` on the samples and on unrelated pairs.

Run from the repository root: ``.venv/bin/python docs/diverged_measure.py [--save DIR]``.
Registers, with the defaults, one process, one OpenCV thread:

- ``mono``, ``real``, ``multi``: every pair of ``samples/manifest.json`` up to 128 px;
- ``large``: the 12 rotation + scale pairs of ``samples/prealign`` and the same pairs with the
  matching image in each of the three contrasts of the multi-modal samples (inverted,
  non-monotone, T2-like + bias field), built in memory by ``samples/make_samples.py``;
- ``noisy``: the mono-modal pairs of record and the real ones with Gaussian noise of 0.01 and
  0.02 on both images (``benchmarks/noisy_pairs.py``), and the multi-modal pairs at 64 px with
  noise of 0.05;
- ``unrelated``: the reference of one scene against the matching image of another (the truth
  is unknown: any flag but ``diverged`` is a miss);
- ``worse``: the SSD intensity term pinned on the inverted and non-monotone pairs, which it
  drives the wrong way (a miss is a run that ends worse than not moving, unflagged).

``--sizes 256`` runs the samples and the unrelated pairs at 256 px instead.

Prints one Markdown row per run (EPE ratio, mutual information and edge alignment before
and after, the figures of the rule, ``diverged`` and why) and the count of false alarms
(``diverged`` on a run of EPE ratio below :data:`GOOD`) and misses (not ``diverged`` on an
unrelated pair or on a run of EPE ratio above 1). ``--save DIR`` also writes each run's
images (reference, matching, warped, covered) to ``DIR/<set>-<size>-<name>.npz``, so that
another rule can be judged on them without registering again.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np

import jacreg

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"

#: A run this good (EPE ratio) that is flagged is a false alarm.
GOOD = 0.3

#: Unrelated pairs: (reference's pair, matching's pair), sizes.
UNRELATED = [
    ("elastic", "photo_channels", (32, 64, 128, 256)),
    ("photo_translation", "elastic", (32, 64, 128, 256)),
    ("template_shift", "photo_translation", (32, 64, 128, 256)),
    ("photo_channels", "phantom_rot10_t2bias", (32, 64, 128, 256)),
    ("elastic_nonmonotone", "photo_translation", (32, 64, 128, 256)),
    ("mri_elastic", "photo_translation", (64, 128, 256)),
    ("histology_elastic", "elastic_inverted", (64, 128, 256)),
    ("photo_translation", "histology_elastic", (64, 128, 256)),
]

#: Pairs run with the SSD term pinned (``worse``).
SSD_PINNED = ("phantom_rot10_inverted", "elastic_inverted", "phantom_rot10_nonmonotone",
              "elastic_nonmonotone", "photo_channels")


def _module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _read(relative: str) -> np.ndarray:
    return cv2.imread(str(SAMPLES / relative), cv2.IMREAD_GRAYSCALE)


def _entries() -> dict[tuple[int, str], dict]:
    return {(e["size"], e["pair"]): e
            for e in json.loads((SAMPLES / "manifest.json").read_text()) if e.get("field")}


def runs():
    """``(set, size, name, reference, matching, field or None, overrides)`` of every run."""
    entries = _entries()
    noisy = _module(ROOT / "benchmarks" / "noisy_pairs.py", "jacreg_noisy_pairs")
    for (size, pair), entry in entries.items():
        kind = entry["modality"] if entry["modality"] == "multi" else (
            "real" if entry.get("source") == "real" else "mono")
        yield (kind, size, pair, _read(entry["reference"]), _read(entry["matching"]),
               np.load(SAMPLES / entry["field"]), {})
    make = _module(SAMPLES / "make_samples.py", "jacreg_make_samples")
    for entry in json.loads((SAMPLES / "prealign" / "manifest.json").read_text()):
        size, pair = entry["size"], entry["pair"]
        field = np.load(SAMPLES / "prealign" / entry["field"])
        reference = _read(f"prealign/{entry['reference']}")
        yield ("large", size, pair, reference, _read(f"prealign/{entry['matching']}"), field, {})
        image, (_, inverse) = make.pair_definition(pair, size)
        for remap in make.MULTIMODAL_REMAPS:
            other = make.remapped_image(image, remap)
            bias = make.bias_field(size) if remap == "t2bias" else 1.0
            matching = make.quantize(bias * make.render(other, size, inverse))
            yield ("large", size, f"{pair}_{remap}", reference, matching, field, {})
    for (size, pair), entry in entries.items():
        levels = ()
        if entry["modality"] == "mono" and size <= 128 and (
                pair in ("phantom_rot05", "phantom_rot10", "phantom_rot15", "translation",
                         "elastic", "template_shift", "photo_translation")
                or entry.get("source") == "real"):
            levels = (0.01, 0.02)
        elif entry["modality"] == "multi" and size == 64:
            levels = (0.05,)
        for level in levels:
            name = f"{size}/{pair}/{level}"
            yield ("noisy", size, f"{pair}+{level}",
                   noisy.noisy(_read(entry["reference"]), level, name + "/reference"),
                   noisy.noisy(_read(entry["matching"]), level, name + "/matching"),
                   np.load(SAMPLES / entry["field"]), {})
    for fixed, moving, sizes in UNRELATED:
        for size in sizes:
            yield ("unrelated", size, f"{fixed}~{moving}", _read(entries[size, fixed]["reference"]),
                   _read(entries[size, moving]["matching"]), None, {})
    for pair in SSD_PINNED:
        for size in (32, 64):
            entry = entries[size, pair]
            yield ("worse", size, f"{pair}+ssd", _read(entry["reference"]),
                   _read(entry["matching"]), np.load(SAMPLES / entry["field"]),
                   {"optimize.similarity": "ssd"})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--save", type=Path, help="write each run's images here (npz)")
    parser.add_argument("--sizes", nargs="+", type=int, default=[32, 64, 128],
                        help="the sizes run (the samples and unrelated pairs also at 256)")
    parser.add_argument("--sets", nargs="+",
                        default=["mono", "real", "multi", "large", "noisy", "unrelated", "worse"])
    args = parser.parse_args()
    cv2.setNumThreads(1)
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
    keys = ("mi_image_before", "mi_image_after", "edge_alignment_before", "edge_alignment_after")
    extra = ("edge_counterpart_after",)
    print("| set | size | pair | EPE ratio | MI before | MI after | edges before | edges after | "
          "counterparts after | diverged | |")
    print("| --- | ---: | --- |" + " ---: |" * (5 + len(extra)) + " --- | --- |")
    alarms, misses, total = [], [], 0
    for kind, size, name, reference, matching, field, overrides in runs():
        if kind not in args.sets or size not in args.sizes:
            continue
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = jacreg.register(reference, matching, overrides, ground_truth=field)
        metrics = result.metrics
        said = [str(w.message) for w in caught if "usable" in str(w.message)]
        ratio = metrics.get("epe_ratio")
        flagged = metrics["diverged"]
        total += 1
        verdict = ""
        if flagged and ratio is not None and ratio < GOOD:
            alarms.append(f"{kind} {size}/{name}")
            verdict = "FALSE ALARM"
        elif not flagged and (kind == "unrelated" or (ratio is not None and ratio > 1.0)):
            misses.append(f"{kind} {size}/{name}")
            verdict = "MISS"
        cells = [f"{metrics[k]:.3f}" for k in keys]
        cells += [f"{metrics[k]:.3f}" if isinstance(metrics.get(k), float) else "-"
                  for k in extra]
        reason = said[0].split("(")[0].strip()[4:44] if said else ""
        print(f"| {kind} | {size} | {name} | "
              + ("-" if ratio is None else f"{ratio:.3f}") + " | " + " | ".join(cells)
              + f" | {flagged} | {verdict} {reason} |", flush=True)
        if args.save:
            np.savez_compressed(
                args.save / f"{kind}-{size}-{name.replace('/', '_')}.npz",
                reference=result.reference.astype(np.float32),
                matching=result.matching.astype(np.float32),
                warped=result.rendering.warped.astype(np.float32),
                covered=result.rendering.covered, epe_ratio=np.nan if ratio is None else ratio,
                field=result.rendering.field.astype(np.float32),
                prealign_matrix=np.asarray(metrics["prealign_matrix"]),
                diverged=flagged, metrics=json.dumps(metrics, default=str))
    print(f"\n{total} runs: {len(alarms)} false alarms ({', '.join(alarms) or '-'}), "
          f"{len(misses)} misses ({', '.join(misses) or '-'})")


if __name__ == "__main__":
    main()
