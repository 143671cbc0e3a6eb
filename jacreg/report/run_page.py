"""``report.html``: one page a person opens to check a run by looking.

The page is built only from what a run folder holds (``metrics.json``, ``config.yaml``,
``run.log``, ``sad.csv``, ``nodes.npz`` and the PNGs), so it can be written at the end of a run
or again later for an old folder. It is self-contained (:mod:`jacreg.report.page`).

Written into the run folder besides ``report.html`` (all by this module, see
:data:`REPORT_NAMES`): ``outline.png`` (the reference's edges over the warped image),
``epe.png`` (the end-point error map, with a readable ground truth) and ``<name>_display.png``
(a picture longer than :data:`DISPLAY_LIMIT` px averaged down to :data:`DISPLAY_MAX` px for
the page, the original linked).

The page never blocks the numbers: callers use :func:`try_write_run_report`, which returns the
error instead of raising.
"""

from __future__ import annotations

import csv
import html
import platform
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from ..config import changed_keys
from ..outputs import write_text_atomic
from .page import (
    _WIDE,
    METRIC_DESCRIPTIONS,
    PICTURES,
    REPORT_NAMES,
    _display_scale,
    _flicker,
    _fmt,
    _is_number,
    _read_gray8,
    _read_json,
    _read_text,
    _resized,
    _write_png_atomic,
    check_may_write,
    display_picture,
    figure_html,
    page_html,
)


def write_outline(folder: Path) -> str | None:
    """Draw the reference's edges over the warped image into ``outline.png``.

    The edges are Canny's on the reference enlarged (bilinear, so edges of a small image
    become smooth lines instead of pixel steps) and blurred (sigma 1 px, more and with lines
    3 px wide in pictures of 640 px and longer), with the thresholds
    taken from the median gradient magnitude so any contrast gives edges; the warped image is
    enlarged by the same factor with square pixels. Returns the file name, or ``None`` when
    ``reference.png`` or ``warped.png`` is missing or of other sizes.
    """
    reference = _read_gray8(folder / "reference.png")
    warped = _read_gray8(folder / "warped.png")
    if reference is None or warped is None or reference.shape != warped.shape:
        return None
    scale = _display_scale(*reference.shape)
    enlarged = _resized(reference, scale, cv2.INTER_LINEAR)
    longest = max(enlarged.shape)
    # smoothing and line width grow with the picture, so a 1024 px outline reads like a 256 px one
    smooth = cv2.GaussianBlur(enlarged, (0, 0), max(1.0, longest / 384))
    edges = cv2.Canny(smooth, *_canny_thresholds(smooth))
    if longest >= 640:
        edges = cv2.dilate(edges, np.ones((3, 3), np.uint8))
    edges = edges > 0
    picture = cv2.cvtColor(_resized(warped, scale, cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR)
    picture[edges] = (0, 215, 255)  # amber (BGR): visible on black, grey and white alike
    _write_png_atomic(folder / "outline.png", picture)
    return "outline.png"


def _canny_thresholds(image: np.ndarray) -> tuple[float, float]:
    """Hysteresis thresholds from the gradient magnitude's distribution (high = 90th pct.)."""
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1)
    magnitude = np.hypot(gx, gy)
    high = float(np.percentile(magnitude, 90)) or 1.0
    return 0.5 * high, high


#: Viridis at 5 stops (as the page's legend), for the end-point error map.
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98],
                     [253, 231, 37]], dtype=np.float64)


