"""``jacreg apply``: a finished run carried to other images of the matching frame, and points.

Images are carried exactly as ``warped.png`` was: by the deformed mesh of the run
(``nodes.npz``, array ``final``), rasterised with its own triangles
(:func:`jacreg.core.mesh.rasterize`), each channel on its own, pixels outside the deformed
mesh 0. So applying the run to its own matching image gives ``warped.png`` back, not an
approximation of it: ``cv2.remap`` with the field interpolates bilinearly over a pixel
cell where the mesh interpolates linearly per triangle, which differs by up to 22/255 on
the 32 px phantom. Label images (``labels=True``) take the nearest neighbour through the
dense field (``cv2.remap``, ``INTER_NEAREST``, border replicate; the field continues
outside the mesh with its nearest covered value), so that only the label values of the
image appear and no fill value is invented.

Points given in reference pixel coordinates map to ``x + u(x)`` in the matching image,
``u`` interpolated bilinearly.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from .core.mesh import rasterize
from .core.prealign import resample
from .core.sampling import resample_along
from .errors import ImageError, OutputExistsError, UsageError
from .export import _read_nodes, write_complete

#: Columns of ``points_mapped.csv``.
POINT_COLUMNS = ("x", "y", "x_matching", "y_matching")


@dataclass
class RunMap:
    """What of a run carries images and points: its mesh and its dense field."""

    final: np.ndarray  # (H, W, 2) node positions (x, y) in the reference frame
    field: np.ndarray  # (H, W, 2) (dx, dy): reference(x) = matching(x + field(x))
    #: (2, 3) pre-alignment of the run (metrics.json ``prealign_matrix``): the mesh lives on
    #: the matching image resampled by it; ``None`` for a run without one
    prealign_matrix: np.ndarray | None = None
    #: whether ``warped.png`` was made by the mesh (the Jacobian method); a baseline's was
    #: resampled bilinearly along ``field``, and so are the images applied to its run
    by_mesh: bool = True

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the run's images."""
        return self.field.shape[:2]


def read_run_map(run_folder: str | Path) -> RunMap:
    """The mesh and the field of a run folder's ``nodes.npz``."""
    arrays = _read_nodes(run_folder, ("final", "field"))
    metrics = _metrics(Path(run_folder))
    return RunMap(final=arrays["final"], field=arrays["field"],
                  prealign_matrix=_prealign_matrix(metrics),
                  by_mesh=metrics.get("method", "jacobian") == "jacobian")


