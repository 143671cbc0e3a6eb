"""``report.html``: one page a person opens to check a run by looking.

The page is built only from what a run folder holds (``metrics.json``, ``config.yaml``,
``run.log``, ``sad.csv``, ``nodes.npz`` and the PNGs), so it can be written at the end of a run
or again later for an old folder. It is self-contained: the pictures sit beside it and are
referenced by relative path, the styles and the few lines of script are inline, nothing is
fetched from a network, and it works opened straight from the file system.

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
import json
import os
import platform
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from .errors import OutputExistsError

#: Longest side (px) of a picture shown in the page; longer ones get a ``*_display.png``.
DISPLAY_MAX = 1024
#: Longest side (px) a picture may have before the page shows a ``*_display.png`` instead
#: (a little above DISPLAY_MAX: shrinking a 1167 px figure to 1024 px saves nothing).
DISPLAY_LIMIT = 1536
#: Shortest display side (px) of the images shown at their own size (enlarged by whole factors).
SMALL_MIN = 256
#: The stamp file of every folder jacreg writes (as in ``jacreg.outputs``).
STAMP = ".jacreg"

#: Pictures of a run folder shown in the page: file name -> caption.
PICTURES: dict[str, str] = {
    "reference.png": "reference (preprocessed as in the last cycle)",
    "matching.png": "matching (preprocessed as in the last cycle)",
    "warped.png": "warped: the matching image in the reference frame (black: not covered)",
    "difference_before.png": "|reference − matching| before",
    "difference.png": "|reference − warped| after (same colour scale as before)",
    "checkerboard.png": "checkerboard of reference and warped tiles",
    "grid.png": "the deformed mesh over the reference",
    "field.png": "displacement field: hue = direction, brightness = length; arrows",
    "map_jacobian.png": "determinant of the Jacobian of x → x + field(x); folds in black",
    "sad.png": "cost, SAD, median and median absolute determinant over all iterations",
    "jacobian.png": "sign classes of the determinant, first and last iteration",
    "regions.png": "connected same-sign regions at the end of the last cycle",
    "csp.png": "continuous scatterplot of the pair and its critical curves",
    "snapshots.png": "the mesh every N iterations",
}
#: Files this module writes into a run folder (``jacreg.outputs.RUN_NAMES`` should list them).
REPORT_NAMES = frozenset({
    "report.html", "outline.png", "epe.png",
    *(f"{Path(name).stem}_display.png" for name in PICTURES),
})

#: One line per ``metrics.json`` key (from the README's ``metrics.json`` paragraph).
METRIC_DESCRIPTIONS: dict[str, str] = {
    "method": "registration method",
    "mode": "coupling mode of the nodes (global, local-rigid, local-non-rigid)",
    "sad_initial": "sum of |d| on the last cycle's preprocessed images, identity mesh",
    "sad_final": "sum of |d| on the last cycle's preprocessed images, final mesh",
    "cost_initial": "the objective's total at the start",
    "cost_final": "the objective's total at the end",
    "ncc_before": "normalised cross-correlation, reference vs matching (covered pixels)",
    "ncc_after": "normalised cross-correlation, reference vs warped (covered pixels)",
    "mse_before": "mean squared error, reference vs matching (covered pixels)",
    "mse_after": "mean squared error, reference vs warped (covered pixels)",
    "mi_before": "mutual information, reference vs matching (covered pixels)",
    "mi_after": "mutual information, reference vs warped (covered pixels)",
    "coverage": "share of the reference frame the deformed mesh covers",
    "fold_fraction": "share of mesh triangles flipped",
    "jacobian_min": "minimum Jacobian determinant of the map x → x + field(x)",
    "mean_displacement_px": "mean length of the displacement field, px",
    "iterations": "iterations in total, all cycles",
    "cycles": "per cycle: blur, iterations, stop reason, time, downsample factor (below)",
    "wall_time_s": "wall time of the registration, s",
    "optimize_time_s": "time of the optimization loops alone, s",
    "jacreg_version": "jacreg version that wrote the run",
    "pictures_skipped": "pictures that failed and were skipped",
    "diverged": "true when ncc_after is more than 0.01 below ncc_before",
    "epe_mean": "mean end-point error against the ground truth, px (10% border excluded)",
    "epe_identity": "the same for a zero field, px",
    "epe_ratio": "epe_mean / epe_identity (below 1: better than not moving)",
}

_STYLE = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1100px;padding:0 1em;
color:#222;background:#fff}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:1.6em}
img{max-width:100%;height:auto}
figure img{max-width:min(100%,520px)}figure.wide img{max-width:100%}
img.px{image-rendering:pixelated}
figure{display:inline-table;margin:0 1em 1em 0;vertical-align:top}
figcaption{display:table-caption;caption-side:bottom;font-size:.85em;color:#555}
table{border-collapse:collapse;font-size:.9em}
td,th{border:1px solid #ccc;padding:.2em .5em;text-align:left;vertical-align:top}
td.num{text-align:right;font-variant-numeric:tabular-nums}
pre{background:#f6f6f6;padding:.6em;overflow:auto;font-size:.85em;max-height:40em}
.note{color:#a15c00}
.flicker{position:relative;display:inline-block;cursor:pointer}
.flicker img{display:block}
.flicker img.top{position:absolute;left:0;top:0;animation:flick 1.6s steps(1) infinite}
.flicker:hover img.top,.flicker.hold img.top{animation-play-state:paused}
.flicker .label{position:absolute;left:4px;top:4px;background:rgba(0,0,0,.6);color:#fff;
font-size:.8em;padding:0 .3em}
.flicker .label.top{animation:flick 1.6s steps(1) infinite}
.flicker .label.bottom{animation:flick 1.6s steps(1) infinite reverse}
.flicker:hover .label,.flicker.hold .label{animation-play-state:paused}
@keyframes flick{0%{opacity:1}50%{opacity:0}}
.legend{display:inline-block;width:200px;height:12px;vertical-align:middle;
background:linear-gradient(to right,#440154,#3b528b,#21918c,#5ec962,#fde725)}
"""