def write_epe_map(folder: Path, config: dict[str, Any]) -> tuple[str | None, str, float]:
    """Draw the end-point error |field − ground truth| into ``epe.png``.

    Returns ``(file name or None, caption or the reason it was skipped, largest error px)``.
    The colour scale runs from 0 to the largest error; the rectangle marks the 10% border
    ``epe_mean`` leaves out.
    """
    truth_path = config.get("ground_truth")
    if not truth_path:
        return None, "no ground truth in config.yaml", 0.0
    try:
        field = np.load(folder / "nodes.npz")["field"]
        truth = np.load(Path(truth_path), allow_pickle=False)
    except (OSError, KeyError, ValueError) as error:
        return None, f"end-point error map skipped: {type(error).__name__}: {error}", 0.0
    if truth.shape != field.shape:
        return None, (f"end-point error map skipped: ground truth of shape {truth.shape}, "
                      f"field of shape {field.shape}"), 0.0
    error = np.hypot(*np.moveaxis(field.astype(np.float64) - truth, -1, 0))
    top = float(np.nanmax(error)) if np.isfinite(error).any() else 0.0
    picture = _colour(error / (top or 1.0))
    scale = _display_scale(*error.shape)
    picture = _resized(picture, scale, cv2.INTER_NEAREST)
    height, width = error.shape
    y0, x0 = (np.array([height, width]) * 0.1 * scale).astype(int)
    y1, x1 = picture.shape[0] - 1 - y0, picture.shape[1] - 1 - x0
    cv2.rectangle(picture, (int(x0), int(y0)), (int(x1), int(y1)), (255, 255, 255), 1)
    _write_png_atomic(folder / "epe.png", picture)
    caption = f"end-point error, 0 to {top:.3g} px; white box: the area epe_mean averages"
    return "epe.png", caption, top


