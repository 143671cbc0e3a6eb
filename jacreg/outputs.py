"""Output folders jacreg may write, replace or lock, and nothing else.

Rules (the README's "Output folder safety"):

- Every folder jacreg writes carries a stamp file ``.jacreg`` (JSON: ``kind`` ``"run"``,
  ``"sweep"`` or ``"batch"``, ``jacreg_version``, ``created``).
- ``force`` replaces (a run) or reruns into (a sweep) only a stamped folder of the same kind
  that holds nothing but names jacreg writes there; an empty folder is used without ``force``.
- Never, ``force`` or not: the current folder or an ancestor of it, the home folder or an
  ancestor of it, the file system root, a folder containing the config file or an input image,
  a symbolic link, or a path that is not a folder.
- One jacreg process at a time writes an output folder: an exclusive ``flock`` on
  ``.NAME.jacreg-lock`` in the folder's parent, held for the whole run or sweep.
- A run writes into ``.NAME.partial-HOST-PID-XXXX`` and swaps it in at the end; such folders
  (and ``.NAME.old-HOST-PID-XXXX`` of an interrupted swap) left by a dead process of this host
  are removed at the next run into the same output.
- An ``OSError`` while preparing, writing or swapping becomes one line naming the path and the
  OS reason: :class:`~jacreg.errors.OutputFolderError` (exit 2) when the folder itself is
  unusable (read-only, permission, busy), :class:`~jacreg.errors.RunError` (exit 1) otherwise.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import shutil
import socket
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import yaml

from ._version import __version__
from .errors import OutputExistsError, OutputFolderError, OutputInUseError, RunError

#: The stamp file that marks a folder as written by jacreg.
STAMP = ".jacreg"
#: Every name ``jacreg run`` writes into a run folder (run.py's writers, plots.write_snapshots).
RUN_NAMES = frozenset({
    STAMP, "config.yaml", "config_used.yaml", "sad.csv", "nodes.npz", "metrics.json", "run.log",
    "warped.png", "reference.png", "matching.png", "difference.png", "difference_before.png",
    "checkerboard.png", "grid.png", "sad.png", "jacobian.png", "map_jacobian.png",
    "regions.png", "csp.png", "field.png", "snapshots.png", "snapshots.gif",
    # the run's page (jacreg.report.run_page.REPORT_NAMES; a test keeps the two in step)
    "report.html", "outline.png", "epe.png",
})

#: Display-size copies the run page writes of large pictures (``NAME_display.png``).
RUN_NAME_PATTERNS = (re.compile(r"[a-z_]+_display\.png"),)
#: Files ``jacreg sweep`` writes at the top of a sweep folder (besides run folders, errors/).
SWEEP_FILES = frozenset({STAMP, "sweep.yaml", "summary.csv", "index.html"})
SWEEP_FILE_PATTERNS = (re.compile(r"montage.*\.png"),
                       re.compile(r"\.(sweep\.yaml|summary\.csv|jacreg)\.\d+\.tmp"))
#: Files ``jacreg batch`` writes at the top of a batch folder (besides run folders, errors/,
#: frames/ of the pages of a TIFF stack).
BATCH_FILES = frozenset({STAMP, "batch.yaml", "summary.csv", "index.html", "registered.tif",
                         "fields.npy"})
BATCH_FILE_PATTERNS = (re.compile(r"\.(batch\.yaml|summary\.csv|registered\.tif|fields\.npy"
                                  r"|jacreg)\.\d+\.tmp(\.\w+)?"),)
#: Hidden entries jacreg makes next to an output folder: staging folders and lock files.
HIDDEN = re.compile(r"\..+\.(?:(?:partial|old)-[A-Za-z0-9.-]+-\d+-\w+|jacreg-lock)")
#: OS errors that say the chosen folder cannot be used (the user's to change: exit 2).
FOLDER_ERRNOS = frozenset({errno.EROFS, errno.EACCES, errno.EPERM, errno.EBUSY,
                           errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG, errno.ELOOP})


def _host() -> str:
    # part of staging names: a pid means nothing on another host sharing the folder (Dask)
    return re.sub(r"[^A-Za-z0-9.-]", "-", socket.gethostname()) or "host"


# ---------------------------------------------------------------------------
# the stamp


def write_stamp(folder: Path, kind: str) -> None:
    """Mark ``folder`` as a jacreg ``kind`` folder (``"run"`` or ``"sweep"``)."""
    stamp = {"kind": kind, "jacreg_version": __version__,
             "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    temporary = folder / f"{STAMP}.{os.getpid()}.tmp"
    temporary.write_text(json.dumps(stamp) + "\n", encoding="utf-8")
    os.replace(temporary, folder / STAMP)


def stamp_kind(folder: Path) -> str | None:
    """The ``kind`` of ``folder``'s stamp, or ``None`` when it has no readable stamp."""
    try:
        stamp = json.loads((folder / STAMP).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return stamp.get("kind") if isinstance(stamp, dict) else None


def legacy_run(folder: Path) -> bool:
    """Whether ``folder`` is a run folder of a jacreg from before the stamp (0.1.0 and older).

    Such a folder is recognised by its ``metrics.json`` naming a ``jacreg_version`` and by
    holding nothing but names a run writes; anything else in it keeps it foreign.
    """
    try:
        metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return (isinstance(metrics, dict) and "jacreg_version" in metrics
            and foreign_entry(folder, "run") is None)


# ---------------------------------------------------------------------------
# which folders may be used


def _ancestors_and_self(path: Path) -> list[Path]:
    return [path, *path.parents]


def refuse_protected(folder: Path, inputs: Iterable[str | Path] = ()) -> None:
    """Refuse a folder jacreg must never write into or replace, whatever ``force`` says.

    Raises
    ------
    OutputFolderError
        For the current folder or an ancestor, the home folder or an ancestor, the root,
        a folder containing one of ``inputs`` (config file, images), a symbolic link.
    """
    where = folder.resolve()
    if folder.is_symlink():
        raise OutputFolderError(f"output folder {folder} is a symbolic link; "
                                "give the folder it points to, or another one")
    if where == Path(where.anchor):
        raise OutputFolderError(f"output folder {folder} is the file system root; "
                                "choose a new folder")
    if where in _ancestors_and_self(Path.cwd().resolve()):
        raise OutputFolderError(f"output folder {folder} is the current folder or one of its "
                                "parents; choose a new folder, e.g. out/NAME")
    with contextlib.suppress(RuntimeError, KeyError):  # no home folder known
        if where in _ancestors_and_self(Path.home().resolve()):
            raise OutputFolderError(f"output folder {folder} is the home folder or one of its "
                                    "parents; choose a new folder")
    for item in inputs:
        if Path(item).resolve().is_relative_to(where):
            raise OutputFolderError(f"output folder {folder} contains the input {item}; "
                                    "choose a folder that holds none of the inputs")


#: What a sweep or batch folder holds at its top besides run folders and ``errors/``:
#: its files, their name patterns, and sub-folders of one file type (a batch's stack pages).
COLLECTION_ENTRIES = {
    "sweep": (SWEEP_FILES, SWEEP_FILE_PATTERNS, {}),
    "batch": (BATCH_FILES, BATCH_FILE_PATTERNS, {"frames": ".tif"}),
}


def _is_collection_entry(entry: Path, kind: str) -> bool:
    """Whether ``entry`` of a sweep or batch folder is one jacreg writes there."""
    files, patterns, folders = COLLECTION_ENTRIES[kind]
    name = entry.name
    if name in files or any(p.fullmatch(name) for p in patterns):
        return entry.is_file() and not entry.is_symlink()
    if HIDDEN.fullmatch(name):
        return True
    if not entry.is_dir() or entry.is_symlink():
        return False
    suffix = {"errors": ".txt", **folders}.get(name)
    if suffix is not None:
        return all(e.suffix == suffix and e.is_file() for e in entry.iterdir())
    return stamp_kind(entry) == "run"


def foreign_entry(folder: Path, kind: str) -> str | None:
    """The first entry (sorted) of ``folder`` that jacreg does not write into a ``kind`` folder."""
    for entry in sorted(folder.iterdir()):
        if kind == "run":
            named = entry.name in RUN_NAMES or any(p.fullmatch(entry.name)
                                                   for p in RUN_NAME_PATTERNS)
            mine = named and entry.is_file() and not entry.is_symlink()
        else:
            mine = _is_collection_entry(entry, kind)
        if not mine:
            return entry.name
    return None


def replace_refusal(folder: Path, kind: str) -> str | None:
    """Why ``force`` may not replace (run) or rerun into (sweep) ``folder``; ``None`` if it may."""
    found = stamp_kind(folder)
    if found is None and kind == "run" and legacy_run(folder):
        found = "run"
    if found is None:
        return (f"it was not written by jacreg (no {STAMP} stamp; remove a folder from a jacreg "
                "without stamps yourself)")
    if found != kind:
        return f"it holds a jacreg {found}, not a {kind}"
    foreign = foreign_entry(folder, kind)
    if foreign is not None:
        return f"it holds '{foreign}', which jacreg did not write"
    return None


def check_output_folder(folder: Path, force: bool, *, kind: str = "run",
                        inputs: Iterable[str | Path] = ()) -> None:
    """Refuse ``folder`` unless jacreg may write a ``kind`` output there.

    A missing or empty folder is fine; an existing one only with ``force`` and only when
    :func:`replace_refusal` has nothing against it.

    Raises
    ------
    OutputFolderError
        For a folder refused whatever ``force`` says (see :func:`refuse_protected`).
    OutputExistsError
        For a path that is not a folder, or a non-empty folder that may not be replaced.
    """
    folder = Path(folder)
    refuse_protected(folder, inputs)
    if not folder.exists():
        return
    if not folder.is_dir():
        raise OutputExistsError(f"output path exists and is not a folder: {folder}; "
                                "choose another path (jacreg never removes it)")
    if not any(folder.iterdir()):
        return
    why = replace_refusal(folder, kind)
    if why is not None:
        raise OutputExistsError(f"output folder exists: {folder}, and --force cannot replace "
                                f"it: {why}; choose another folder")
    if not force:
        raise OutputExistsError(f"output folder exists: {folder} (use --force to replace it)")


# ---------------------------------------------------------------------------
# locking


def _lock_path(folder: Path) -> Path:
    return folder.parent / f".{folder.name}.jacreg-lock"


def _holder(path: Path) -> str:
    with contextlib.suppress(OSError, UnicodeDecodeError):
        text = path.read_text(encoding="utf-8").strip()
        if text.isdigit():
            return f"pid {text}"
    return "pid unknown"


@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (its parent must exist) for the ``with`` body.

    Raises
    ------
    OutputInUseError
        At once when another process holds the lock.
    """
    path = _lock_path(folder)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputInUseError(f"output folder {folder} is in use by another jacreg "
                                   f"process ({_holder(path)})") from None
        # the owner before us may have removed the file after we opened it: lock the new one
        with contextlib.suppress(FileNotFoundError):
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        yield
    finally:
        # remove while still holding the lock, so no one else locks a file about to vanish
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)


def remove_stale_lock(folder: Path) -> bool:
    """Remove ``folder``'s lock file if no process holds it (its owner was killed)."""
    path = _lock_path(folder)
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return False
    with contextlib.suppress(OSError):
        if os.stat(path).st_ino == os.fstat(fd).st_ino:
            path.unlink()
    os.close(fd)
    return True


# ---------------------------------------------------------------------------
# staging


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_staging(folder: Path) -> list[Path]:
    """Remove ``folder``'s staging folders left by dead processes of this host; return them."""
    pattern = re.compile(rf"\.{re.escape(folder.name)}\.(?:partial|old)-"
                         rf"(?P<host>[A-Za-z0-9.-]+)-(?P<pid>\d+)-\w+")
    removed = []
    if not folder.parent.is_dir():
        return removed
    for entry in folder.parent.iterdir():
        match = pattern.fullmatch(entry.name)
        if (match and match["host"] == _host() and not _alive(int(match["pid"]))
                and entry.is_dir() and not entry.is_symlink()):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


def _staging(folder: Path, what: str) -> Path:
    prefix = f".{folder.name}.{what}-{_host()}-{os.getpid()}-"
    return Path(tempfile.mkdtemp(prefix=prefix, dir=folder.parent))


def _swap(staging: Path, folder: Path) -> None:
    """Move ``staging`` to ``folder``, replacing an existing ``folder`` only at the very end."""
    if not folder.exists():
        os.replace(staging, folder)
        return
    trash = _staging(folder, "old")
    try:
        os.replace(folder, trash / folder.name)
    except BaseException:
        trash.rmdir()
        raise
    try:
        os.replace(staging, folder)
    except BaseException:
        os.replace(trash / folder.name, folder)  # put the old version back
        trash.rmdir()
        raise
    shutil.rmtree(trash, ignore_errors=True)


def os_error(folder: Path, exc: OSError) -> OutputFolderError | RunError:
    """One line for an ``OSError`` about ``folder``: the path and the OS reason."""
    where = exc.filename or folder
    reason = exc.strerror or str(exc)
    message = f"cannot write output folder {folder}: {where}: {reason}"
    if exc.errno in FOLDER_ERRNOS:
        return OutputFolderError(message)
    return RunError(message)


@contextlib.contextmanager
def reported_os_errors(folder: Path) -> Iterator[None]:
    """Turn an ``OSError`` of the ``with`` body into :func:`os_error`'s one-line error."""
    try:
        yield
    except OSError as exc:
        raise os_error(folder, exc) from None


@contextlib.contextmanager
def staged_folder(folder: Path, force: bool = False, *,
                  inputs: Iterable[str | Path] = ()) -> Iterator[Path]:
    """Write a run into a stamped hidden sibling folder and move it to ``folder`` on success.

    The folder is checked (:func:`check_output_folder`) and locked (:func:`folder_lock`) for
    the whole body; stale staging folders of dead processes are removed first. A body that
    fails or is interrupted leaves no staging folder behind, never a folder that looks
    complete. With ``force`` an existing run folder is replaced only once the new one is
    complete. ``inputs`` are the config file and images, never to be inside ``folder``.

    Raises
    ------
    OutputFolderError, OutputExistsError, OutputInUseError
        When the folder may not be used (exit 2).
    RunError
        For another ``OSError`` while preparing, writing or swapping the folder.
    """
    folder = Path(folder)
    inputs = list(inputs)
    with reported_os_errors(folder):
        refuse_protected(folder, inputs)
        folder.parent.mkdir(parents=True, exist_ok=True)
        with folder_lock(folder):
            remove_stale_staging(folder)
            check_output_folder(folder, force, kind="run", inputs=inputs)
            staging = _staging(folder, "partial")
            try:
                # mkdtemp makes a private (0700) folder; give the result the usual permissions
                umask = os.umask(0)
                os.umask(umask)
                staging.chmod(0o777 & ~umask)
                write_stamp(staging, "run")
                yield staging
                _swap(staging, folder)
            except BaseException:
                shutil.rmtree(staging, ignore_errors=True)
                raise


# ---------------------------------------------------------------------------
# writing inside an output folder


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a hidden sibling, then rename it over ``path`` (never half a file)."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        temporary.write_text(text, encoding="utf-8", newline="")
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def refuse_rerun(folder: Path, kind: str, spec: dict, force: bool, *, units: str,
                 ignore: tuple[str, ...] = ()) -> None:
    """Refuse a non-empty sweep or batch ``folder`` that may neither be resumed nor rerun.

    Without ``force`` the folder must hold the same ``kind`` (its ``KIND.yaml`` equal to
    ``spec``, the ``ignore`` keys aside) to be resumed; with ``force`` it must be one that
    :func:`replace_refusal` lets jacreg rerun into.

    Raises
    ------
    OutputExistsError
        Naming why, and whether ``--force`` would help.
    """
    why = replace_refusal(folder, kind)
    if force:
        if why is not None:
            raise OutputExistsError(f"output folder exists: {folder}, and --force cannot run "
                                    f"the {kind} into it: {why}; choose another folder")
        return
    hint = f"; use --force to rerun {units} into it" if why is None else (
        f"; --force cannot run the {kind} into it either: {why}")
    found = stamp_kind(folder)
    if found not in (None, kind):
        raise OutputExistsError(f"output folder {folder} holds a jacreg {found}, not a {kind}; "
                                "choose another folder")
    marker = folder / f"{kind}.yaml"
    if not marker.is_file():
        raise OutputExistsError(f"output folder exists and holds no {kind}: {folder}{hint}")
    try:
        stored = yaml.safe_load(marker.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        stored = None

    def compared(raw: object) -> object:
        return {k: v for k, v in raw.items() if k not in ignore} if isinstance(raw, dict) else raw

    if not isinstance(stored, dict) or compared(stored) != compared(spec):
        raise OutputExistsError(f"output folder {folder} holds a different {kind} "
                                f"(its {kind}.yaml differs){hint}")
