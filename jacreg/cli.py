"""Command line: ``jacreg run``, ``validate``, ``sweep``, ``batch``, ``export``, ``apply``.

The commands only parse options and call library functions; every error a
user can cause comes out as one line on stderr with exit status 2. ``run``,
``sweep`` and ``batch`` treat SIGTERM (``timeout``, a batch scheduler, ``docker stop``) like
Ctrl-C: the library cleans up, and the command exits with status 143.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path

import click

from ._version import __version__
from .config import dump_yaml, load_config, load_yaml, resolve
from .core.kernels import THREADING_LAYER
from .errors import JacregError, JacregNotice, JacregWarning, UsageError
from .io import check_input_files


def _fail(message: str, code: int) -> None:
    click.echo(f"jacreg: error: {message}", err=True)
    sys.exit(code)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that every cleanup for Ctrl-C runs for it too."""


def _raise_terminated(signum, frame) -> None:
    # a second SIGTERM must not cut the cleanup of the first one short
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Raise :class:`Terminated` on SIGTERM inside the ``with`` body (main thread only)."""
    if threading.current_thread() is not threading.main_thread():  # signals need it
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def reported(interrupted: str):
    """Turn jacreg's exceptions into one line on stderr and an exit status.

    ``interrupted`` is what Ctrl-C (130) or SIGTERM (143) leaves behind, said in the
    command's terms.
    """

    def decorate(func):
        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            try:
                with sigterm_as_interrupt():
                    return func(*args, **kwargs)
            except UsageError as exc:
                _fail(str(exc), 2)
            except JacregError as exc:
                _fail(str(exc), 1)
            except Terminated:
                _fail(f"terminated; {interrupted}", 143)
            except KeyboardInterrupt:
                _fail(f"interrupted; {interrupted}", 130)

        return wrapper

    return decorate


config_argument = click.argument(
    "config", type=click.Path(dir_okay=False, path_type=Path)
)
set_option = click.option(
    "--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
    help="Override a config key, e.g. --set optimize.step=0.25 (repeatable).",
)
output_option = click.option(
    "-o", "--output", type=click.Path(path_type=Path),  # a file: refused in one line by jacreg
    help="Output folder (default: output.folder of the config, else out/<config name>).",
)
force_option = click.option(
    "--force", is_flag=True,
    help="Replace an existing output folder that jacreg wrote and that holds nothing else.",
)
quiet_option = click.option("-q", "--quiet", is_flag=True, help="No progress bar.")


@contextlib.contextmanager
def _warnings_as_lines():
    """Show the library's notices and warnings as one ``jacreg: note:`` / ``warning:`` line.

    The library prints nothing; it emits :class:`JacregNotice` and
    :class:`JacregWarning` through :mod:`warnings`, every time (not once per place).
    """
    with warnings.catch_warnings():
        fallback = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            if issubclass(category, JacregNotice):
                click.echo(f"jacreg: note: {message}", err=True)
            elif issubclass(category, JacregWarning):
                click.echo(f"jacreg: warning: {message}", err=True)
            else:
                fallback(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        warnings.simplefilter("always", JacregNotice)
        warnings.simplefilter("always", JacregWarning)
        yield


@click.group(context_settings={"help_option_names": ["-h", "--help"]}, epilog=(
    "\b\nConfig keys around the method (README, config reference):\n"
    "  prealign: auto         guarded global pre-alignment (none, translation, rigid,\n"
    "                         similarity, affine, auto)\n"
    "  reference_mask: PATH   restrict the registration and the metrics to a mask\n"
    "  matching_mask: PATH    (nonzero = inside)\n"
    "  optimize.similarity    auto (SSD or intensity-free by the pair's contrast),\n"
    "                         ssd, ncc, mi\n"
    "  method                 jacobian, or a baseline: simpleitk-demons,\n"
    "                         simpleitk-bspline, opencv-dis, opencv-farneback"))
@click.version_option(__version__, prog_name="jacreg")
@click.pass_context
def main(ctx: click.Context) -> None:
    """Elastic registration of 2D gray images along the Jacobian nullset."""
    # numba's threading layer for the compiled kernels, before numba loads (the library
    # leaves the choice to the program it runs in: jacreg.core.kernels.THREADING_LAYER)
    os.environ.setdefault("NUMBA_THREADING_LAYER", THREADING_LAYER)
    ctx.with_resource(_warnings_as_lines())


@main.command(short_help="Register CONFIG's pair, or --reference/--matching.")
@click.argument("config", required=False, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--reference", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Reference image, for a run without CONFIG (with --matching).")
@click.option("--matching", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Matching image, for a run without CONFIG (default output out/<its name>).")
@output_option
@set_option
@force_option
@quiet_option
@reported("no output folder was completed")
def run(config: Path | None, reference: Path | None, matching: Path | None,
        output: Path | None, overrides: tuple[str, ...], force: bool, quiet: bool) -> None:
    """Register the image pair of CONFIG (or --reference and --matching); write the folder."""
    from .run import run_experiment

    started = time.perf_counter()
    if reference is not None or matching is not None or config is None:
        config, output = _pair_config(config, reference, matching, output, overrides)
    folder, result = run_experiment(config, output, overrides=list(overrides), force=force,
                                    progress=not quiet, picture_worker=True)
    metrics = result.metrics
    if not quiet:
        # the whole command's time (reading, registering, writing); metrics.json has the parts
        click.echo(
            f"{folder}: {metrics['iterations']} iterations, done in "
            f"{time.perf_counter() - started:.1f} s (registration {metrics['wall_time_s']:.1f} s), "
            f"NCC {metrics['ncc_before']:.3f} -> {metrics['ncc_after']:.3f}, "
            f"fold fraction {metrics['fold_fraction']:.3f}",
            err=True,
        )


@main.command()
@config_argument
@set_option
@reported("nothing was written")
def validate(config: Path, overrides: tuple[str, ...]) -> None:
    """Print the resolved config of CONFIG (defaults filled in), or the error.

    Checks that the images (and ground truth) it names exist. For a sweep
    config, every grid point is resolved and checked, and the run part printed.
    """
    if "batch" in load_yaml(config):
        _validate_batch(config)
        return
    if "sweep" not in load_yaml(config):
        resolved = load_config(config, list(overrides))
        check_input_files(resolved.reference, resolved.matching, resolved.ground_truth,
                          resolved.reference_mask, resolved.matching_mask)
        click.echo(dump_yaml(resolved), nl=False)
        return
    from .sweep import grid_points, load_sweep, resolve_point

    sweep = load_sweep(config)
    points = grid_points(sweep)
    for point in points:
        try:
            point_config = resolve_point(sweep, point, Path("."))
            check_input_files(*(point_config[key] for key in
                                ("reference", "matching", "ground_truth", "reference_mask",
                                 "matching_mask")))
        except UsageError as exc:
            raise type(exc)(f"grid point {point.run_id}: {exc}") from None
    click.echo(dump_yaml(resolve(sweep.run, list(overrides), base_dir=sweep.base_dir)), nl=False)
    click.echo(f"# sweep: {len(points)} grid point(s) over {', '.join(sweep.keys)}, each valid")


def _validate_batch(config: Path) -> None:
    """``validate`` of a batch config: every frame's run resolved and its images checked."""
    from .batch import frame_configs, load_batch, run_ids

    batch = load_batch(config)
    configs = frame_configs(batch, Path("frames"))
    for run_id, frame_config, frame in zip(run_ids(batch), configs, batch.frames, strict=True):
        try:
            if isinstance(frame_config, UsageError):
                raise frame_config
            # a frame's reference is `reference` or an earlier frame, each checked as itself
            check_input_files(configs[0]["reference"], frame, frame_config["ground_truth"],
                              frame_config["reference_mask"], frame_config["matching_mask"])
        except UsageError as exc:
            raise type(exc)(f"frame {run_id}: {exc}") from None
    first = configs[0]
    click.echo(dump_yaml(resolve({**first, "matching": batch.frames[0]})), nl=False)
    click.echo(f"# batch: {len(configs)} frame(s), reference: {batch.reference}, each valid")


