"""Quality and speed of jacreg beside established methods -> ``benchmarks/results.md``.

Run from the repository root (``make bench`` does)::

    .venv/bin/python benchmarks/bench.py            # full run, ~15 min on 2 cores
    .venv/bin/python benchmarks/bench.py --quick    # smoke run, about a minute

Quality: every ground-truth pair of ``samples/manifest.json`` (all sizes unless ``--sizes``
says otherwise) is registered by every entry of :data:`VARIANTS`
(``jacreg.register`` overrides, dotted keys allowed), in a pool of worker processes; the
per-run figures go to ``quality.csv`` and a summary per variant to ``results.md``.
Speed: per-iteration time and node-updates per second of each mode at a fixed iteration
count, a full default run beside the SimpleITK demons, and the peak memory per node of a
default run, checked against :data:`TARGETS`.
Scaling: generated ground-truth pairs at 256-2048 px (:func:`scaling_pair`), jacreg's default
run, the demons and DIS on each (time, EPE ratio, jacreg's peak memory per node), the whole
``jacreg run`` command beside the same command with the demons, and start-up times (import;
kernels cold and warm). ``--scaling-only`` runs that part alone (about 10 minutes).

To add a row to the quality table, add an entry to :data:`VARIANTS`; nothing else
needs to change.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as _dt
import functools
import importlib.util
import json
import multiprocessing
import os
import platform
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import cv2
import noisy_pairs  # beside this script (its folder is on sys.path when it runs)
import numpy as np

import jacreg
from jacreg.core.kernels import ENABLED_BY_DEFAULT, THREADING_LAYER
from jacreg.core.modality import GRADIENT_STRUCTURE_ALONE, GRADIENT_STRUCTURE_BLUR
from jacreg.methods import as_config

# the compiled kernels' threading layer as `jacreg run` chooses it, before numba loads (it
# loads with the first kernel; the library leaves the layer to the program it runs in)
os.environ.setdefault("NUMBA_THREADING_LAYER", THREADING_LAYER)

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"

#: Rows of the quality table: name -> overrides of ``jacreg.register`` (dotted keys allowed).
VARIANTS: dict[str, dict[str, Any]] = {
    "thesis global": {"preset": "thesis", "mode": "global"},
    "thesis local-rigid": {"preset": "thesis", "mode": "local-rigid"},
    "thesis local-non-rigid": {"preset": "thesis", "mode": "local-non-rigid"},
    # each option of METHOD section 9, one at a time against the thesis preset
    "thesis + normalised determinant": {"preset": "thesis",
                                        "optimize.objective": "normalized-determinant",
                                        "optimize.edge_eps": 0.03},
    "thesis + NGF cost": {"preset": "thesis", "optimize.objective": "ngf",
                          "optimize.edge_eps": 0.03},
    "thesis + intensity term": {"preset": "thesis", "optimize.intensity_weight": 100.0},
    "thesis + plateau threshold": {"preset": "thesis", "optimize.plateau_threshold": 0.005},
    "thesis + fluid smoothing 2 px": {"preset": "thesis",
                                      "optimize.regularization.kind": "gaussian",
                                      "optimize.regularization.fluid_sigma": 2.0},
    "thesis + elastic smoothing 2 px": {"preset": "thesis",
                                        "optimize.regularization.kind": "gaussian",
                                        "optimize.regularization.elastic_sigma": 2.0},
    "thesis + springs": {"preset": "thesis", "optimize.regularization.kind": "spring"},
    "thesis + fold guard": {"preset": "thesis", "optimize.fold_guard": True},
    "thesis + adaptive step": {"preset": "thesis", "optimize.adaptive_step": True},
    "thesis, single scale": {"preset": "thesis", "multiscale.enabled": False},
    # the chosen defaults, and each of their ingredients taken away
    "default": {},
    "default local-rigid": {"mode": "local-rigid"},
    "default local-non-rigid": {"mode": "local-non-rigid"},
    "default, determinant cost": {"optimize.objective": "determinant"},
    # ssd pinned: under similarity auto, a pair of two contrasts would get auto's mi term
    "default, no intensity term (ssd pinned)": {"optimize.similarity": "ssd",
                                                "optimize.intensity_weight": 0.0},
    # the gradient-structure cost alone, as auto ran it on two contrasts before its mi term
    "default, ngf-relative alone": {"optimize.similarity": "ssd", "optimize.intensity_weight": 0.0,
                                    "optimize.objective": "ngf-relative", "optimize.damping": 0.2},
    # the gradient-structure cost registering on its own: intensity weight exactly 0, ssd
    # pinned (no mi/ncc term), jacreg.core.modality's named setting for it
    "default, gradient structure alone (GRADIENT_STRUCTURE_ALONE)": {
        **{f"optimize.{key}": value for key, value in GRADIENT_STRUCTURE_ALONE.items()},
        "preprocess.blur.count": GRADIENT_STRUCTURE_BLUR},
    # the defaults' steps before percentile scaling (every node h per iteration)
    "default, unit steps": {"optimize.step_scale": "unit"},
    "default, fixed sigma": {"optimize.regularization.scale_with_blur": False},
    "default, single scale": {"multiscale.enabled": False},
    "default, full-size cycles": {"multiscale.downsample": False},
    # the intensity term's similarity (issue 14); "default" is ssd
    "default, similarity ncc": {"optimize.similarity": "ncc"},
    "default, similarity mi": {"optimize.similarity": "mi"},
    "opencv-dis": {"method": "opencv-dis"},
    "opencv-farneback": {"method": "opencv-farneback"},
    "simpleitk-demons": {"method": "simpleitk-demons"},
    # B-spline + Mattes MI: about 0.1 / 0.5 / 5 s a pair at 32 / 64 / 128 px, 25-40 s at 256
    "simpleitk-bspline": {"method": "simpleitk-bspline"},
}

#: The mono-modal pairs of the table of record: those of every bench run before the
#: real-image pairs came (issue 14), so that its figures compare across runs.
RECORD_PAIRS = ("phantom_rot05", "phantom_rot10", "phantom_rot15", "translation", "elastic",
                "template_shift", "photo_translation")

#: The quality summaries of ``results.md``: key in the bench data, title, which rows.
SUMMARIES: tuple[tuple[str, str, Callable[[dict], bool]], ...] = (
    ("summary", "mono-modal pairs of the table of record (comparable across runs: "
     f"{', '.join(RECORD_PAIRS)})", lambda e: e["modality"] == "mono"
     and e["pair"] in RECORD_PAIRS),
    ("summary_mono_synthetic", "mono-modal pairs, synthetic images (phantom, template)",
     lambda e: e["modality"] == "mono" and e["source"] == "synthetic"),
    ("summary_mono_real", "mono-modal pairs, real images (photograph, MRI slice, histology)",
     lambda e: e["modality"] == "mono" and e["source"] == "real"),
    ("summary_multi", "multi-modal pairs", lambda e: e["modality"] == "multi"),
    ("summary_multi_synthetic", "multi-modal pairs, synthetic images (remapped phantom)",
     lambda e: e["modality"] == "multi" and e["source"] == "synthetic"),
    ("summary_multi_real", "multi-modal pairs, real images (colour channels, stains)",
     lambda e: e["modality"] == "multi" and e["source"] == "real"),
)

#: Settings of the speed runs: one cycle at blur 2 and exactly ``stop.max_iterations``.
SPEED_OVERRIDES: dict[str, Any] = {
    "multiscale.enabled": False,
    # every node at full size: above 256 px the scaled pyramid would run this blurred cycle on
    # a downsampled mesh, and the node-updates per second would count nodes that never ran
    "multiscale.downsample": False,
    "preprocess.blur.count": 2,
    "stop.patience": 1_000_000,
    "stop.tol": 0.0,
    # the net-motion rule (default on) ended these runs after about 6 iterations, so the cycle's
    # set-up counted as a third of each "iteration"
    "stop.net_tol": 0.0,
}

MODES = ("global", "local-rigid", "local-non-rigid")
SPEED_PAIR = "phantom_rot05"
QUALITY_COLUMNS = (
    "variant", "size", "pair", "method", "mode", "epe_mean", "epe_identity", "epe_ratio",
    "ncc_before", "ncc_after", "fold_fraction", "jacobian_min", "iterations", "capped",
    "wall_time_s", "optimize_time_s", "error",
)


@dataclasses.dataclass(frozen=True)
class Settings:
    """How much a bench run measures.

    ``quality_cap`` is the ``stop.max_iterations`` (per cycle) of the Jacobian quality
    runs that do not set it themselves (None: the variant's own); ``memory_cap`` the same
    for the memory probe, whose peak does not grow with the iteration count.
    """

    quality_sizes: tuple[int, ...]
    quality_cap: int | None
    speed_sizes: tuple[int, ...]
    speed_iterations: int
    compare_size: int
    memory_size: int
    memory_cap: int
    scaling_sizes: tuple[int, ...] = (256, 512, 1024, 2048)


FULL = Settings(quality_sizes=(32, 64, 128), quality_cap=None,
                speed_sizes=(64, 128, 256, 512, 1024), speed_iterations=20,
                compare_size=256, memory_size=1024, memory_cap=3)
QUICK = Settings(quality_sizes=(32,), quality_cap=30, speed_sizes=(64, 128),
                 speed_iterations=5, compare_size=64, memory_size=128, memory_cap=2,
                 scaling_sizes=(64, 128))


# ---------------------------------------------------------------------------
# inputs


def manifest(sizes: Iterable[int]) -> list[dict[str, Any]]:
    """Entries of ``samples/manifest.json`` of the given sizes (each has a field)."""
    wanted = set(sizes)
    entries = json.loads((SAMPLES / "manifest.json").read_text(encoding="utf-8"))
    return [{"modality": "mono", "source": "synthetic", **e} for e in entries
            if e["size"] in wanted and e.get("field")]


def load_sample(entry: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(reference, matching, field)`` of a manifest entry (8-bit images)."""
    ref = cv2.imread(str(SAMPLES / entry["reference"]), cv2.IMREAD_GRAYSCALE)
    mat = cv2.imread(str(SAMPLES / entry["matching"]), cv2.IMREAD_GRAYSCALE)
    return ref, mat, np.load(SAMPLES / entry["field"])


def _make_samples_module():
    path = SAMPLES / "make_samples.py"
    spec = importlib.util.spec_from_file_location("jacreg_make_samples", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@functools.cache
def phantom_pair(size: int, pair: str = SPEED_PAIR) -> tuple[np.ndarray, np.ndarray, str]:
    """A sample pair at any size: the file if bundled, else rendered by ``make_pair``.

    Falls back to ``cv2.resize`` of the 256 px pair when the generator cannot be
    imported. Returns the images and where they came from.
    """
    folder = SAMPLES / str(size) / pair
    if (folder / "reference.png").is_file():
        entry = {"reference": f"{size}/{pair}/reference.png",
                 "matching": f"{size}/{pair}/matching.png", "field": f"{size}/{pair}/field.npy"}
        ref, mat, _ = load_sample(entry)
        return ref, mat, "samples file"
    try:
        ref, mat, _ = _make_samples_module().make_pair(pair, size)
        return ref, mat, "make_pair render"
    except Exception:  # noqa: BLE001 - any failure of the generator: resize instead
        ref, mat, _ = load_sample({"reference": f"256/{pair}/reference.png",
                                   "matching": f"256/{pair}/matching.png",
                                   "field": f"256/{pair}/field.npy"})
        resize = lambda im: cv2.resize(im, (size, size), interpolation=cv2.INTER_CUBIC)  # noqa: E731
        return resize(ref), resize(mat), "cv2.resize of 256 px"


def with_cap(overrides: dict[str, Any], cap: int | None) -> dict[str, Any]:
    """``overrides`` with ``stop.max_iterations = cap`` unless they set it (baselines: as is)."""
    sets_it = "stop.max_iterations" in overrides or "max_iterations" in overrides.get("stop", {})
    if cap is None or sets_it or overrides.get("method", "jacobian") != "jacobian":
        return dict(overrides)
    return {**overrides, "stop.max_iterations": cap}


# ---------------------------------------------------------------------------
# quality


def _single_thread() -> None:
    """Pool initializer: one thread per worker, so two workers share two cores fairly."""
    cv2.setNumThreads(1)
    if importlib.util.find_spec("numba") is not None:  # the kernels' threads (JACREG_KERNELS=1)
        import numba

        numba.set_num_threads(1)
    try:
        import SimpleITK as sitk

        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(1)
    except ImportError:
        pass


def quality_run(variant: str, overrides: dict[str, Any], entry: dict[str, Any],
                cap: int | None) -> dict[str, Any]:
    """Register one sample with one variant; a row of ``quality.csv``.

    An exception is reported in the row's ``error`` so that one broken variant
    leaves the other rows intact.
    """
    row: dict[str, Any] = {key: None for key in QUALITY_COLUMNS}
    row.update(variant=variant, size=entry["size"], pair=entry["pair"])
    ref, mat, truth = load_sample(entry)
    try:
        config = as_config(with_cap(overrides, cap))
        metrics = jacreg.register(ref, mat, config, ground_truth=truth).metrics
    except Exception as exc:  # noqa: BLE001 - recorded, shown in results.md
        row["error"] = f"{type(exc).__name__}: {exc}"
        return row
    row.update({k: metrics.get(k) for k in QUALITY_COLUMNS if k in metrics})
    row["capped"] = config.method == "jacobian" and any(
        c["stop_reason"] == "max-iterations" for c in metrics["cycles"])
    return row


def in_pool(function: Callable, calls: list[tuple], jobs: int) -> Iterator[dict[str, Any]]:
    """``function(*call)`` for every call in a pool of ``jobs`` single-threaded workers.

    The calls run the longest first (their third item is a manifest entry: the
    largest size first); the rows come back as they finish.
    """
    calls = sorted(calls, key=lambda call: -call[2]["size"])
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context,
                             initializer=_single_thread) as pool:
        futures = [pool.submit(function, *call) for call in calls]
        for future in as_completed(futures):
            yield future.result()


def run_quality(entries: list[dict[str, Any]], cap: int | None, jobs: int) -> list[dict]:
    """Every (variant, sample) through :func:`quality_run` in a pool of ``jobs`` workers."""
    calls = [(name, overrides, entry, cap) for name, overrides in VARIANTS.items()
             for entry in entries]
    rows = []
    for done, row in enumerate(in_pool(quality_run, calls, jobs), start=1):
        rows.append(row)
        figure = row["error"] or f"EPE ratio {_fmt(row['epe_ratio'])}"
        log(f"[{done}/{len(calls)}] {row['variant']} {row['size']}/{row['pair']}: {figure}"
            f" ({_fmt(row['wall_time_s'], 1)} s)")
    order = {name: i for i, name in enumerate(VARIANTS)}
    rows.sort(key=lambda r: (order[r["variant"]], r["size"], r["pair"]))
    return rows


def noisy_entries(entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The mono-modal pairs of the noisy table: those of record and the real images."""
    return [e for e in entries if e["modality"] == "mono"
            and (e["pair"] in RECORD_PAIRS or e["source"] == "real")]


def run_noisy(entries: list[dict[str, Any]], jobs: int,
              cap: int | None = None) -> list[dict[str, Any]]:
    """The noisy pairs (:mod:`noisy_pairs`) through their variants, in a pool of ``jobs``."""
    pairs = {(e["size"], e["pair"]): load_sample(e) for e in noisy_entries(entries)}
    calls = [(name, with_cap(overrides, cap), entry, level, still,
              pairs[(entry["size"], entry["pair"])])
             for name, overrides, entry, level, still in noisy_pairs.tasks(
                 VARIANTS, noisy_entries(entries))]
    rows = []
    for done, row in enumerate(in_pool(noisy_pairs.noisy_run, calls, jobs), start=1):
        rows.append(row)
        if done % 50 == 0 or done == len(calls):
            log(f"noisy pairs: {done}/{len(calls)}")
    return rows


def noisy_section(data: dict[str, Any]) -> list[str]:
    """The noisy-pairs table of ``results.md`` (empty when the run made none)."""
    summary = data.get("noisy_summary")
    if not summary:
        return []
    sizes = data["settings"].quality_sizes
    levels = " and ".join(str(v) for v in noisy_pairs.NOISE_LEVELS)
    lines = ["## 1b. Noisy pairs", "",
             f"The mono-modal pairs of the quality table ({len(noisy_entries(data['entries']))}"
             f": those of record and the real images) with independent Gaussian noise of "
             f"standard deviation {levels} (intensities on [0, 1]) on each image, seeded by "
             "the pair's name; and each reference of "
             f"{', '.join(noisy_pairs.STILL_PAIRS)} against itself, each side with its own "
             "noise, where the truth is no motion ('still pairs': the mean length of the "
             "field over the interior, px, is how far the method moved an image it should "
             "not move). The bundled samples have no noise; users' images do.", ""]
    header = ["variant", "noise", "runs", "mean EPE ratio", *[f"ratio {z} px" for z in sizes],
              "real images", "worst", "still pairs: mean px", "max px"]
    rows = [[item["variant"], item["level"], f"{item['runs']}"
             + (f" ({item['errors']} errors)" if item["errors"] else ""),
             _fmt(item["epe_ratio"]), *[_fmt(item[f"ratio_{z}"]) for z in sizes],
             _fmt(item["real"]), _fmt(item["worst"]), _fmt(item["still_px"]),
             _fmt(item["still_max"])] for item in summary]
    lines += table(header, rows)
    for level in noisy_pairs.NOISE_LEVELS:
        mine = [i for i in summary if i["level"] == level and i["epe_ratio"] is not None]
        if mine:
            best = min(mine, key=lambda i: i["epe_ratio"])
            lines += ["", f"Noise {level}: lowest mean EPE ratio **{best['variant']}** "
                      f"({best['epe_ratio']:.3f})."]
    errors = [r for r in data.get("noisy_rows", []) if r["error"]]
    if errors:
        lines += ["", "Failed runs:", ""] + [
            f"- {r['variant']} {r['size']}/{r['pair']} noise {r['level']}: {r['error']}"
            for r in errors]
    return [*lines, ""]


def _values(rows: list[dict], key: str) -> np.ndarray:
    return np.array([np.nan if r[key] is None else float(r[key]) for r in rows], dtype=float)


def summarise(rows: list[dict], sizes: tuple[int, ...]) -> list[dict[str, Any]]:
    """Per variant: mean EPE (px) and EPE ratio (all, per size), NCC, folds, time."""
    summary = []
    for name in VARIANTS:
        mine = [r for r in rows if r["variant"] == name]
        ok = [r for r in mine if r["error"] is None]
        item = {"variant": name, "runs": len(ok), "errors": len(mine) - len(ok)}
        if ok:
            item.update(
                epe_mean=np.nanmean(_values(ok, "epe_mean")),
                epe_ratio=np.nanmean(_values(ok, "epe_ratio")),
                ncc_after=np.nanmean(_values(ok, "ncc_after")),
                fold_max=np.nanmax(_values(ok, "fold_fraction")),
                wall_mean=np.nanmean(_values(ok, "wall_time_s")),
                capped=sum(bool(r["capped"]) for r in ok),
            )
            for size in sizes:
                at = [r for r in ok if r["size"] == size]
                item[f"ratio_{size}"] = np.nanmean(_values(at, "epe_ratio")) if at else np.nan
        summary.append(item)
    return summary


def verdict(summary: list[dict[str, Any]]) -> list[str]:
    """Sentences naming the best variant by mean EPE ratio and the margins, all computed.

    Only variants that completed every run compete.
    """
    ranked = sorted((s for s in summary if s["runs"] and not s["errors"]),
                    key=lambda s: s["epe_ratio"])
    if not ranked:
        return ["No variant completed every run."]
    best = ranked[0]
    lines = [f"Best by mean EPE ratio: **{best['variant']}** ({best['epe_ratio']:.3f})."]
    if len(ranked) > 1:
        lines.append(f"It leads the runner-up, {_compared(best, ranked[1])}.")
    is_baseline = [VARIANTS[s["variant"]].get("method", "jacobian") != "jacobian" for s in ranked]
    baselines = [s for s, b in zip(ranked, is_baseline, strict=True) if b]
    methods = [s for s, b in zip(ranked, is_baseline, strict=True) if not b]
    if baselines and methods:
        ours, theirs = methods[0], baselines[0]
        side = "ahead of" if ours["epe_ratio"] < theirs["epe_ratio"] else "behind"
        lines.append(f"The best Jacobian variant, {ours['variant']} ({ours['epe_ratio']:.3f}), "
                     f"is {side} the best baseline, {_compared(ours, theirs)}.")
    return lines


def _compared(first: dict, second: dict) -> str:
    """``second`` named with its ratio, and the gap to ``first`` (absolute and relative)."""
    better, worse = sorted((first, second), key=lambda s: s["epe_ratio"])
    gap = worse["epe_ratio"] - better["epe_ratio"]
    percent = 100 * gap / better["epe_ratio"] if better["epe_ratio"] > 0 else 0.0
    relative = (f"{worse['variant']}'s is {percent:.{1 if percent < 10 else 0}f} % higher"
                if better["epe_ratio"] > 0 else "relative gap n/a")
    named = f"{second['variant']} ({second['epe_ratio']:.3f})"
    return f"{named}, by {gap:.3f} in EPE ratio ({relative})"


# ---------------------------------------------------------------------------
# speed


def speed_run(ref: np.ndarray, mat: np.ndarray, mode: str, iterations: int) -> dict[str, Any]:
    """One fixed-iteration run; per-iteration time and node-updates per second."""
    overrides = {**SPEED_OVERRIDES, "mode": mode, "stop.max_iterations": iterations}
    metrics = jacreg.register(ref, mat, overrides).metrics
    nodes = ref.size
    opt = metrics["optimize_time_s"]
    done = metrics["iterations"]
    return {"mode": mode, "size": ref.shape[0], "nodes": nodes, "iterations": done,
            "optimize_time_s": opt, "per_iteration_s": opt / done,
            "node_updates_per_s": nodes * done / opt}


def run_speed(settings: Settings) -> tuple[list[dict[str, Any]], dict[int, str]]:
    """Every mode at every speed size; small sizes repeated and the fastest kept."""
    rows, sources = [], {}
    small = phantom_pair(min(settings.speed_sizes))
    speed_run(small[0], small[1], "global", 2)  # warm-up: first-call costs out of the table
    for size in settings.speed_sizes:
        ref, mat, sources[size] = phantom_pair(size)
        for mode in MODES:
            repeats = 3  # the machine's noise is one-sided: the fastest run is the figure
            runs = [speed_run(ref, mat, mode, settings.speed_iterations) for _ in range(repeats)]
            best = min(runs, key=lambda r: r["per_iteration_s"])
            rows.append(best)
            log(f"speed {mode} {size} px: {1e3 * best['per_iteration_s']:.1f} ms/iteration, "
                f"{best['node_updates_per_s'] / 1e6:.2f} M node-updates/s")
    return rows, sources


def compare_with_demons(size: int) -> list[dict[str, Any]]:
    """A full default run (also without downsampled cycles) and the SimpleITK demons."""
    entry = {"reference": f"{size}/{SPEED_PAIR}/reference.png",
             "matching": f"{size}/{SPEED_PAIR}/matching.png",
             "field": f"{size}/{SPEED_PAIR}/field.npy"}
    ref, mat, truth = load_sample(entry)
    rows = []
    runs = (("default", {}), ("default, full-size cycles", {"multiscale.downsample": False}),
            ("simpleitk-demons", {"method": "simpleitk-demons"}))
    for name, overrides in runs:
        started = time.perf_counter()
        try:
            metrics = jacreg.register(ref, mat, overrides, ground_truth=truth).metrics
        except Exception as exc:  # noqa: BLE001 - e.g. SimpleITK missing
            rows.append({"variant": name, "error": f"{type(exc).__name__}: {exc}"})
            continue
        wall = time.perf_counter() - started
        rows.append({"variant": name, "wall_time_s": wall, "iterations": metrics["iterations"],
                     "epe_ratio": metrics.get("epe_ratio"), "error": None})
        log(f"compare {name} {size} px: {wall:.2f} s")
    return rows


def time_per_run(sizes: tuple[int, ...]) -> list[dict[str, Any]]:
    """Wall time of one whole run of the defaults and of each baseline, per size."""
    rows = []
    for size in sizes:
        entry = {"reference": f"{size}/{SPEED_PAIR}/reference.png",
                 "matching": f"{size}/{SPEED_PAIR}/matching.png",
                 "field": f"{size}/{SPEED_PAIR}/field.npy"}
        ref, mat, truth = load_sample(entry)
        for name in ("default", "opencv-dis", "opencv-farneback", "simpleitk-demons"):
            overrides = VARIANTS[name]
            started = time.perf_counter()
            try:
                metrics = jacreg.register(ref, mat, overrides, ground_truth=truth).metrics
            except Exception as exc:  # noqa: BLE001 - e.g. SimpleITK missing
                rows.append({"size": size, "variant": name, "error": str(exc)})
                continue
            rows.append({"size": size, "variant": name,
                         "wall_time_s": time.perf_counter() - started,
                         "epe_ratio": metrics.get("epe_ratio"), "error": None})
    return rows


def decomposition_cost(size: int = 256, repeats: int = 10) -> dict[str, float]:
    """Time of one nullset decomposition (classes, crossings, regions) vs one optimization step.

    On the phantom pair at ``size`` px with the thesis settings (where the
    decomposition matters), blur 2, nodes at the identity: the decomposition of
    a local-non-rigid iteration against the step (``node_velocity``) of global mode.
    """
    from jacreg.config import resolve
    from jacreg.core.mesh import identity_positions
    from jacreg.core.nullset import count_crossings, crossing_points, decompose, label_regions
    from jacreg.core.objectives import evaluate, node_features, reference_fields
    from jacreg.core.optimizer import node_velocity
    from jacreg.core.preprocess import gaussian_blur

    ref, mat, _ = phantom_pair(size)
    config = resolve({"preset": "thesis"}).optimize
    fields = reference_fields(gaussian_blur(ref, 2), config)
    nodes = node_features(gaussian_blur(mat, 2), config)
    positions = identity_positions(ref.shape)
    current = evaluate(fields, nodes, positions, config)

    def decomposition():
        parts = decompose(current.det, positions, config.near_zero)
        label_regions(parts.classes)
        count_crossings(parts.classes)
        return parts

    parts = decomposition()

    def best(func) -> float:
        func()
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            func()
            times.append(time.perf_counter() - started)
        return min(times)

    return {
        "size": size,
        "decomposition_s": best(decomposition),
        "crossing_points_s": best(lambda: crossing_points(parts)),
        "step_global_s": best(lambda: node_velocity(fields, nodes, positions, current, config,
                                                    None)),
        "step_local_s": best(lambda: node_velocity(fields, nodes, positions, current, config,
                                                   parts)),
    }


def memory_probe(folder: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """Peak resident memory of one ``register`` call in a fresh process, above its baseline.

    The child imports jacreg and loads the pair from ``.npy`` files (so no image
    generation inflates its high-water mark), then measures around the call; see
    :func:`_probe_child`.
    """
    cmd = [sys.executable, str(Path(__file__).resolve()), "--memory-probe", str(folder),
           json.dumps(overrides)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _proc_status(key: str) -> int | None:
    """A ``/proc/self/status`` size in bytes (``VmRSS``, ``VmHWM``), None off Linux."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    """Reset the kernel's resident high-water mark to the current RSS (Linux >= 4.0)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def _maxrss_bytes() -> int:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss if sys.platform == "darwin" else rss * 1024)


def _probe_child(folder: Path, overrides: str) -> None:
    """Body of ``--memory-probe``: print one JSON line of baseline and peak RSS.

    On Linux the high-water mark ``VmHWM`` is reset to the current ``VmRSS`` just
    before the call (``/proc/self/clear_refs``), so the peak is the call's own.
    ``ru_maxrss`` is not used there: Linux carries the parent's high-water mark
    over ``fork`` + ``exec``. Elsewhere ``ru_maxrss`` before and after is the fallback.
    """
    from jacreg import methods, run  # noqa: F401 - everything register may import
    from jacreg.core import mesh  # noqa: F401

    ref = np.load(folder / "reference.npy")
    mat = np.load(folder / "matching.npy")
    if _proc_status("VmHWM") is not None and _reset_peak():
        how = "VmHWM after the call minus VmRSS before it (/proc/self, peak reset by clear_refs)"
        baseline, peak_of = _proc_status("VmRSS"), lambda: _proc_status("VmHWM")
    else:
        how = "ru_maxrss after the call minus before it"
        baseline, peak_of = _maxrss_bytes(), _maxrss_bytes
    started = time.perf_counter()
    metrics = jacreg.register(ref, mat, json.loads(overrides)).metrics
    peak = peak_of()
    print(json.dumps({"nodes": int(ref.size), "baseline_rss": baseline, "peak_rss": peak,
                      "bytes_per_node": (peak - baseline) / ref.size, "how": how,
                      "iterations": metrics["iterations"],
                      "wall_time_s": time.perf_counter() - started}))


def run_memory(settings: Settings) -> dict[str, Any]:
    """Peak memory per node of a default run at ``settings.memory_size``."""
    ref, mat, source = phantom_pair(settings.memory_size)
    overrides = {"stop.max_iterations": settings.memory_cap}
    with tempfile.TemporaryDirectory(prefix="jacreg-bench-") as tmp:
        np.save(Path(tmp) / "reference.npy", ref)
        np.save(Path(tmp) / "matching.npy", mat)
        probe = memory_probe(Path(tmp), overrides)
    probe.update(size=settings.memory_size, source=source, overrides=overrides)
    log(f"memory {settings.memory_size} px: {probe['bytes_per_node']:.0f} bytes/node")
    return probe


# ---------------------------------------------------------------------------
# scaling: generated ground-truth pairs from 256 to 2048 px

#: Rotation (degrees, clockwise as displayed) on top of the elastic field of the scaling pairs.
SCALING_ANGLE = 3.0
#: Methods of the scaling table: name -> ``jacreg.register`` overrides.
SCALING_METHODS = {"jacreg default": {}, "simpleitk-demons": {"method": "simpleitk-demons"},
                   "opencv-dis": {"method": "opencv-dis"}}
#: Iterations per cycle of the memory runs (the peak does not grow with the count).
SCALING_MEMORY_CAP = 2
#: Rounds of the scaling runs up to :data:`SCALING_REPEAT_UP_TO` px (each round runs every
#: method once, in turn) and of the whole commands; the tables give each one's median. On
#: this 2-core machine one run's time varies by 10-30 % with the load (the 256 px command
#: took 2.1-3.6 s in six rounds), more than the margins these targets are decided by; with
#: 3 rounds three bench runs of the same registrations put jacreg at 0.94-1.15x demons at
#: 256 px, so 5 (about 40 s more).
TIMING_ROUNDS = 5
SCALING_REPEAT_UP_TO = 512


def _photo(size: int) -> np.ndarray:
    """matplotlib's sample photograph (Grace Hopper), gray, centre square, resized to ``size``."""
    import matplotlib.cbook

    with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as handle:
        data = np.frombuffer(handle.read(), np.uint8)
    gray = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE).astype(np.float32)
    side = min(gray.shape)
    top, left = (gray.shape[0] - side) // 2, (gray.shape[1] - side) // 2
    square = gray[top:top + side, left:left + side]
    return cv2.resize(square, (size, size), interpolation=cv2.INTER_CUBIC)


def scaling_pair(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ground-truth pair at any size: the photograph under an elastic field and a rotation.

    ``T = rotation(SCALING_ANGLE) o elastic`` of ``samples/make_samples.py`` (the
    elastic field's maximum is a fixed fraction of the side, so the motion grows
    with the image); ``reference(x) = matching(T(x))``, so the matching image is
    the reference resampled at ``T^-1`` and the truth is ``T(x) - x``. Generated,
    never stored: ``(reference, matching, field)`` as uint8, uint8, float32.
    """
    forward, backward = _scaling_fields(size)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    reference = _photo(size)
    matching = cv2.remap(reference, x + backward[..., 0], y + backward[..., 1],
                         cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    field = forward
    as_8bit = lambda im: np.clip(np.rint(im), 0, 255).astype(np.uint8)  # noqa: E731
    return as_8bit(reference), as_8bit(matching), field


#: Side of the grid on which the scaling pairs' fields are computed, then resized (they are
#: smooth: bicubic resizing is exact to far below a pixel, and 2048 px costs no more than 256).
SCALING_FIELD_GRID = 256


def _scaling_fields(size: int) -> tuple[np.ndarray, np.ndarray]:
    """``(T(x) - x, T^-1(x) - x)`` of the scaling pairs, ``(size, size, 2)`` float32 each."""
    samples = _make_samples_module()
    grid = min(size, SCALING_FIELD_GRID)
    elastic_forward, elastic_inverse = samples.elastic(grid)
    rotate_forward, rotate_inverse = samples.rotation(SCALING_ANGLE, grid)
    y, x = np.mgrid[0:grid, 0:grid].astype(np.float64)
    fields = []
    for mapped in (rotate_forward(*elastic_forward(x, y)),
                   elastic_inverse(*rotate_inverse(x, y))):
        field = np.stack([mapped[0] - x, mapped[1] - y], axis=-1).astype(np.float32)
        if grid != size:  # a displacement in px grows with the side
            field = cv2.resize(field, (size, size), interpolation=cv2.INTER_CUBIC) * (size / grid)
        fields.append(field)
    return fields[0], fields[1]


def _peak_bytes_per_node(ref: np.ndarray, mat: np.ndarray) -> float:
    """tracemalloc's peak of a default run capped at :data:`SCALING_MEMORY_CAP` per cycle, per node.

    tracemalloc counts every numpy buffer and Python object allocated during the
    call (OpenCV's internal scratch buffers excepted), not the process's RSS.
    """
    import tracemalloc

    tracemalloc.start()
    try:
        jacreg.register(ref, mat, {"stop.max_iterations": SCALING_MEMORY_CAP})
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return peak / ref.size


def run_scaling(sizes: tuple[int, ...]) -> list[dict[str, Any]]:
    """Time and EPE ratio of each of :data:`SCALING_METHODS` per size; jacreg's peak memory.

    Methods run one after the other on the same pair in this process (all cores
    available to each), so their times compare on the same machine load.
    """
    rows = []
    for size in sizes:
        ref, mat, truth = scaling_pair(size)
        row: dict[str, Any] = {"size": size}
        times: dict[str, list[float]] = {name: [] for name in SCALING_METHODS}
        rounds = TIMING_ROUNDS if size <= SCALING_REPEAT_UP_TO else 1
        for _ in range(rounds):  # every method once per round, so each sees the same load
            for name, overrides in SCALING_METHODS.items():
                if row.get(name, {}).get("error"):
                    continue
                started = time.perf_counter()
                try:
                    metrics = jacreg.register(ref, mat, overrides, ground_truth=truth).metrics
                except Exception as exc:  # noqa: BLE001 - e.g. SimpleITK missing
                    row[name] = {"error": f"{type(exc).__name__}: {exc}"}
                    continue
                times[name].append(time.perf_counter() - started)
                row[name] = {"wall_time_s": float(np.median(times[name])),
                             "wall_times_s": list(times[name]), "rounds": len(times[name]),
                             "epe_ratio": metrics.get("epe_ratio"),
                             "iterations": metrics.get("iterations")}
                log(f"scaling {size} px {name}: {times[name][-1]:.2f} s, "
                    f"EPE ratio {_fmt(row[name]['epe_ratio'])}")
        row["bytes_per_node"] = _peak_bytes_per_node(ref, mat)
        rows.append(row)
    return rows


def _command_seconds(arguments: list[str], env: dict[str, str] | None = None) -> float:
    """Wall time of one command in a fresh process (it must succeed)."""
    started = time.perf_counter()
    subprocess.run(arguments, check=True, capture_output=True, cwd=ROOT,
                   env={**os.environ, **(env or {})})
    return time.perf_counter() - started


def whole_command(size: int) -> dict[str, Any]:
    """``jacreg run`` at ``size`` px (defaults, all pictures and the report) vs the demons.

    The same command with ``--set method=simpleitk-demons``: the fair comparison of
    what a user waits for, start-up, reading, writing and pictures included.
    """
    jacreg_bin = str(Path(sys.executable).with_name("jacreg"))
    ref, mat, truth = scaling_pair(size)
    times = {}
    with tempfile.TemporaryDirectory(prefix="jacreg-bench-") as tmp:
        folder = Path(tmp)
        cv2.imwrite(str(folder / "reference.png"), ref)
        cv2.imwrite(str(folder / "matching.png"), mat)
        np.save(folder / "field.npy", truth)
        (folder / "run.yaml").write_text(
            "reference: reference.png\nmatching: matching.png\nground_truth: field.npy\n",
            encoding="utf-8")
        rounds: dict[str, list[float]] = {}
        for round_ in range(TIMING_ROUNDS):  # the two commands in turn, each round
            for name, extra in (("jacreg default", []),
                                ("simpleitk-demons", ["--set", "method=simpleitk-demons"])):
                command = [jacreg_bin, "run", str(folder / "run.yaml"), "-o",
                           str(folder / f"{name.replace(' ', '-')}-{round_}"), "-q", *extra]
                rounds.setdefault(name, []).append(_command_seconds(command))
                log(f"whole command {size} px {name}: {rounds[name][-1]:.2f} s")
        times = {name: float(np.median(values)) for name, values in rounds.items()}
    return {"size": size, "times": times, "rounds": rounds}


def startup_times() -> dict[str, float]:
    """Fresh-process times: ``import jacreg``; a small kernel run cold (compiling) and warm.

    The kernel run registers a 512 px pair (the kernels' meshes start at
    :data:`jacreg.core.kernels.MIN_NODES`) with ``JACREG_KERNELS=1`` and one
    iteration per cycle; cold uses an empty ``NUMBA_CACHE_DIR`` (every kernel it
    uses is compiled), warm the same folder again (loaded from the cache); and the
    loading alone (:func:`_kernel_loading_seconds`).
    """
    python = sys.executable
    run = ("import numpy as np, jacreg; y, x = np.mgrid[0:512, 0:512]; "
           "a = np.exp(-((x - 240.0) ** 2 + (y - 256.0) ** 2) / 8000.0); "
           "b = np.exp(-((x - 248.0) ** 2 + (y - 256.0) ** 2) / 8000.0); "
           "jacreg.register(a, b, {'stop.max_iterations': 1, 'multiscale.downsample': False})")
    figures = {"import jacreg": _command_seconds([python, "-c", "import jacreg"])}
    figures["numpy-path run"] = _command_seconds([python, "-c", run], {"JACREG_KERNELS": "0"})
    with tempfile.TemporaryDirectory(prefix="jacreg-numba-") as cache:
        env = {"JACREG_KERNELS": "1", "NUMBA_CACHE_DIR": cache}
        figures["kernel run, cold"] = _command_seconds([python, "-c", run], env)
        figures["kernel run, warm"] = _command_seconds([python, "-c", run], env)
        figures["kernel loading, warm"] = _kernel_loading_seconds(run, env)
    for name, value in figures.items():
        log(f"start-up {name}: {value:.2f} s")
    return figures


def _kernel_loading_seconds(run: str, env: dict[str, str]) -> float:
    """What loading the cached kernels costs a fresh process: its first run minus its second.

    Both runs are the same registration in one process (``run`` after its first
    statement, the imports, which happen before the clock starts: the bench times
    ``import jacreg`` on its own), the cache warm: the first also imports numba and loads
    every kernel it calls from the cache, the second finds them loaded, so the
    difference is the loading alone, whatever the kernels save.
    """
    imports, registration = run.split("; ", 1)
    timed = (f"{imports}; import time; t0 = time.perf_counter(); {registration}; "
             f"t1 = time.perf_counter(); {registration}; t2 = time.perf_counter(); "
             "print((t1 - t0) - (t2 - t1))")
    done = subprocess.run([sys.executable, "-c", timed], check=True, capture_output=True,
                          text=True, cwd=ROOT, env={**os.environ, **env})
    return max(0.0, float(done.stdout.strip().splitlines()[-1]))


def scaling_section(data: dict[str, Any]) -> list[str]:
    """The scaling, whole-command and start-up tables of ``results.md``."""
    rows = data.get("scaling")
    if not rows:
        return []
    lines = ["### Scaling with the image size", "",
             f"Generated pairs (`scaling_pair` in this script, never stored): matplotlib's "
             f"sample photograph resized to each size, under the elastic field of "
             f"`samples/make_samples.py` (maximum {100 * 2.0 / 32:.2f} % of the side) and a "
             f"rotation of {SCALING_ANGLE:g} degrees. Each method with its defaults, one after "
             "the other in this process (all cores to each); wall time of `jacreg.register`, "
             f"the median of {TIMING_ROUNDS} rounds (each method once per round) up to "
             f"{SCALING_REPEAT_UP_TO} px, one round above. "
             "Memory: tracemalloc's peak (numpy buffers and Python objects allocated during "
             f"the call, OpenCV's scratch excepted) of a default run capped at "
             f"{SCALING_MEMORY_CAP} iterations per cycle, per node.", ""]
    header = ["size", *[f"{name} s (EPE ratio)" for name in SCALING_METHODS],
              "jacreg peak B/node"]

    def cell(entry: dict[str, Any]) -> str:
        if entry.get("error"):
            return "error"
        return f"{entry['wall_time_s']:.2f} ({_fmt(entry['epe_ratio'])})"

    lines += table(header, [[f"{r['size']} px", *[cell(r[name]) for name in SCALING_METHODS],
                             f"{r['bytes_per_node']:.0f}"] for r in rows])
    command = data.get("whole_command")
    if command:
        lines += ["", f"### The whole `jacreg run` command ({command['size']} px)", "",
                  "A fresh process per command (start-up, reading, the run, every picture and "
                  "the report), the scaling pair of that size; the second row is the same "
                  "command with `--set method=simpleitk-demons`. The two commands in turn, "
                  f"{TIMING_ROUNDS} rounds: the median and each round's time.", ""]
        rounds = command.get("rounds", {})
        lines += table(["command", "wall s (median)", "rounds s"],
                       [[name, f"{value:.2f}",
                         " / ".join(f"{t:.2f}" for t in rounds.get(name, [value]))]
                        for name, value in command["times"].items()])
    startup = data.get("startup")
    if startup:
        lines += ["", "### Start-up", "",
                  "Fresh processes: the import alone; a 512 px run of one iteration per cycle "
                  "on the numpy path; the same with `JACREG_KERNELS=1`, cold (an empty "
                  "`NUMBA_CACHE_DIR`: compilation included) and warm (the cache filled); "
                  "kernel loading is a warm process's first kernel run minus its second, "
                  "in that process.", ""]
        lines += table(["process", "wall s"],
                       [[name, f"{value:.2f}"] for name, value in startup.items()])
    return lines + [""]


def run_scaling_section(settings: Settings, quick: bool) -> dict[str, Any]:
    """Everything :func:`scaling_section` shows."""
    return {"scaling": run_scaling(settings.scaling_sizes),
            "whole_command": whole_command(64 if quick else 256),
            "startup": startup_times()}


# ---------------------------------------------------------------------------
# targets


@dataclasses.dataclass(frozen=True)
class Target:
    """A figure of the speed section with its threshold; ``measure`` returns None if absent."""

    name: str
    threshold: str
    measure: Callable[[dict[str, Any]], tuple[float, str] | None]
    met: Callable[[float], bool]


def _rate(mode: str, size: int):
    def measure(data):
        row = _speed_row(data, mode, size)
        if row is None:
            return None
        value = row["node_updates_per_s"]
        return value, f"{value / 1e6:.2f} M/s"
    return measure


def _linearity(mode: str, small: int, large: int):
    def measure(data):
        lo, hi = _speed_row(data, mode, small), _speed_row(data, mode, large)
        if lo is None or hi is None:
            return None
        ratio = hi["per_iteration_s"] / lo["per_iteration_s"]
        return ratio, f"{ratio:.1f}x for {(large / small) ** 2:.0f}x the pixels"
    return measure


def _compare(data):
    times = {r["variant"]: r.get("wall_time_s") for r in data["compare"] if not r.get("error")}
    if data["compare_size"] != 256 or len(times) < 2:
        return None
    ratio = times["default"] / times["simpleitk-demons"]
    return ratio, (f"{times['default']:.1f} s vs {times['simpleitk-demons']:.1f} s "
                   f"({ratio:.1f}x)")


def _memory(data):
    probe = data["memory"]
    if probe is None or probe["size"] != 1024:
        return None
    return probe["bytes_per_node"], f"{probe['bytes_per_node']:.0f} B/node"


def _speed_row(data, mode, size):
    return next((r for r in data["speed"] if r["mode"] == mode and r["size"] == size), None)


def _decomposition(data):
    cost = data.get("decomposition")
    if not cost:
        return None
    extra = cost["decomposition_s"] + cost["step_local_s"] - cost["step_global_s"]
    ratio = extra / cost["step_global_s"]
    return ratio, (f"{1e3 * extra:.1f} ms vs {1e3 * cost['step_global_s']:.1f} ms "
                   f"({ratio:.2f}x)")


def _scaling_row(data, size):
    return next((r for r in data.get("scaling") or [] if r["size"] == size), None)


def _versus_demons(size: int):
    def measure(data):
        row = _scaling_row(data, size)
        if row is None or row["jacreg default"].get("error") or \
                row["simpleitk-demons"].get("error"):
            return None
        ours, theirs = row["jacreg default"]["wall_time_s"], row["simpleitk-demons"]["wall_time_s"]
        return ours / theirs, f"{ours:.1f} s vs {theirs:.1f} s ({ours / theirs:.1f}x)"
    return measure


def _accuracy_kept(size: int, base: int = 256):
    def measure(data):
        row, first = _scaling_row(data, size), _scaling_row(data, base)
        if row is None or first is None or row["jacreg default"].get("error") or \
                first["jacreg default"].get("error"):
            return None
        value, start = row["jacreg default"]["epe_ratio"], first["jacreg default"]["epe_ratio"]
        return value - start, f"{value:.3f} vs {start:.3f} at {base} px"
    return measure


def _scaling_memory(data):
    row = _scaling_row(data, 2048)
    if row is None:
        return None
    return row["bytes_per_node"], f"{row['bytes_per_node']:.0f} B/node (tracemalloc)"


def _whole_command(data):
    entry = data.get("whole_command")
    if not entry or entry.get("size") != 256:
        return None
    ours, theirs = entry["times"]["jacreg default"], entry["times"]["simpleitk-demons"]
    return ours / theirs, f"{ours:.1f} s vs {theirs:.1f} s ({ours / theirs:.1f}x)"


def _warm_startup(data):
    """A default run's start-up: the import, plus kernel loading where the kernels are on.

    Kernel loading is a warm process's first kernel run minus its second; with the
    kernels off by default (:data:`jacreg.core.kernels.ENABLED_BY_DEFAULT`) a default
    run loads none, and the opt-in figure is stated beside it.
    """
    times = data.get("startup")
    if not times or "kernel loading, warm" not in times:
        return None
    loading = times["kernel loading, warm"]
    imported = times["import jacreg"]
    if ENABLED_BY_DEFAULT:
        value = imported + loading
        return value, (f"{value:.2f} s (import {imported:.2f} s + kernel loading "
                       f"{loading:.2f} s; cold run {times['kernel run, cold']:.1f} s)")
    return imported, (f"{imported:.2f} s (import; the kernels are off by default: with "
                      f"JACREG_KERNELS=1 +{loading:.2f} s loading, "
                      f"{times['kernel run, cold']:.1f} s for a cold run)")


#: The thresholds are issue 13's (node-updates, demons' time at every size, start-up) and
#: issue 5's (linearity, memory, decomposition).
TARGETS = [
    Target("global node-updates/s at 512 px", ">= 40 M/s", _rate("global", 512),
           lambda v: v >= 40e6),
    Target("local-non-rigid node-updates/s at 512 px", ">= 25 M/s",
           _rate("local-non-rigid", 512), lambda v: v >= 25e6),
    *[Target(f"{m} per-iteration time 1024 px / 256 px", "<= 20x", _linearity(m, 256, 1024),
             lambda v: v <= 20.0) for m in MODES],
    Target("default full run vs SimpleITK demons at 256 px (wall time)", "<= 1x", _compare,
           lambda v: v <= 1.0),
    Target("peak memory of a default run at 1024 px", "<= 300 B/node", _memory,
           lambda v: v <= 300.0),
    Target("decomposition (+ boundary nodes) per iteration vs the step, 256 px", "<= 1x",
           _decomposition, lambda v: v <= 1.0),
    *[Target(f"default run vs SimpleITK demons, scaling pair {z} px (wall time)", "<= 1x",
             _versus_demons(z), lambda v: v <= 1.0) for z in (256, 512, 1024, 2048)],
    *[Target(f"EPE ratio of the default run at {z} px vs 256 px (scaling pairs)", "no worse",
             _accuracy_kept(z), lambda v: v <= 0.0) for z in (512, 1024, 2048)],
    Target("peak memory of a default run at 2048 px (scaling pair)", "<= 300 B/node",
           _scaling_memory, lambda v: v <= 300.0),
    Target("whole `jacreg run` command vs the demons command, 256 px (wall time)", "<= 1x",
           _whole_command, lambda v: v <= 1.0),
    Target("warm start-up overhead (import plus kernel loading)", "< 1 s", _warm_startup,
           lambda v: v < 1.0),
]


def evaluate_targets(data: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """``(target, threshold, measured, MET / NOT MET / n/a)`` for every target."""
    out = []
    for target in TARGETS:
        found = target.measure(data)
        if found is None:
            out.append((target.name, target.threshold, "not measured", "n/a"))
            continue
        value, shown = found
        out.append((target.name, target.threshold, shown,
                    "MET" if target.met(value) else "NOT MET"))
    return out


# ---------------------------------------------------------------------------
# report


def log(message: str) -> None:
    """Progress on stderr."""
    print(f"bench: {message}", file=sys.stderr, flush=True)


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "–"
    if isinstance(value, float | np.floating):
        return f"{value:.{digits}f}"
    return str(value)


def table(header: list[str], rows: list[list[Any]]) -> list[str]:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def command_line() -> str:
    """The command that made this report, as typed from the repository root."""
    exe = Path(sys.executable)
    try:
        exe = exe.relative_to(Path.cwd())
    except ValueError:
        pass
    script = os.path.relpath(Path(sys.argv[0]).resolve(), Path.cwd())
    cmd = shlex.join([str(exe), script, *sys.argv[1:]])
    return f"make bench  (runs `{cmd}`)" if os.environ.get("MAKELEVEL") else cmd


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _commit() -> str:
    try:
        done = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=ROOT, check=True)
        return done.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine() -> list[tuple[str, str]]:
    """What the figures were measured on."""
    try:
        import SimpleITK as sitk

        sitk_version = sitk.Version_VersionString()
    except ImportError:
        sitk_version = "not installed"
    import scipy

    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return [
        ("platform", platform.platform()),
        ("CPU", f"{_cpu_model()} ({os.cpu_count()} logical CPUs, {usable} usable)"),
        ("Python", platform.python_version()),
        ("numpy / scipy", f"{np.__version__} / {scipy.__version__}"),
        ("OpenCV", f"{cv2.__version__} ({cv2.getNumThreads()} threads)"),
        ("SimpleITK", sitk_version),
        ("jacreg", f"{jacreg.__version__} (commit {_commit()}; uncommitted edits not tracked)"),
        ("load average at start", _load()),
    ]


def _load() -> str:
    """1/5/15-minute load averages: other work on the machine slows every figure."""
    try:
        return " / ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def quality_section(data: dict[str, Any]) -> list[str]:
    """The quality tables of ``results.md``."""
    s: Settings = data["settings"]
    sizes = s.quality_sizes
    cap = ("none" if s.quality_cap is None else
           f"`stop.max_iterations: {s.quality_cap}` per cycle for the Jacobian variants that "
           "do not set it (the default is 500)")
    lines = ["## 1. Quality on the ground-truth samples", "",
             f"{len(data['entries'])} pairs of `samples/manifest.json` (sizes "
             f"{', '.join(map(str, sizes))} px; pairs "
             f"{', '.join(sorted({e['pair'] for e in data['entries']}))}) x {len(VARIANTS)} "
             f"variants, in a pool of {data['jobs']} worker processes with one OpenCV / "
             f"SimpleITK thread each. Iteration cap: {cap}. EPE is the mean end-point error "
             "(px) over the interior (10 % border left out); the EPE ratio divides it by the "
             "identity's EPE (1 = no better than not moving, 0 = exact). NCC is measured "
             "between the reference and the carried matching image. Per-run rows: "
             f"`{data['csv_name']}`.", "", "Variants (overrides of `jacreg.register`):", ""]
    lines += table(["variant", "overrides"],
                   [[n, f"`{json.dumps(o)}`"] for n, o in VARIANTS.items()])
    for key, title, _ in SUMMARIES:
        summary = data.get(key) or []
        if summary and any(item["runs"] for item in summary):
            lines += ["", f"### Summary per variant, {title}", ""]
            lines += summary_table(summary, sizes)
            lines += ["", *verdict(summary), ""]
    lines += ["### EPE ratio per sample", "", "Lowest of each row in bold.", ""]
    lines += per_sample_matrix(data["rows"], data["entries"])
    lines += ["", "<details><summary>Every run</summary>", ""]
    return _rest_of_quality(lines, data)


def summary_table(summary: list[dict[str, Any]], sizes: tuple[int, ...]) -> list[str]:
    """The per-variant summary as Markdown table lines."""
    header = ["variant", "runs", "mean EPE px", "mean EPE ratio",
              *[f"ratio {z} px" for z in sizes], "mean NCC after", "max fold fraction",
              "mean wall s", "runs at cap"]
    rows = []
    for item in summary:
        if not item["runs"]:
            rows.append([item["variant"], f"0 ({item['errors']} errors)"] + ["–"] *
                        (len(header) - 2))
            continue
        runs = f"{item['runs']}" + (f" ({item['errors']} errors)" if item["errors"] else "")
        rows.append([item["variant"], runs, _fmt(item["epe_mean"]), _fmt(item["epe_ratio"]),
                     *[_fmt(item[f"ratio_{z}"]) for z in sizes], _fmt(item["ncc_after"]),
                     _fmt(item["fold_max"], 4), _fmt(item["wall_mean"], 2), item["capped"]])
    return table(header, rows)


def _rest_of_quality(lines: list[str], data: dict[str, Any]) -> list[str]:
    """The quality section after the per-sample matrix (every run, folded)."""
    lines += table(["variant", "sample", "EPE px", "EPE ratio", "NCC after", "fold fraction",
                    "iterations", "wall s"],
                   [[r["variant"], f"{r['size']}/{r['pair']}", _fmt(r["epe_mean"]),
                     _fmt(r["epe_ratio"]), _fmt(r["ncc_after"]), _fmt(r["fold_fraction"], 4),
                     _fmt(r["iterations"]), _fmt(r["wall_time_s"], 2)] for r in data["rows"]])
    lines += ["", "</details>", ""]
    errors = [r for r in data["rows"] if r["error"]]
    if errors:
        lines += ["Failed runs:", ""] + [f"- {r['variant']} {r['size']}/{r['pair']}: "
                                         f"{r['error']}" for r in errors] + [""]
    return lines


def per_sample_matrix(rows: list[dict], entries: list[dict]) -> list[str]:
    """Rows = samples, columns = variants, cells = EPE ratio (best in bold)."""
    index = {(r["variant"], r["size"], r["pair"]): r["epe_ratio"] for r in rows}
    body = []
    for e in sorted(entries, key=lambda e: (e["size"], e["pair"])):
        values = [index.get((v, e["size"], e["pair"])) for v in VARIANTS]
        finite = [v for v in values if v is not None]
        best = min(finite) if finite else None
        cells = [f"**{_fmt(v)}**" if v is not None and v == best else _fmt(v) for v in values]
        body.append([f"{e['size']}/{e['pair']}", *cells])
    return table(["sample", *VARIANTS], body)


def speed_section(data: dict[str, Any]) -> list[str]:
    """The speed, comparison, memory and target tables of ``results.md``."""
    s: Settings = data["settings"]
    sizes = s.speed_sizes
    sources = ", ".join(f"{z} px: {src}" for z, src in data["sources"].items())
    over = ", ".join(f"`{k}: {json.dumps(v)}`" for k, v in SPEED_OVERRIDES.items())
    lines = ["## 2. Speed", "",
             f"Pair `{SPEED_PAIR}` ({sources}), default settings with {over} and "
             f"`stop.max_iterations: {s.speed_iterations}`, so every run does exactly "
             f"{s.speed_iterations} iterations of one cycle. Runs one at a time in this "
             "process (all cores available to OpenCV); every size repeated 3 times, the "
             "fastest kept. Time is `optimize_time_s` (the cycle loop, including the "
             "per-iteration figures of `sad.csv`); node-updates/s = nodes x iterations / "
             "that time.", "", "### Time per iteration (ms)", ""]
    def grid(key, fmt):
        return [[m, *[fmt(r[key]) if (r := _speed_row(data, m, z)) else "–" for z in sizes]]
                for m in MODES]
    lines += table(["mode", *[f"{z} px" for z in sizes]],
                   grid("per_iteration_s", lambda v: f"{1e3 * v:.1f}"))
    lines += ["", "### Node-updates per second (millions)", ""]
    lines += table(["mode", *[f"{z} px" for z in sizes]],
                   grid("node_updates_per_s", lambda v: f"{v / 1e6:.2f}"))
    lines += ["", f"### Full default run beside SimpleITK demons ({data['compare_size']} px, "
              f"`{SPEED_PAIR}`)", "",
              "Wall time of `jacreg.register` with no overrides (the whole multi-scale "
              "schedule, no iteration cap), with `multiscale.downsample: false` (every "
              "cycle at full size) and with `method: simpleitk-demons`.", ""]
    lines += table(["run", "wall s", "iterations", "EPE ratio"],
                   [[r["variant"], _fmt(r.get("wall_time_s"), 2), _fmt(r.get("iterations")),
                     _fmt(r.get("epe_ratio"))] if not r.get("error") else
                    [r["variant"], r["error"], "–", "–"] for r in data["compare"]])
    lines += ["", "### Time per run beside the baselines", "",
              f"Wall time of one whole `jacreg.register` call on `{SPEED_PAIR}` (defaults, "
              "full multi-scale schedule) and of each baseline.", ""]
    per_run = data.get("per_run", [])
    run_sizes = sorted({r["size"] for r in per_run})
    names = list(dict.fromkeys(r["variant"] for r in per_run))
    cell = {(r["size"], r["variant"]): r for r in per_run}
    lines += table(["run", *[f"{z} px: s (EPE ratio)" for z in run_sizes]],
                   [[name, *[(f"{cell[(z, name)]['wall_time_s']:.2f} "
                              f"({_fmt(cell[(z, name)]['epe_ratio'])})")
                             if not cell[(z, name)].get("error") else "error"
                             for z in run_sizes]] for name in names])
    cost = data.get("decomposition")
    if cost:
        lines += ["", f"### Nullset decomposition vs optimization step ({cost['size']} px)", "",
                  "Best of 10 on the phantom pair, thesis settings, blur 2 "
                  "(`decomposition_cost` in this script). The decomposition is what "
                  "local-non-rigid mode recomputes every iteration: sign classes, crossed "
                  "connections and region labels.", ""]
        lines += table(["part", "ms"], [
            ["decomposition (classes, crossings, regions)", f"{1e3 * cost['decomposition_s']:.1f}"],
            ["crossing points (for the pictures only)", f"{1e3 * cost['crossing_points_s']:.1f}"],
            ["optimization step, global", f"{1e3 * cost['step_global_s']:.1f}"],
            ["optimization step, local (with boundary nodes)",
             f"{1e3 * cost['step_local_s']:.1f}"],
        ])
    lines += ["", *memory_lines(data["memory"]), "", *scaling_section(data), "### Targets", ""]
    lines += table(["target", "threshold", "measured", "verdict"],
                   [list(t) for t in data["targets"]])
    return lines + [""]


def memory_lines(probe: dict[str, Any] | None) -> list[str]:
    """The memory paragraph of ``results.md``."""
    if probe is None:
        return ["### Peak memory", "", "Not measured."]
    return [f"### Peak memory ({probe['size']} px default run)", "",
            "Peak resident set (everything the process holds: numpy, OpenCV, Python) of one "
            "`jacreg.register` call in a fresh subprocess that had imported jacreg and loaded "
            f"the pair from .npy files, measured as {probe['how']}. Images: "
            f"{probe['source']}. Overrides "
            f"`{json.dumps(probe['overrides'])}` (per cycle; the peak does not grow with the "
            f"iteration count): {probe['iterations']} iterations in "
            f"{probe['wall_time_s']:.1f} s.", "",
            *table(["nodes", "baseline RSS MB", "peak RSS MB", "bytes per node"],
                   [[probe["nodes"], f"{probe['baseline_rss'] / 2**20:.1f}",
                     f"{probe['peak_rss'] / 2**20:.1f}", f"{probe['bytes_per_node']:.0f}"]])]


def report(data: dict[str, Any]) -> str:
    """The whole of ``results.md``."""
    head = ["# jacreg benchmarks", "",
            f"Made by `{data['command']}` on {data['date']} in {data['elapsed'] / 60:.1f} min"
            + (" (**--quick smoke run: reduced sizes and iterations**)." if data["quick"]
               else "."), "", "How to read this file: `docs/benchmarks.md`.", "",
            "## Machine", ""]
    head += table(["", ""], [list(item) for item in data["machine"]]
                  + [["load average at end", data["load_end"]]])
    return "\n".join([*head, "", *quality_section(data), *noisy_section(data),
                      *speed_section(data)])


def write_csv(path: Path, rows: list[dict]) -> None:
    """The per-run quality rows."""
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=QUALITY_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


# ---------------------------------------------------------------------------
# main


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: 32 px samples, small speed sizes, few iterations")
    parser.add_argument("--out", type=Path, default=None,
                        help="report path (default benchmarks/results.md; with --quick "
                             "out/bench-quick/results.md)")
    parser.add_argument("--csv", type=Path, default=None,
                        help="per-run quality rows (default quality.csv beside --out)")
    parser.add_argument("--jobs", type=int, default=2, help="quality worker processes")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, metavar="PX",
                        help="sample sizes of the quality table (default: all of the "
                             "manifest, 32 64 128 256; the 256 px pairs take ~2/3 of the time)")
    parser.add_argument("--scaling-only", action="store_true",
                        help="only the scaling, whole-command and start-up tables (default "
                             "report out/bench-scaling/results.md)")
    parser.add_argument("--memory-probe", nargs=2, metavar=("FOLDER", "OVERRIDES"),
                        help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.memory_probe:
        _probe_child(Path(args.memory_probe[0]), args.memory_probe[1])
        return
    settings = QUICK if args.quick else FULL
    if args.scaling_only:
        _scaling_only(settings, args)
        return
    if args.sizes:
        settings = dataclasses.replace(settings, quality_sizes=tuple(sorted(set(args.sizes))))
    default_out = ROOT / ("out/bench-quick" if args.quick else "benchmarks") / "results.md"
    out = args.out or default_out
    csv_path = args.csv or out.with_name("quality.csv")
    out.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    data: dict[str, Any] = {"settings": settings, "quick": args.quick, "jobs": args.jobs,
                            "command": command_line(), "machine": machine(),
                            "csv_name": os.path.relpath(csv_path, out.parent)}
    data["date"] = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    data["entries"] = manifest(settings.quality_sizes)
    log(f"quality: {len(data['entries'])} samples x {len(VARIANTS)} variants")
    data["rows"] = run_quality(data["entries"], settings.quality_cap, args.jobs)
    for key, _, wanted in SUMMARIES:
        chosen = {(e["size"], e["pair"]) for e in data["entries"] if wanted(e)}
        data[key] = summarise([r for r in data["rows"] if (r["size"], r["pair"]) in chosen],
                              settings.quality_sizes)
    write_csv(csv_path, data["rows"])
    data["noisy_rows"] = run_noisy(data["entries"], args.jobs, settings.quality_cap)
    data["noisy_summary"] = noisy_pairs.summary(data["noisy_rows"], settings.quality_sizes)
    data["speed"], data["sources"] = run_speed(settings)
    data["compare_size"] = settings.compare_size
    data["compare"] = compare_with_demons(settings.compare_size)
    data["per_run"] = time_per_run((32, 128, 256) if not args.quick else (32,))
    data["decomposition"] = decomposition_cost(256 if not args.quick else 64)
    data["memory"] = run_memory(settings)
    data.update(run_scaling_section(settings, args.quick))
    data["targets"] = evaluate_targets(data)
    data["elapsed"] = time.perf_counter() - started
    data["load_end"] = _load()
    out.write_text(report(data), encoding="utf-8")
    print("\n".join(table(["target", "threshold", "measured", "verdict"],
                          [list(t) for t in data["targets"]])))
    log(f"wrote {out} and {csv_path} in {data['elapsed'] / 60:.1f} min")


def _scaling_only(settings: Settings, args: argparse.Namespace) -> None:
    """``--scaling-only``: the scaling section alone, written to its own report."""
    out = args.out or ROOT / "out/bench-scaling/results.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    data = run_scaling_section(settings, args.quick)
    elapsed = time.perf_counter() - started
    head = [f"# jacreg scaling (`{command_line()}`, {elapsed / 60:.1f} min, load average "
            f"at end {_load()})", ""]
    out.write_text("\n".join([*head, *scaling_section(data)]), encoding="utf-8")
    log(f"wrote {out} in {elapsed / 60:.1f} min")


if __name__ == "__main__":
    main()
