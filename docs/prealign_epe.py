"""EPE of the defaults with and without pre-alignment on the large-rotation samples.

Run from the repository root: ``.venv/bin/python docs/prealign_epe.py [SIZE ...]`` (default
32 64). This does by hand what ``prealign: similarity`` does without its guard: estimate ``A``,
register the reference to ``resample(matching, A)`` with the defaults (``prealign: none``, the
default ``auto`` would pre-align again), and compose the field
(:func:`jacreg.core.prealign.compose`). Prints a Markdown table of
the mean end-point error (px, interior: a 10 % border left out) and its ratio to the identity's.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

import jacreg
from jacreg.core import prealign
from jacreg.io import read_image

SAMPLES = Path(__file__).resolve().parents[1] / "samples" / "prealign"
#: The defaults without their pre-alignment: the elastic stage alone.
NO_PREALIGN = {"prealign": "none"}
PAIRS = ("phantom_rot30_scale095", "phantom_rot45_scale110", "photo_rot25_scale090",
         "photo_rot40_scale105")


def interior_epe(field: np.ndarray, truth: np.ndarray) -> float:
    """Mean end-point error over the interior (10 % border left out)."""
    border = truth.shape[0] // 10
    error = np.hypot(*(field - truth).transpose(2, 0, 1))
    return float(error[border:-border, border:-border].mean())


def main(sizes: list[int]) -> None:
    print("| size | pair | identity | defaults (ratio) | pre-alignment alone | "
          "pre-alignment + defaults (ratio) |")
    print("| ---: | --- | ---: | ---: | ---: | ---: |")
    for size in sizes:
        for pair in PAIRS:
            folder = SAMPLES / str(size) / pair
            reference = read_image(folder / "reference.png", notify=False)
            matching = read_image(folder / "matching.png", notify=False)
            truth = np.load(folder / "field.npy")
            identity = interior_epe(np.zeros_like(truth), truth)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "less similar than not moving" and the like
                plain = jacreg.register(reference, matching, NO_PREALIGN, progress=False).field
                matrix = prealign.estimate(reference, matching, "similarity")
                elastic = jacreg.register(reference, prealign.resample(matching, matrix),
                                          NO_PREALIGN, progress=False).field
            alone = interior_epe(prealign.affine_field(matrix, reference.shape), truth)
            both = interior_epe(prealign.compose(matrix, elastic), truth)
            without = interior_epe(plain, truth)
            print(f"| {size} | {pair} | {identity:.2f} | {without:.2f} ({without / identity:.3f}) "
                  f"| {alone:.2f} | {both:.2f} ({both / identity:.3f}) |")


if __name__ == "__main__":
    main([int(arg) for arg in sys.argv[1:]] or [32, 64])