@main.command()
@config_argument
@output_option
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=None,
              help="Grid points run at once (default: the number of cores).")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="Send the runs to a Dask distributed scheduler, e.g. tcp://host:8786.")
@force_option
@quiet_option
@reported("finished runs are kept; rerun the same command to resume")
def sweep(config: Path, output: Path | None, jobs: int | None, scheduler: str | None,
          force: bool, quiet: bool) -> None:
    """Run the parameter grid of CONFIG's sweep: section; write runs, summary, montage."""
    from .sweep import run_sweep

    result = run_sweep(config, output, jobs=jobs, scheduler=scheduler, force=force,
                       progress=not quiet)
    if not quiet:
        click.echo(f"{result.folder}: {len(result.rows)} runs ({len(result.ran)} run now, "
                   f"{len(result.reused)} reused, {len(result.failed)} failed); summary.csv, "
                   "montage.png, index.html", err=True)
    diverged = [row["run_id"] for row in result.rows if row.get("diverged") is True]
    if diverged:  # the runs' own warnings stay in their folders; one line for all of them
        click.echo(f"jacreg: warning: {len(diverged)} of {len(result.rows)} grid points made the "
                   f"images less similar than not moving or left their edges unaligned "
                   f"(diverged in summary.csv; each run.log says which), e.g. {diverged[0]}",
                   err=True)
    if result.failed:  # said even with -q: a sweep is not done while a point has failed
        _fail(f"{len(result.failed)} of {len(result.rows)} grid points failed; "
              f"see {result.folder / 'summary.csv'}", 1)


