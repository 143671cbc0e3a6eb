"""Measure the pre-alignment estimators of :mod:`jacreg.core.prealign` on the bundled samples.

Run from the repository root: ``.venv/bin/python docs/prealign_measure.py``. Prints a
Markdown table: per pair and estimator the mean end-point error (px, interior: a 10 %
border left out) of the estimated affine map against the ground-truth field, also with the
matching image inverted (255 - M, a stand-in for another modality), and the EPE of not
moving. The elastic part of the large-rotation pairs stays in the ground truth, so their
floor is the EPE of the exact similarity ("exact").
"""

from __future__ import annotations

import time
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
    main()
