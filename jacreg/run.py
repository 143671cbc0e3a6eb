"""``jacreg run``: one experiment from a config file to a complete output folder."""

from __future__ import annotations

import csv
import logging
import platform
import time
from pathlib import Path

import numpy as np

from . import __version__
from .config import RunConfig, dump_yaml, load_config
from .errors import ConfigError
from .io import read_field, read_pair, staged_folder, write_json, write_png
from .nullset import crossing_points, label_regions, sign_classes
from .plots import (
    checkerboard,
    difference_image,
    plot_curves,
    plot_grid,
    plot_regions,
    plot_sign_classes,
    write_snapshots,
)
from .schedule import RegistrationResult, register

HISTORY_COLUMNS = (
    "cycle", "blur", "iteration", "total_iteration", "sad", "md", "mad", "cost",
    "mean_step", "regions", "crossings", "downsample",
)


def default_output(config_path: Path, config: RunConfig) -> Path:
    """``output.folder`` of the config, else ``out/<config file stem>``."""
    if config.output.folder:
        return Path(config.output.folder)
    return Path("out") / config_path.stem


def load_inputs(config: RunConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read the config's images (and ground truth) with one-line errors."""
    if not config.reference or not config.matching:
        missing = "reference" if not config.reference else "matching"
        raise ConfigError(f"config key '{missing}' is required (an image path)")
    reference, matching = read_pair(config.reference, config.matching)
    truth = read_field(config.ground_truth, reference.shape) if config.ground_truth else None
    return reference, matching, truth


def write_history(path: Path, history: list[dict]) -> None:
    """``sad.csv``: one row per iteration of every cycle."""
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=HISTORY_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(history)


def write_nodes(path: Path, result: RegistrationResult) -> None:
    """``nodes.npz``: positions, the dense field, and the decomposition per cycle end."""
    labels = [label_regions(classes)[0] for classes in result.cycle_classes]
    crossings = result.cycle_crossings
    owners = [np.full(len(points), index, dtype=np.int32) for index, points in enumerate(crossings)]
    np.savez_compressed(
        path,
        original=result.original.astype(np.float32),
        final=result.final.astype(np.float32),
        field=result.field.astype(np.float32),
        covered=result.rendering.covered,
        cycle_positions=np.stack(result.cycle_positions).astype(np.float32),
        cycle_blur=np.array([c.blur for c in result.cycles], dtype=np.int32),
        region_labels=np.stack(labels) if labels else np.zeros((0,) + result.original.shape[:2]),
        crossings=np.concatenate(crossings).astype(np.float32) if crossings else np.zeros((0, 2)),
        crossings_cycle=np.concatenate(owners) if owners else np.zeros(0, np.int32),
    )


def write_pictures(folder: Path, result: RegistrationResult) -> None:
    """The PNG pictures of a run (see the README's output list)."""
    ref, warped = result.reference, result.warped
    write_png(folder / "warped.png", warped)
    write_png(folder / "reference.png", result.reference_pre)
    write_png(folder / "matching.png", result.matching_pre)
    write_png(folder / "difference.png", difference_image(ref, warped))
    write_png(folder / "checkerboard.png", checkerboard(ref, warped))
    plot_grid(folder / "grid.png", result.reference_pre, result.final)
    plot_curves(folder / "sad.png", result.history)
    if result.decomposition_first is not None:
        near_zero = result.config.optimize.near_zero
        first = result.decomposition_first
        final_classes = sign_classes(result.det_final, near_zero)
        plot_sign_classes(folder / "jacobian.png", [
            ("first iteration", first.positions, first.classes, crossing_points(first)),
            ("last iteration", result.final, final_classes, result.cycle_crossings[-1]),
        ])
        labels, count = label_regions(result.cycle_classes[-1])
        plot_regions(folder / "regions.png", labels, count)
        try:
            from .csp import plot_csp
        except ImportError:  # the continuous scatterplot is optional
            plot_csp = None
        if plot_csp is not None:
            plot_csp(folder / "csp.png", result.reference_pre, result.matching_pre)
    if result.snapshots:
        write_snapshots(folder, result.reference_pre, result.snapshots)


def write_result(folder: Path, result: RegistrationResult, log: logging.Logger) -> None:
    """Write every output file of a run into ``folder`` (which exists)."""
    (folder / "config.yaml").write_text(dump_yaml(result.config), encoding="utf-8")
    write_history(folder / "sad.csv", result.history)
    write_nodes(folder / "nodes.npz", result)
    write_pictures(folder, result)
    write_json(folder / "metrics.json", result.metrics)
    log.info("wrote %s", ", ".join(sorted(p.name for p in folder.iterdir())))


def _logger(path: Path) -> tuple[logging.Logger, logging.Handler]:
    log = logging.getLogger(f"jacreg.run.{id(path)}")
    log.setLevel(logging.INFO)
    log.propagate = False
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    log.addHandler(handler)
    return log, handler


def run_experiment(
    config: RunConfig | str | Path,
    output: str | Path | None = None,
    *,
    overrides: list[str] | None = None,
    force: bool = False,
    progress: bool = True,
) -> tuple[Path, RegistrationResult]:
    """Run one experiment and write its output folder.

    Parameters
    ----------
    config : RunConfig or path
        A resolved config, or a YAML file (relative image paths are relative to it).
    output : path, optional
        Output folder; default ``output.folder`` or ``out/<config stem>``.
    overrides : list of str
        ``key.path=value`` settings applied over the file.
    force : bool
        Replace an existing output folder (only once the new one is complete).
    progress : bool
        Show a progress bar on stderr.

    Returns
    -------
    (Path, RegistrationResult)
    """
    if isinstance(config, RunConfig):
        config_path = Path("config.yaml")
    else:
        config_path = Path(config)
        config = load_config(config_path, overrides)
    folder = Path(output) if output is not None else default_output(config_path, config)
    reference, matching, truth = load_inputs(config)
    with staged_folder(folder, force=force) as staging:
        log, handler = _logger(staging / "run.log")
        try:
            log.info("jacreg %s on Python %s (%s)", __version__, platform.python_version(),
                     platform.machine())
            log.info("config %s -> %s", config_path, folder)
            log.info("images %s and %s, %dx%d", config.reference, config.matching,
                     reference.shape[1], reference.shape[0])
            started = time.perf_counter()
            result = register(reference, matching, config, ground_truth=truth, progress=progress)
            for index, cycle in enumerate(result.cycles):
                size = (f" on a mesh downsampled by {cycle.downsample}"
                        if cycle.downsample > 1 else "")
                log.info("cycle %d: blur %d%s, %d iterations, stopped by %s", index, cycle.blur,
                         size, cycle.iterations, cycle.stop_reason)
            write_result(staging, result, log)
            log.info("done in %.2f s", time.perf_counter() - started)
        finally:
            log.removeHandler(handler)
            handler.close()
    return folder, result
