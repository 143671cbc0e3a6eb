"""``jacreg run``: one experiment from a config file to a complete output folder."""

from __future__ import annotations

import logging
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from ._version import __version__
from .config import RunConfig, config_changes, load_config
from .errors import ConfigError, JacregWarning
from .io import read_field, read_mask, read_pair
from .methods import register
from .outputs import staged_folder
from .report.folder import write_result
from .report.worker import start_workers, worker_count
from .result import Registration
from .sizing import warn_if_slow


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


def load_masks(config: RunConfig, shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """The config's ``reference_mask`` and ``matching_mask`` (those set), as bool arrays."""
    return {key: read_mask(getattr(config, key), shape, key.replace("_", " "),
                           f"the {key.split('_')[0]} image")
            for key in ("reference_mask", "matching_mask") if getattr(config, key)}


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
    picture_worker: bool = False,
) -> tuple[Path, Registration]:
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
        Replace an existing run folder jacreg wrote (only once the new one is complete);
        see :mod:`jacreg.outputs` for the folders that are never replaced.
    progress : bool
        Show a progress bar on stderr.
    picture_worker : bool
        Draw the pictures in a worker process started before the registration
        (:mod:`jacreg.report.worker`; what ``jacreg run`` does for images of 128 x 128
        to 2048 x 2048 px when a core is free). Off by default: the library starts no
        process of its own.

    Returns
    -------
    (Path, Registration)
    """
    inputs: list[str | Path] = []  # never inside the output folder
    if isinstance(config, RunConfig):
        config_path = Path("config.yaml")
    else:
        config_path = Path(config)
        config = load_config(config_path, overrides)
        inputs.append(config_path)
    folder = Path(output) if output is not None else default_output(config_path, config)
    reference, matching, truth = load_inputs(config)
    masks = load_masks(config, reference.shape)
    warn_if_slow(reference.shape, config)
    inputs += [p for p in (config.reference, config.matching, config.ground_truth,
                           config.reference_mask, config.matching_mask) if p]
    with staged_folder(folder, force=force, inputs=inputs) as staging:
        log, handler = _logger(staging / "run.log")
        # started first, so that they import matplotlib while the registration runs
        wanted = worker_count(reference.shape, config.output.pictures) if picture_worker else 0
        workers = start_workers(wanted)
        if len(workers) < wanted:
            log.info("the picture worker could not be started: pictures drawn in this process")
        try:
            log.info("jacreg %s on Python %s (%s)", __version__, platform.python_version(),
                     platform.machine())
            log.info("config %s -> %s", config_path, folder)
            log.info("images %s and %s, %dx%d", config.reference, config.matching,
                     reference.shape[1], reference.shape[0])
            started = time.perf_counter()
            result = register(reference, matching, config, ground_truth=truth, progress=progress,
                              **masks)
            _log_choices(log, result)
            for index, cycle in enumerate(result.cycles):
                size = (f" on a mesh downsampled by {cycle.downsample}"
                        if cycle.downsample > 1 else "")
                log.info("cycle %d: blur %d%s, %d iterations, stopped by %s", index, cycle.blur,
                         size, cycle.iterations, cycle.stop_reason)
            write_result(staging, result, log, workers)
            log.info("done in %.2f s", time.perf_counter() - started)
            if config.output.report and config.output.pictures != "none":
                # last, and never at the cost of the numbers; a page of no pictures is none
                _write_report(staging, folder.name, log)
        finally:
            for worker in workers:  # before the staging folder may be removed
                worker.stop()
            log.removeHandler(handler)
            handler.close()
    return folder, result


def _log_choices(log: logging.Logger, result: Registration) -> None:
    """What the config's ``auto`` settings chose for this pair (``config_used.yaml`` has it all)."""
    given = result.config
    used = result.config_used or given
    if given.optimize.similarity == "auto" and result.similarity_used is not None:
        # the similarity's own keys and blur count (the kept pre-alignment has its line)
        changes = [line for line in config_changes(given, used)
                   if not line.startswith("prealign:")]
        mismatch = result.intensity_mismatch
        contrast = "one contrast" if result.similarity_used == "ssd" else "two contrasts"
        figure = f" (intensity mismatch {mismatch:.3f})" if mismatch is not None else ""
        log.info("similarity auto: %s%s; ran with %s", contrast, figure, "; ".join(changes))
    mapped = (" (estimated on the matching image mapped to the reference's contrast)"
              if result.prealign_contrast_mapped else "")
    # what auto kept, and an explicit model too when it was estimated on the mapped image
    if result.prealign_kept is not None and (given.prealign == "auto" or mapped):
        log.info("prealign %s: kept %s%s", given.prealign, result.prealign_kept, mapped)


def _write_report(staging: Path, name: str, log: logging.Logger) -> None:
    """``report.html`` into the finished run folder; a failure is logged and warned, not raised."""
    from .report.run_page import try_write_run_report

    problem = try_write_run_report(staging, name=name)
    if problem is not None:
        log.warning("%s", problem)
        warnings.warn(problem, JacregWarning, stacklevel=3)