def _metrics(run_folder: Path) -> dict:
    """The run's metrics.json, ``{}`` when it cannot be read (a run of jacreg 0.1.0)."""
    try:
        metrics = json.loads((run_folder / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return metrics if isinstance(metrics, dict) else {}


def _prealign_matrix(metrics: dict) -> np.ndarray | None:
    """``prealign_matrix`` of the run's metrics, ``None`` when absent or the identity."""
    try:
        matrix = np.asarray(metrics["prealign_matrix"], dtype=np.float64)
    except (ValueError, KeyError, TypeError):
        return None  # a run of jacreg 0.1.0, or no metrics: no pre-alignment
    if matrix.shape != (2, 3) or np.array_equal(matrix, np.eye(2, 3)):
        return None
    return matrix


def warp_image(run: RunMap, image: np.ndarray, *, labels: bool = False) -> np.ndarray:
    """Carry an image of the matching frame into the reference frame.

    Parameters
    ----------
    run : RunMap
    image : ndarray, shape (H, W) or (H, W, C)
        Any integer or float dtype; the run's image size.
    labels : bool
        Nearest neighbour (label images) instead of the mesh's linear interpolation.

    Returns
    -------
    ndarray
        Same shape and dtype; integer results are rounded and clipped to the dtype.
    """
    if image.shape[:2] != run.shape:
        raise ImageError(f"image is {image.shape[1]}x{image.shape[0]} px but the run's images "
                         f"are {run.shape[1]}x{run.shape[0]}")
    if labels:
        return _nearest(run.field, image)
    planes = image[..., None] if image.ndim == 2 else image
    if not run.by_mesh:  # a baseline's run: bilinear along the (composed) field, as warped.png
        warped = np.stack([resample_along(planes[..., c], run.field)
                           for c in range(planes.shape[2])], axis=-1)
    else:
        if run.prealign_matrix is not None:  # the mesh lives on the pre-aligned image
            planes = np.stack([resample(planes[..., c].astype(np.float64), run.prealign_matrix)
                               for c in range(planes.shape[2])], axis=-1)
        warped = np.stack([rasterize(run.final, planes[..., c], run.shape)[0]
                           for c in range(planes.shape[2])], axis=-1)  # a loop over channels
    if np.issubdtype(image.dtype, np.integer):
        info = np.iinfo(image.dtype)
        warped = np.clip(np.rint(warped), info.min, info.max)
    warped = warped.astype(image.dtype)
    return warped[..., 0] if image.ndim == 2 else warped


def _nearest(field: np.ndarray, image: np.ndarray) -> np.ndarray:
    """``image`` at the nearest pixel of ``x + field(x)`` (label values only)."""
    h, w = field.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x, map_y = gx + field[..., 0], gy + field[..., 1]
    # cv2.remap has no 64-bit or signed 8-bit nearest lookups: index the image instead
    cols = np.clip(np.rint(map_x), 0, w - 1).astype(np.intp)
    rows = np.clip(np.rint(map_y), 0, h - 1).astype(np.intp)
    return image[rows, cols]


def map_points(field: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Reference pixel coordinates to matching ones, ``x + u(x)`` (bilinear ``u``).

    Parameters
    ----------
    field : ndarray, shape (H, W, 2)
    points : ndarray, shape (N, 2)
        ``(x, y)`` px inside the image, ``0 <= x <= W - 1``, ``0 <= y <= H - 1``.

    Returns
    -------
    ndarray, shape (N, 2), float64
    """
    coords = np.stack([points[:, 1], points[:, 0]])  # (row, column) for map_coordinates
    shift = np.stack([ndimage.map_coordinates(field[..., axis].astype(np.float64), coords,
                                              order=1, mode="nearest") for axis in (0, 1)],
                     axis=-1)
    return points + shift


def read_points(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """The ``x,y`` columns of a CSV file as ``(N, 2)`` float64, checked against ``shape``."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            rows = list(csv.DictReader(handle))
    except OSError as exc:
        raise UsageError(f"points file {path} cannot be read: {exc.strerror or exc}") from None
    if not rows or not {"x", "y"} <= set(rows[0]):
        raise UsageError(f"points file {path} needs a header with columns x and y "
                         "and at least one row")
    try:
        points = np.array([[float(row["x"]), float(row["y"])] for row in rows])
    except (TypeError, ValueError):
        raise UsageError(f"points file {path}: every x and y must be a number") from None
    h, w = shape
    outside = ~((points[:, 0] >= 0) & (points[:, 0] <= w - 1) & (points[:, 1] >= 0)
                & (points[:, 1] <= h - 1) & np.isfinite(points).all(axis=1))
    if outside.any():
        index = int(np.flatnonzero(outside)[0])
        raise UsageError(f"points file {path}, row {index + 1}: ({points[index, 0]}, "
                         f"{points[index, 1]}) lies outside the {w}x{h} px reference image")
    return points


def read_any_image(path: str | Path) -> np.ndarray:
    """An image file as stored (8/16-bit, float, colour kept), with one-line errors."""
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"image {path} does not exist (or is not a file)")
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise ImageError(f"image {path} cannot be read (not an image OpenCV can decode)")
    return data


def output_name(image: str | Path) -> str:
    """``<stem>_warped.<ext>`` of an input image (the extension kept)."""
    path = Path(image)
    return f"{path.stem}_warped{path.suffix}"


def _write_new(path: Path, write, force: bool) -> None:
    """Write ``path`` through ``write(temporary path)`` and rename it when complete."""
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; use --force to replace it")
    write_complete(path, write, path.suffix)


def _write_image(path: str, image: np.ndarray) -> None:
    try:
        written = cv2.imwrite(path, image)
    except cv2.error:  # e.g. float pixels for a format of integers only
        written = False
    if not written:
        raise ImageError(f"cannot write a {image.dtype} image as {Path(path).suffix} ({path}); "
                         "convert the input to TIFF first")


def _write_points(path: str, points: np.ndarray, mapped: np.ndarray) -> None:
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(POINT_COLUMNS)
        writer.writerows(np.column_stack([points, mapped]).tolist())


def apply_run(run_folder: str | Path, images: list[str | Path], output: str | Path | None = None,
              *, labels: bool = False, points: str | Path | None = None,
              force: bool = False) -> list[Path]:
    """Carry ``images`` (and ``points``) through the run of ``run_folder``.

    Every input is read and checked before anything is written, and all output names
    are checked for existing files first, so a refused call writes nothing.

    Parameters
    ----------
    run_folder : path
        A finished run (its ``nodes.npz``).
    images : list of paths
        Images of the matching frame, the run's size.
    output : path, optional
        Folder of the results, default ``RUN_FOLDER/applied`` (created).
    labels : bool
        Nearest neighbour for label images.
    points : path, optional
        CSV with ``x,y`` columns in reference pixels; writes ``points_mapped.csv``.
    force : bool
        Replace existing output files of the same names (nothing else is touched).

    Returns
    -------
    list of Path
        The files written.
    """
    run = read_run_map(run_folder)
    folder = Path(output) if output is not None else Path(run_folder) / "applied"
    names = [output_name(image) for image in images]
    if len(set(names)) != len(names):
        raise UsageError("two images would get the same output name; apply them one by one")
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"output {folder} is a file, not a folder")
    loaded = [read_any_image(image) for image in images]
    for image, data in zip(images, loaded, strict=True):
        if data.shape[:2] != run.shape:
            raise ImageError(f"image {image} is {data.shape[1]}x{data.shape[0]} px but the "
                             f"run's images are {run.shape[1]}x{run.shape[0]}")
    point_array = read_points(points, run.shape) if points is not None else None
    targets = [folder / name for name in names]
    if point_array is not None:
        targets.append(folder / "points_mapped.csv")
    for target in targets[:len(images)]:
        if not cv2.haveImageWriter(str(target)):
            raise ImageError(f"OpenCV cannot write {target.suffix} images ({target.name}); "
                             "convert the input to PNG or TIFF first")
    existing = [t for t in targets if t.exists()]
    if existing and not force:
        raise OutputExistsError(f"{existing[0]} exists; use --force to replace it")
    folder.mkdir(parents=True, exist_ok=True)
    for target, data in zip(targets, loaded, strict=False):
        warped = warp_image(run, data, labels=labels)
        _write_new(target, lambda p, w=warped: _write_image(p, w), force)
    if point_array is not None:
        mapped = map_points(run.field, point_array)
        _write_new(targets[-1], lambda p: _write_points(p, point_array, mapped), force)
    return targets
