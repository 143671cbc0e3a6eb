"""Reading a batch config: its frames (list, glob, TIFF stack) and each frame's run config."""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import ValidationError

from ..config import BatchConfig, check_keys, load_yaml, resolve, to_dict
from ..errors import ConfigError, ImageError

GLOB_CHARACTERS = frozenset("*?[")

@dataclass(frozen=True)
class Batch:
    """A parsed batch config.

    Attributes
    ----------
    path : Path
        The config file.
    raw : dict
        The mapping as read.
    run : dict
        The run part: ``raw`` without ``matching`` and ``batch``.
    frames : tuple of str
        Absolute paths of the matching images, or of a TIFF stack once per page.
    pages : tuple of int or None
        The page of each frame in a TIFF stack, else ``None``.
    reference : str
        ``"fixed"`` or ``"previous"``.
    """

    path: Path
    raw: dict[str, Any]
    run: dict[str, Any]
    frames: tuple[str, ...]
    pages: tuple[int | None, ...]
    reference: str

    @property
    def base_dir(self) -> Path:
        """Folder the relative paths are resolved against."""
        return self.path.parent.resolve()



def _tiff_pages(path: Path) -> list[np.ndarray]:
    """The pages of a TIFF file: tifffile when installed, else OpenCV's imreadmulti."""
    try:
        import tifffile
    except ImportError:
        ok, pages = cv2.imreadmulti(str(path), flags=cv2.IMREAD_UNCHANGED)
        if not ok:
            raise ImageError(f"matching stack cannot be read: {path}") from None
        return list(pages)
    try:
        with tifffile.TiffFile(path) as tif:
            return [page.asarray() for page in tif.pages]
    except (OSError, ValueError, tifffile.TiffFileError) as exc:
        raise ImageError(f"matching stack cannot be read: {path}: {exc}") from None


def _page_count(path: Path) -> int:
    if path.suffix.lower() not in (".tif", ".tiff") or not path.is_file():
        return 1
    try:
        return max(1, int(cv2.imcount(str(path))))
    except cv2.error:
        return 1


def _matching_frames(value: Any, base: Path) -> tuple[list[str], list[int | None]]:
    """Frame paths (and stack pages) of ``matching:``: a list, a glob or a TIFF stack."""
    if isinstance(value, str) and GLOB_CHARACTERS & set(value):
        pattern = value if Path(value).is_absolute() else str(base / value)
        frames = sorted(glob.glob(pattern))
        if not frames:
            raise ConfigError(f"config key 'matching': no file matches {value!r}")
        return frames, [None] * len(frames)
    if isinstance(value, str):
        path = Path(value) if Path(value).is_absolute() else base / value
        pages = _page_count(path)
        if pages > 1:
            return [str(path.resolve())] * pages, list(range(pages))
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError("config key 'matching': give an image path, a list of paths, a glob "
                          "or a multi-page TIFF")
    frames = [v if Path(v).is_absolute() else str((base / v).resolve()) for v in value]
    return frames, [None] * len(frames)


def load_batch(path: str | Path) -> Batch:
    """Read and check a batch config (the run part is validated with a first frame)."""
    path = Path(path)
    raw = load_yaml(path)
    if "sweep" in raw:
        raise ConfigError(f"{path} is a sweep config; run it with 'jacreg sweep {path}'")
    section = raw.get("batch") or {}
    if not isinstance(section, dict):
        raise ConfigError("config key 'batch': give a mapping, e.g. {reference: previous}")
    check_keys(section, BatchConfig, "batch.")  # unknown keys, with a suggestion
    try:
        batch_config = BatchConfig.model_validate(section)
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(part) for part in error["loc"])
        raise ConfigError(f"config key 'batch.{where}': {error['msg']} "
                          f"(got {error.get('input')!r})") from None
    if not raw.get("reference"):
        raise ConfigError("config key 'reference' is required (the image the frames are "
                          "registered to; with batch.reference: previous, the first frame's)")
    if "matching" not in raw:
        raise ConfigError("config key 'matching' is required (images, a glob or a TIFF stack)")
    base = path.parent.resolve()
    frames, pages = _matching_frames(raw["matching"], base)
    run = {k: v for k, v in raw.items() if k not in ("matching", "batch")}
    resolve({**run, "matching": frames[0]}, base_dir=base)  # bad keys fail here, once
    return Batch(path, raw, run, tuple(frames), tuple(pages), batch_config.reference)


def run_ids(batch: Batch) -> list[str]:
    """``<index>-<image stem>`` of every frame (a stack page's stem ends in ``-p<page>``)."""
    width = max(3, len(str(len(batch.frames) - 1)))
    ids = []
    for index, (frame, page) in enumerate(zip(batch.frames, batch.pages, strict=True)):
        stem = Path(frame).stem + ("" if page is None else f"-p{page}")
        ids.append(f"{index:0{width}d}-{stem}")
    return ids


def _frame_paths(batch: Batch, folder: Path) -> list[str]:
    """The image file of each frame: the frame itself, or its page in ``folder/frames/``."""
    return [frame if page is None else str(folder / "frames" / f"{page:04d}.tif")
            for frame, page in zip(batch.frames, batch.pages, strict=True)]


def _write_pages(batch: Batch, folder: Path) -> None:
    """Write each page of a TIFF stack to ``frames/`` (float pages keep their values)."""
    stacks = {frame for frame, page in zip(batch.frames, batch.pages, strict=True)
              if page is not None}
    for stack in stacks:
        (folder / "frames").mkdir(exist_ok=True)
        for page, image in enumerate(_tiff_pages(Path(stack))):
            target = folder / "frames" / f"{page:04d}.tif"
            if image.dtype == np.float64:  # OpenCV writes float TIFF pages as float32
                image = image.astype(np.float32)
            temporary = target.with_name(f".{target.stem}.{os.getpid()}.tmp.tif")
            if not cv2.imwrite(str(temporary), image):
                raise ImageError(f"cannot write page {page} of {stack} to {target}")
            os.replace(temporary, target)


def frame_configs(batch: Batch, folder: Path) -> list[dict[str, Any] | ConfigError]:
    """The resolved run config of every frame (or why it cannot be resolved)."""
    frames = _frame_paths(batch, folder)
    references = [batch.run.get("reference")] + frames[:-1]
    configs: list[dict[str, Any] | ConfigError] = []
    for index, frame in enumerate(frames):
        run = dict(batch.run, matching=frame)
        if batch.reference == "previous" and index > 0:
            run["reference"] = references[index]
        try:
            configs.append(to_dict(resolve(run, base_dir=batch.base_dir)))
        except ConfigError as exc:
            configs.append(exc)
    return configs