def _colour(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] to BGR viridis by linear interpolation between its stops; NaN grey."""
    finite = np.nan_to_num(np.clip(values, 0.0, 1.0), nan=0.0)
    position = finite * (len(_VIRIDIS) - 1)
    low = np.minimum(position.astype(int), len(_VIRIDIS) - 2)
    weight = (position - low)[..., None]
    rgb = _VIRIDIS[low] * (1 - weight) + _VIRIDIS[low + 1] * weight
    rgb[~np.isfinite(values)] = 128
    return np.ascontiguousarray(rgb[..., ::-1]).astype(np.uint8)


# ---------------------------------------------------------------------------
# sections


def _metrics_table(metrics: dict[str, Any]) -> str:
    rows = []
    for key, value in metrics.items():
        if key == "cycles" and isinstance(value, list):
            value = f"{len(value)} cycles (table below)"
        css = ' class="num"' if _is_number(value) else ""
        meaning = html.escape(METRIC_DESCRIPTIONS.get(key, ""))
        rows.append(f"<tr><th>{html.escape(key)}</th><td{css}>{_fmt(value)}</td>"
                    f"<td>{meaning}</td></tr>")
    if not rows:
        return '<p class="note">metrics.json is missing or unreadable.</p>\n'
    return ("<table><thead><tr><th>key</th><th>value</th><th>meaning</th></tr></thead><tbody>"
            + "".join(rows) + "</tbody></table>\n")


def _cycles_table(cycles: Any) -> str:
    if not isinstance(cycles, list) or not cycles:
        return '<p class="note">no cycles recorded.</p>\n'
    keys = list(dict.fromkeys(k for cycle in cycles if isinstance(cycle, dict) for k in cycle))
    head = "".join(f"<th>{html.escape(k)}</th>" for k in ["cycle", *keys])
    body = []
    for number, cycle in enumerate(cycles):
        cells = [f'<td class="num">{number}</td>']
        for key in keys:
            value = cycle.get(key) if isinstance(cycle, dict) else None
            css = ' class="num"' if _is_number(value) else ""
            cells.append(f"<td{css}>{_fmt(value)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (f"<table><thead><tr>{head}</tr></thead><tbody>" + "".join(body)
            + "</tbody></table>\n")


def _cost_curve(folder: Path) -> str:
    """An inline SVG of SAD over all iterations from ``sad.csv`` (no picture library needed)."""
    try:
        with (folder / "sad.csv").open(encoding="utf-8", newline="") as handle:
            rows = list(csv.DictReader(handle))
        sad = np.array([float(row["sad"]) for row in rows])
        cycle = np.array([int(row["cycle"]) for row in rows])
    except (OSError, KeyError, ValueError):
        return ""
    if sad.size < 2 or not np.isfinite(sad).all():
        return ""
    width, height, pad = 600, 160, 4
    x = pad + np.arange(sad.size) * (width - 2 * pad) / (sad.size - 1)
    span = float(sad.max() - sad.min()) or 1.0
    y = pad + (sad.max() - sad) * (height - 2 * pad) / span
    points = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(x, y, strict=True))
    starts = x[1:][np.diff(cycle) != 0]
    marks = "".join(f'<line x1="{s:.1f}" y1="0" x2="{s:.1f}" y2="{height}" stroke="#ddd"/>'
                    for s in starts)
    return (f'<figure><svg width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
            f'role="img" aria-label="SAD over iterations">{marks}'
            f'<polyline fill="none" stroke="#1f77b4" stroke-width="1.5" points="{points}"/>'
            f"</svg><figcaption>SAD from sad.csv over all {sad.size} rows, {sad.max():.4g} "
            f"(top) to {sad.min():.4g} (bottom); grey lines: cycle starts</figcaption>"
            "</figure>\n")


def _versions(metrics: dict[str, Any], log: str | None) -> str:
    """Versions and timings: jacreg from metrics.json, Python from run.log, the libraries now."""
    python = re.search(r"on Python (\S+)", log or "")
    done = re.search(r"done in ([0-9.]+) s", log or "")
    items = [
        ("jacreg (run)", metrics.get("jacreg_version", "unknown")),
        ("Python (run)", python.group(1) if python else "unknown"),
        ("Python (page)", platform.python_version()),
        ("numpy (page)", np.__version__),
        ("OpenCV (page)", cv2.__version__),
        ("registration wall time, s", metrics.get("wall_time_s")),
        ("optimization loops, s", metrics.get("optimize_time_s")),
        ("whole run with pictures, s (run.log)", float(done.group(1)) if done else None),
    ]
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{_fmt(v)}</td></tr>" for k, v in items)
    return f"<table><tbody>{rows}</tbody></table>\n"


def _pre(text: str | None, missing: str) -> str:
    if text is None:
        return f'<p class="note">{html.escape(missing)}</p>\n'
    return f"<pre>{html.escape(text)}</pre>\n"


def _figures(folder: Path, names: Sequence[str]) -> str:
    return "".join(figure_html(display_picture(folder, name, pixelated=_is_image(name)),
                           PICTURES[name], wide=name in _WIDE) for name in names)


def _is_image(name: str) -> bool:
    """The data images (own size) rather than the drawn pictures (already at display size)."""
    return name in ("reference.png", "matching.png", "warped.png")


# ---------------------------------------------------------------------------
# the page


def run_report_html(folder: Path, name: str | None = None) -> str:
    """The page's HTML for ``folder`` (titled by ``name``); writes the pictures it computes."""
    metrics = _read_json(folder / "metrics.json")
    config_text = _read_text(folder / "config.yaml")
    try:
        config = yaml.safe_load(config_text or "") or {}
    except yaml.YAMLError:
        config = {}
    config = config if isinstance(config, dict) else {}
    log = _read_text(folder / "run.log")
    outline = write_outline(folder)
    sections = [
        ("Inputs", _inputs_paragraph(config)
         + _figures(folder, ["reference.png", "matching.png"])),
        ("Before and after", _flicker(folder, "matching.png", "reference.png", "before")
         + _flicker(folder, "warped.png", "reference.png", "after")
         + _figures(folder, ["difference_before.png", "difference.png", "checkerboard.png"])),
        ("Outline", figure_html(display_picture(folder, outline) if outline else None,
                            "edges of the reference (amber) over the warped image")),
        ("Mesh, field and map Jacobian",
         _figures(folder, ["grid.png", "field.png", "map_jacobian.png"])),
        # the inline curve stands in for sad.png where the run drew no pictures
        ("Cost curves", _figures(folder, ["sad.png"]) if (folder / "sad.png").is_file()
         else _cost_curve(folder)),
        ("Metrics", _metrics_table(metrics)),
        ("Cycles and stop reasons", _cycles_table(metrics.get("cycles"))),
    ]
    if any(key.startswith("epe_") for key in metrics):
        sections.append(("End-point error", _epe_section(folder, config)))
    sections += [
        ("Nullset", _figures(folder, ["jacobian.png", "regions.png", "csp.png",
                                      "snapshots.png"])),
        ("Resolved config", _pre(config_text, "config.yaml is missing.")),
        ("What auto chose", _auto_choices(config, folder / "config_used.yaml")),
        ("Versions and timings", _versions(metrics, log)),
        ("run.log", _pre(log, "run.log is missing.")),
    ]
    title = f"jacreg run {name or folder.resolve().name}"
    return page_html(title, _summary_line(metrics), sections)