# A click holds the flicker on the image shown (hover holds it too, by CSS).
_SCRIPT = """
document.querySelectorAll('.flicker').forEach(function (box) {
  box.addEventListener('click', function () { box.classList.toggle('hold'); });
});
"""


# ---------------------------------------------------------------------------
# small writers and readers


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a hidden sibling, then rename it over ``path`` (never half a page)."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        temporary.write_text(text, encoding="utf-8", newline="")
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def _write_png_atomic(path: Path, image: np.ndarray) -> None:
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise OSError(f"OpenCV could not encode {path.name}")
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        temporary.write_bytes(data.tobytes())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def stamp_kind(folder: Path) -> str | None:
    """The ``kind`` of ``folder``'s jacreg stamp, ``None`` when it has none (or unreadable)."""
    try:
        stamp = json.loads((folder / STAMP).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return stamp.get("kind") if isinstance(stamp, dict) else None


def check_may_write(folder: Path, names: Sequence[str], kinds: Sequence[str]) -> None:
    """Refuse to replace an existing ``names`` file in a folder jacreg did not stamp.

    jacreg replaces only what it wrote itself: a report file already in a folder stamped as a
    jacreg ``kinds`` output is one of ours; anywhere else it is someone else's.

    Raises
    ------
    OutputExistsError
        If one of ``names`` exists and ``folder`` has no stamp of one of ``kinds``.
    """
    if stamp_kind(folder) in kinds:
        return
    for name in names:
        if (folder / name).exists():
            raise OutputExistsError(f"{folder / name} exists and {folder} is not a jacreg "
                                    f"{' or '.join(kinds)} folder; jacreg never replaces it")


def _read_json(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _read_text(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None


def _read_gray8(path: Path) -> np.ndarray | None:
    """A PNG as 8-bit grayscale (16-bit and colour images scaled/converted), or ``None``."""
    if not path.is_file():  # OpenCV would print a warning of its own
        return None
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        return None
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        top = float(image.max()) or 1.0
        image = np.clip(image.astype(np.float64) * (255.0 / top), 0, 255).astype(np.uint8)
    return image


def _fmt(value: Any) -> str:
    """A metric value for a table cell: floats to 4 significant digits."""
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, dict)):
        return html.escape(json.dumps(value))
    return html.escape(str(value))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


# ---------------------------------------------------------------------------
# pictures at display size


def display_picture(folder: Path, name: str, *, pixelated: bool = False) -> str | None:
    """An ``<img>`` (inside a link to the original when downsampled) for ``folder/name``.

    Pictures longer than :data:`DISPLAY_LIMIT` px are averaged down into ``<stem>_display.png``;
    small images (``pixelated``) are shown enlarged by a whole factor to at least
    :data:`SMALL_MIN` px, with square pixels. ``None`` when the file is missing or unreadable.
    """
    path = folder / name
    size = _png_size(path)
    if size is None:
        return None
    width, height = size
    alt = html.escape(Path(name).stem)
    if max(width, height) > DISPLAY_LIMIT:
        scale = DISPLAY_MAX / max(width, height)
        shown = f"{Path(name).stem}_display.png"
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            return None
        small = cv2.resize(image, (max(1, round(width * scale)), max(1, round(height * scale))),
                           interpolation=cv2.INTER_AREA)
        _write_png_atomic(folder / shown, small)
        return (f'<a href="{html.escape(name)}"><img src="{shown}" alt="{alt}" '
                f'width="{small.shape[1]}" height="{small.shape[0]}"></a>')
    factor = _enlargement(width, height) if pixelated else 1
    css = ' class="px"' if factor > 1 else ""
    return (f'<img src="{html.escape(name)}" alt="{alt}"{css} width="{width * factor}" '
            f'height="{height * factor}">')


def _enlargement(width: int, height: int) -> int:
    """Whole factor that brings the longest side to at least :data:`SMALL_MIN` px."""
    return max(1, -(-SMALL_MIN // max(width, height, 1)))


def _png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG's header without decoding it, or ``None``."""
    try:
        with path.open("rb") as handle:
            header = handle.read(24)
    except OSError:
        return None
    if len(header) < 24 or header[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return int.from_bytes(header[16:20], "big"), int.from_bytes(header[20:24], "big")


#: Pictures wider than half the page, shown at the page's width.
_WIDE = ("field.png", "sad.png", "csp.png", "snapshots.png", "jacobian.png")


def figure_html(img: str | None, caption: str, *, wide: bool = False) -> str:
    if img is None:
        return ""
    css = ' class="wide"' if wide else ""
    return f"<figure{css}>{img}<figcaption>{html.escape(caption)}</figcaption></figure>\n"


def _flicker(folder: Path, top: str, bottom: str, title: str) -> str:
    """Two images stacked, the top one blinking; hover or a click holds it."""
    top_img = display_picture(folder, top, pixelated=True)
    bottom_img = display_picture(folder, bottom, pixelated=True)
    if top_img is None or bottom_img is None:
        return ""
    top_img = top_img.replace("<img ", '<img class="top px" ', 1).replace(' class="px"', "", 1)
    stem_top, stem_bottom = Path(top).stem, Path(bottom).stem
    return (f'<figure><div class="flicker" title="hover or click to hold">{bottom_img}'
            f'{top_img}<span class="label top">{stem_top}</span>'
            f'<span class="label bottom">{stem_bottom}</span></div>'
            f"<figcaption>{html.escape(title)}: flicker between {stem_top} and {stem_bottom}"
            f" (hover or click to hold)</figcaption></figure>\n")


# ---------------------------------------------------------------------------
# computed pictures: the outline and the end-point error


def _display_scale(height: int, width: int) -> float:
    """Scale from an image to its picture: whole enlargement when small, shrink when large."""
    longest = max(height, width)
    if longest > DISPLAY_MAX:
        return DISPLAY_MAX / longest
    return float(_enlargement(width, height))


def _resized(image: np.ndarray, scale: float, interpolation: int) -> np.ndarray:
    if scale == 1.0:
        return image
    size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
    if scale < 1.0:
        interpolation = cv2.INTER_AREA
    return cv2.resize(image, size, interpolation=interpolation)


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
        ("Versions and timings", _versions(metrics, log)),
        ("run.log", _pre(log, "run.log is missing.")),
    ]
    title = f"jacreg run {name or folder.resolve().name}"
    return page_html(title, _summary_line(metrics), sections)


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
               "than not moving.</p>") if metrics.get("diverged") else ""
    return f"<p>{', '.join(parts)}</p>{warning}\n" if parts else warning


def page_html(title: str, intro: str, sections: Sequence[tuple[str, str]]) -> str:
    """A whole HTML document: title, intro, then the non-empty sections with their heads."""
    body = "".join(f"<section><h2>{html.escape(head)}</h2>\n{content}</section>\n"
                   for head, content in sections if content)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head>\n"
            f"<body><h1>{html.escape(title)}</h1>\n{intro}{body}"
            f"<script>{_SCRIPT}</script></body></html>\n")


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