@main.command(short_help="Register many matching images (list, glob, TIFF stack) to one.")
@config_argument
@output_option
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=None,
              help="Frames run at once (default: the number of cores); with batch.reference: "
                   "previous the pairs run in parallel too, composed at the end.")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="Send the runs to a Dask distributed scheduler, e.g. tcp://host:8786.")
@force_option
@quiet_option
@reported("finished frames are kept; rerun the same command to resume")
def batch(config: Path, output: Path | None, jobs: int | None, scheduler: str | None,
          force: bool, quiet: bool) -> None:
    """Register every matching image of CONFIG; write runs, summary.csv, registered.tif."""
    from .batch import run_batch

    result = run_batch(config, output, jobs=jobs, scheduler=scheduler, force=force,
                       progress=not quiet)
    if not quiet:
        click.echo(f"{result.folder}: {len(result.rows)} images ({len(result.ran)} run now, "
                   f"{len(result.reused)} reused, {len(result.failed)} failed); summary.csv, "
                   "registered.tif", err=True)
    if result.failed:  # said even with -q
        _fail(f"{len(result.failed)} of {len(result.rows)} images failed; "
              f"see {result.folder / 'summary.csv'}", 1)


def _pair_config(config: Path | None, reference: Path | None, matching: Path | None,
                 output: Path | None, overrides: tuple[str, ...]):
    """The config of ``jacreg run --reference A --matching B``, and its output folder.

    The same run as a config file holding just those two keys (relative paths are
    relative to the current folder); the default folder is ``out/<matching stem>``.
    """
    if config is not None:
        raise UsageError("give either CONFIG or --reference and --matching, not both")
    if reference is None or matching is None:
        raise UsageError("give a CONFIG file, or both --reference and --matching")
    resolved = resolve({"reference": str(reference), "matching": str(matching)},
                       list(overrides), base_dir=Path.cwd())
    if output is None:
        output = Path(resolved.output.folder or Path("out") / matching.stem)
    return resolved, output


run_folder_argument = click.argument(
    "run_folder", type=click.Path(file_okay=False, path_type=Path)
)


@main.command(short_help="Write a run's field for ITK/ANTs/Slicer, .flo or .npy.")
@run_folder_argument
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--force", is_flag=True, help="Replace an existing FILE.")
@reported("FILE was not written")
def export(run_folder: Path, file: Path, force: bool) -> None:
    """Write RUN_FOLDER's field to FILE: .nii.gz/.nii/.mha/.nrrd (ITK), .flo or .npy."""
    from .export import export_field

    export_field(run_folder, file, force=force)


@main.command(short_help="Carry other images and points through a run.")
@run_folder_argument
@click.argument("images", nargs=-1, type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Folder of the results (default: RUN_FOLDER/applied).")
@click.option("--labels", is_flag=True,
              help="Label images: nearest neighbour, only the images' own values.")
@click.option("--points", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="CSV with x,y columns (reference px): writes points_mapped.csv.")
@click.option("--force", is_flag=True, help="Replace existing result files of the same names.")
@reported("files already written are complete; the others were not written")
def apply(run_folder: Path, images: tuple[Path, ...], output: Path | None, labels: bool,
          points: Path | None, force: bool) -> None:
    """Carry IMAGEs of the matching frame (and --points) through RUN_FOLDER's result."""
    from .apply import apply_run

    if not images and points is None:
        raise UsageError("give at least one IMAGE or --points")
    for path in apply_run(run_folder, list(images), output, labels=labels, points=points,
                          force=force):
        click.echo(str(path))


if __name__ == "__main__":  # pragma: no cover
    main()