def _auto_choices(config: dict[str, Any], used_path: Path) -> str:
    """The keys ``config_used.yaml`` has other than ``config.yaml`` (what ``auto`` settled)."""
    try:
        used = yaml.safe_load(_read_text(used_path) or "")
    except yaml.YAMLError:
        used = None
    if not isinstance(used, dict) or not config:
        return _pre(None, "config_used.yaml is missing or unreadable (a run of an older jacreg).")
    changes = changed_keys(config, used)
    return _pre("\n".join(changes) if changes else "nothing: the config ran as given "
                "(config_used.yaml equals config.yaml)", "")


def _inputs_paragraph(config: dict[str, Any]) -> str:
    items = [(key, config.get(key)) for key in ("reference", "matching", "ground_truth",
                                                  "mode", "method", "preset")]
    rows = "".join(f"<tr><th>{k}</th><td>{html.escape(str(v))}</td></tr>"
                   for k, v in items if v is not None)
    return f"<table><tbody>{rows}</tbody></table>\n" if rows else ""


def _epe_section(folder: Path, config: dict[str, Any]) -> str:
    name, caption, top = write_epe_map(folder, config)
    if name is None:
        return f'<p class="note">{html.escape(caption)}</p>\n'
    return (figure_html(display_picture(folder, name), caption)
            + f'<p>0 px <span class="legend"></span> {top:.3g} px</p>\n')


def _summary_line(metrics: dict[str, Any]) -> str:
    parts = []
    for key in ("ncc_before", "ncc_after", "fold_fraction", "iterations", "epe_mean"):
        if key in metrics:
            parts.append(f"{key} {_fmt(metrics[key])}")
    warning = ('<p class="note">diverged: the registration made the images less similar '
               "than not moving, or did not align their edges (run.log says which).</p>"
               ) if metrics.get("diverged") else ""
    return f"<p>{', '.join(parts)}</p>{warning}\n" if parts else warning


def write_run_report(run_folder: str | Path, *, name: str | None = None) -> Path:
    """Write ``report.html`` (and the pictures it computes) into a run folder.

    Parameters
    ----------
    run_folder : path
        A folder ``jacreg run`` wrote; whatever it lacks is left out of the page.
    name : str, optional
        The run's name in the title; default the folder's name (pass the output's name when
        writing into a staging folder).

    Returns
    -------
    Path
        The page, ``run_folder/report.html``.

    Raises
    ------
    OutputExistsError
        If a file of :data:`REPORT_NAMES` exists in a folder without a jacreg run stamp.
    OSError
        When the folder cannot be written.
    """
    folder = Path(run_folder)
    check_may_write(folder, sorted(REPORT_NAMES), ("run",))
    page = folder / "report.html"
    write_text_atomic(page, run_report_html(folder, name))
    return page


def try_write_run_report(run_folder: str | Path, *, name: str | None = None) -> str | None:
    """:func:`write_run_report`, returning a one-line error instead of raising (``None``: ok).

    For the end of a run: the numbers are written already and a page that fails must not fail
    the run; the caller logs the line and warns.
    """
    try:
        write_run_report(run_folder, name=name)
    except Exception as error:  # noqa: BLE001 - any failure of the page is reported, not raised
        return f"report.html skipped: {type(error).__name__}: {error}"
    return None
