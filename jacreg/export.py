"""``jacreg export``: a run's dense field written for other tools, by the file's suffix.

The field of a run (``nodes.npz``, array ``field``, ``(H, W, 2)`` float32 ``(dx, dy)`` px)
lives in the reference frame with ``reference(x) = matching(x + u(x))``. That is the
convention of an ITK displacement field (``itk::DisplacementFieldTransform``): the
transform maps a point of the fixed (reference) image to the moving (matching) image,
``T(x) = x + u(x)``, and a resampler shows ``moving(T(x))`` on the fixed grid. So the
vectors are written as they are, component 0 along x (columns), component 1 along y
(rows), on a grid of spacing 1, origin 0 and identity direction, so that pixel units are
physical units. ANTs (``antsApplyTransforms -t field.nii.gz``) and 3D Slicer read ITK's
files through ITK and see the same transform.

Formats
-------
``.nii.gz``, ``.nii``, ``.mha``, ``.nrrd``
    ITK vector image (float32 components), written by SimpleITK.
``.flo``
    Middlebury optical flow: ``float32`` magic 202021.25, ``int32`` width and height,
    then ``float32`` (u, v) interleaved row by row, little-endian.
``.npy``
    The ``(H, W, 2)`` float32 array as in ``nodes.npz``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import ImageError, MissingExtraError, OutputExistsError, UsageError

#: Suffixes written as an ITK displacement field (SimpleITK picks the format from them).
ITK_SUFFIXES = (".nii.gz", ".nii", ".mha", ".nrrd")
#: Every suffix :func:`export_field` writes.
SUFFIXES = ITK_SUFFIXES + (".flo", ".npy")
#: The Middlebury ``.flo`` magic number ("PIEH" read as a little-endian float32).
FLO_MAGIC = 202021.25


def read_run_field(run_folder: str | Path) -> np.ndarray:
    """The dense ``field`` of a run folder's ``nodes.npz``, ``(H, W, 2)`` float32."""
    return _read_nodes(run_folder, ("field",))["field"]


def _read_nodes(run_folder: str | Path, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Arrays ``names`` of ``RUN_FOLDER/nodes.npz``, with one-line errors."""
    path = Path(run_folder) / "nodes.npz"
    if not Path(run_folder).is_dir():
        raise UsageError(f"run folder {run_folder} does not exist (or is not a folder)")
    if not path.is_file():
        raise UsageError(f"{run_folder} is not a finished jacreg run folder (no nodes.npz)")
    try:
        with np.load(path) as archive:
            missing = [name for name in names if name not in archive.files]
            if missing:
                raise UsageError(f"{path} has no array {missing[0]!r}; is it a jacreg run?")
            arrays = {name: archive[name] for name in names}
    except (OSError, ValueError) as exc:
        raise UsageError(f"{path} cannot be read: {exc}") from None
    field = arrays.get("field")
    if field is not None and (field.ndim != 3 or field.shape[2] != 2):
        raise UsageError(f"{path}: field has shape {field.shape}, expected (H, W, 2)")
    return arrays


def suffix_of(path: str | Path) -> str:
    """The export format's suffix of ``path`` (``.nii.gz`` counts as one), lower case."""
    name = Path(path).name.lower()
    for suffix in SUFFIXES:
        if name.endswith(suffix):
            return suffix
    raise UsageError(f"cannot tell the format of {path}: its name must end in "
                     f"{', '.join(SUFFIXES)}")


def itk_displacement_field(field: np.ndarray):
    """The field as a SimpleITK vector image: spacing 1, origin 0, identity direction.

    Parameters
    ----------
    field : ndarray, shape (H, W, 2)
        ``(dx, dy)`` px in the reference frame.

    Returns
    -------
    SimpleITK.Image
        Size ``(W, H)``, pixel type vector of float32; index ``(i, j)`` is column ``i``,
        row ``j``, so physical ``(x, y)`` equals jacreg's pixel ``(x, y)``.
    """
    sitk = simpleitk("export to an ITK displacement field")
    image = sitk.GetImageFromArray(np.ascontiguousarray(field, dtype=np.float32),
                                   isVector=True)
    image.SetSpacing((1.0, 1.0))
    image.SetOrigin((0.0, 0.0))
    image.SetDirection((1.0, 0.0, 0.0, 1.0))
    return image


def simpleitk(purpose: str):
    """Import SimpleITK, or say which extra installs it (:class:`MissingExtraError`)."""
    try:
        import SimpleITK as sitk
    except ImportError:
        raise MissingExtraError(f"{purpose} needs SimpleITK: pip install 'jacreg[io]'") from None
    return sitk


def write_flo(path: str | Path, field: np.ndarray) -> None:
    """Write a Middlebury ``.flo`` file (little-endian, as every reader expects)."""
    h, w = field.shape[:2]
    with open(path, "wb") as handle:
        np.array([FLO_MAGIC], "<f4").tofile(handle)
        np.array([w, h], "<i4").tofile(handle)
        np.ascontiguousarray(field, dtype="<f4").tofile(handle)  # (u, v) interleaved by row


def _write(path: Path, field: np.ndarray, suffix: str) -> None:
    if suffix == ".npy":
        with open(path, "wb") as handle:  # np.save(path) would append .npy to a temp name
            np.save(handle, field.astype(np.float32))
    elif suffix == ".flo":
        write_flo(path, field)
    else:
        sitk = simpleitk(f"export to {suffix}")
        sitk.WriteImage(itk_displacement_field(field), str(path), True)  # compressed


def export_field(run_folder: str | Path, path: str | Path, *, force: bool = False) -> Path:
    """Write the field of ``run_folder`` to ``path`` in the format of its suffix.

    The file is written beside ``path`` under a hidden temporary name and renamed when
    complete, so a partial export never carries the final name. An existing ``path`` is
    refused unless ``force``.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    suffix = suffix_of(path)
    if suffix in ITK_SUFFIXES:
        simpleitk(f"export to {suffix}")  # before any work: the error names the extra
    field = read_run_field(run_folder)
    if path.is_dir():
        raise UsageError(f"{path} is a folder; give a file name ending in {suffix}")
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; use --force to replace it")
    if not path.parent.is_dir():
        raise UsageError(f"folder {path.parent} does not exist")
    write_complete(path, lambda temporary: _write(Path(temporary), field, suffix), suffix)
    return path


def write_complete(path: Path, write, suffix: str) -> None:
    """Write ``path`` through ``write(temporary path)``, renamed to ``path`` when complete.

    The temporary file is a hidden sibling ending in ``suffix`` (writers pick the format
    from it) and gets the permissions of a plain new file (mkstemp's are 0600).
    """
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.partial-", suffix=suffix,
                                         dir=path.parent)
    os.close(handle)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)
        write(temporary)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def read_flo(path: str | Path) -> np.ndarray:
    """Read a Middlebury ``.flo`` file as ``(H, W, 2)`` float32 (for checks and tests)."""
    with open(path, "rb") as handle:
        magic = np.fromfile(handle, "<f4", 1)
        if magic.size != 1 or magic[0] != FLO_MAGIC:
            raise ImageError(f"{path} is not a Middlebury .flo file (wrong magic number)")
        w, h = (int(v) for v in np.fromfile(handle, "<i4", 2))
        data = np.fromfile(handle, "<f4", w * h * 2)
    if data.size != w * h * 2:
        raise ImageError(f"{path} is truncated: {data.size} of {w * h * 2} values")
    return data.reshape(h, w, 2)
