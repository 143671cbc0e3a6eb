"""What the HTML pages of a run and of a sweep share: pictures at display size, the page frame.

Both pages are self-contained: the pictures sit beside them and are referenced by relative
path, the styles and the few lines of script are inline, nothing is fetched from a network,
and they work opened straight from the file system.
"""

from __future__ import annotations

import html
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import OutputExistsError
from ..outputs import stamp_kind

#: Longest side (px) of a picture shown in the page; longer ones get a ``*_display.png``.
DISPLAY_MAX = 1024
#: Longest side (px) a picture may have before the page shows a ``*_display.png`` instead
#: (a little above DISPLAY_MAX: shrinking a 1167 px figure to 1024 px saves nothing).
DISPLAY_LIMIT = 1536
#: Shortest display side (px) of the images shown at their own size (enlarged by whole factors).
SMALL_MIN = 256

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
    "prealign_matrix": "the pre-alignment, reference pixel (x, y, 1) to matching pixel (x, y)",
    "prealign_kept": "the pre-alignment model the guard kept (none when it kept nothing)",
    "prealign_contrast_mapped": "true when the pre-alignment was estimated on the matching "
                                "image mapped to the reference's contrast",
    "mi_image_before": "mutual information of reference and matching over the whole image",
    "mi_image_after": "mutual information of reference and warped over the whole image "
                      "(uncovered pixels as 0); diverged compares the two",
    "diverged": "true when mi_image_after is more than 2 % below mi_image_before, or "
                "edge_alignment_after is below 0.92 and edge_counterpart_after below 0.56 "
                "(unrelated images)",
    "edge_alignment_before": "how parallel the edges of reference and matching run "
                             "(gradient-weighted mean cos^2, 1 = all along each other)",
    "edge_alignment_after": "the same for reference and warped (covered pixels); "
                            "diverged below 0.92 (with edge_counterpart_after below 0.56)",
    "edge_counterpart_before": "share of the edges of reference and matching with a parallel "
                               "edge in the other image (the smaller of the two)",
    "edge_counterpart_after": "the same for reference and warped (covered pixels); "
                              "diverged below 0.56 (with edge_alignment_after below 0.92)",
    "similarity_used": "intensity term that ran (ssd, ncc, mi; none = off), after "
                       "optimize.similarity: auto",
    "intensity_mismatch": "distance of the two intensity distributions (reference std); "
                          "auto uses ssd below 0.2",
    "epe_mean": "mean end-point error against the ground truth, px (10% border excluded)",
    "epe_identity": "the same for a zero field, px",
    "epe_ratio": "epe_mean / epe_identity (below 1: better than not moving)",
    "mask_fraction": "share of the reference's pixels inside reference_mask (1 without one); "
                     "the image figures and the EPE are taken inside it",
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



def page_html(title: str, intro: str, sections: Sequence[tuple[str, str]]) -> str:
    """A whole HTML document: title, intro, then the non-empty sections with their heads."""
    body = "".join(f"<section><h2>{html.escape(head)}</h2>\n{content}</section>\n"
                   for head, content in sections if content)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head>\n"
            f"<body><h1>{html.escape(title)}</h1>\n{intro}{body}"
            f"<script>{_SCRIPT}</script></body></html>\n")


