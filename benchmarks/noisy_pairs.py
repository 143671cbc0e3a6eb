"""The bench's noisy pairs: the mono-modal samples with Gaussian noise on both images.

The bundled samples are noise-free renders and clean photographs; users' images
are not. Each pair here is a mono-modal sample of the quality table (the pairs of
record and the real images) with independent Gaussian noise of a standard
deviation ``level`` (on the [0, 1] scale) added to each image, clipped to [0, 1];
and a pair with no motion at all, the reference against itself, each side with
its own noise: there the truth is the identity, and the figure is how far the
method moves the image (mean |field| px over the interior) where it should not
move it at all. The noise is seeded by the pair's name, so every run and every
variant sees the same images.
"""

from __future__ import annotations

import time
import zlib
from typing import Any

import numpy as np

import jacreg

#: Standard deviations of the added noise (image intensities on [0, 1]).
NOISE_LEVELS = (0.01, 0.02)

#: Variants (names of the bench's VARIANTS) run on the noisy pairs.
NOISE_VARIANTS = ("default", "default, unit steps", "opencv-dis", "opencv-farneback",
                  "simpleitk-demons", "simpleitk-bspline")

#: The pairs whose reference is also registered against itself (with noise on each side).
STILL_PAIRS = ("phantom_rot10", "photo_translation", "histology_elastic")

#: Share of each side left out of the figures (as the quality table's EPE).
BORDER = 0.1


def noisy(image: np.ndarray, level: float, seed: str) -> np.ndarray:
    """``image`` (8-bit or [0, 1]) on [0, 1] with Gaussian noise of ``level``, clipped."""
    scale = np.float32(255.0) if np.asarray(image).dtype == np.uint8 else np.float32(1.0)
    image = np.asarray(image, np.float32) / scale
    rng = np.random.default_rng(zlib.crc32(seed.encode()))
    return np.clip(image + rng.normal(0.0, level, image.shape), 0.0, 1.0).astype(np.float32)


def interior_mean(values: np.ndarray) -> float:
    """Mean of ``values`` (H, W) without a border of :data:`BORDER` of each side."""
    h, w = values.shape
    bh, bw = max(1, int(h * BORDER)), max(1, int(w * BORDER))
    return float(values[bh:h - bh, bw:w - bw].mean())


def noisy_run(variant: str, overrides: dict[str, Any], entry: dict[str, Any], level: float,
              still: bool, pair: tuple[np.ndarray, np.ndarray, np.ndarray]) -> dict[str, Any]:
    """One noisy pair through one variant: a row of the noisy-pairs table.

    ``pair`` is the sample's ``(reference, matching, field)``; with ``still`` the
    matching image is the reference itself (the truth is no motion) and the row's
    ``still_px`` is the mean length of the field, else ``epe_ratio`` is the
    quality table's EPE ratio.
    """
    ref, mat, truth = pair
    name = f"{entry['size']}/{entry['pair']}{'/still' if still else ''}/{level}"
    row: dict[str, Any] = {"variant": variant, "size": entry["size"], "pair": entry["pair"],
                           "source": entry.get("source"), "level": level, "still": still,
                           "epe_ratio": None, "still_px": None, "error": None}
    reference = noisy(ref, level, name + "/reference")
    matching = noisy(ref if still else mat, level, name + "/matching")
    started = time.perf_counter()
    try:
        result = jacreg.register(reference, matching, overrides,
                                 ground_truth=None if still else truth)
    except Exception as exc:  # noqa: BLE001 - recorded in the row
        row["error"] = f"{type(exc).__name__}: {exc}"
        return row
    row["wall_time_s"] = time.perf_counter() - started
    if still:
        row["still_px"] = interior_mean(np.hypot(result.field[..., 0], result.field[..., 1]))
    else:
        row["epe_ratio"] = result.metrics["epe_ratio"]
    return row


def tasks(variants: dict[str, dict[str, Any]], entries: list[dict[str, Any]]) -> list[tuple]:
    """Every (variant, entry, level, still) of the noisy table."""
    out = []
    for name in NOISE_VARIANTS:
        for level in NOISE_LEVELS:
            for entry in entries:
                out.append((name, variants[name], entry, level, False))
                if entry["pair"] in STILL_PAIRS:
                    out.append((name, variants[name], entry, level, True))
    return out


def summary(rows: list[dict[str, Any]], sizes: tuple[int, ...]) -> list[dict[str, Any]]:
    """Per (variant, level): mean EPE ratio (all, per size, real images), worst, still px."""
    out = []
    for name in NOISE_VARIANTS:
        for level in NOISE_LEVELS:
            mine = [r for r in rows if r["variant"] == name and r["level"] == level
                    and not r["error"]]
            moving = [r for r in mine if not r["still"]]
            still = [r["still_px"] for r in mine if r["still"]]
            ratios = [r["epe_ratio"] for r in moving]
            item = {"variant": name, "level": level, "runs": len(moving),
                    "errors": sum(1 for r in rows if r["variant"] == name
                                  and r["level"] == level and r["error"]),
                    "epe_ratio": float(np.mean(ratios)) if ratios else None,
                    "worst": float(np.max(ratios)) if ratios else None,
                    "real": _mean([r["epe_ratio"] for r in moving if r["source"] == "real"]),
                    "still_px": _mean(still), "still_max": max(still) if still else None}
            for size in sizes:
                item[f"ratio_{size}"] = _mean([r["epe_ratio"] for r in moving
                                               if r["size"] == size])
            out.append(item)
    return out


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None
