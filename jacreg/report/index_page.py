"""``index.html``: the page of a sweep (or batch) folder.

The summary table (one row per run, sortable by a click on any column head, failed runs marked
with their error), the montages when the folder holds them, and a link to each run's
``report.html``. Built from plain inputs, the folder and its summary rows, so any command that
writes a folder of runs can call it; self-contained like ``report.html`` (inline styles and a
few lines of plain JavaScript, pictures beside it).
"""

from __future__ import annotations

import csv
import html
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..outputs import write_text_atomic
from .page import check_may_write, display_picture, figure_html, page_html

#: Files this module writes into a sweep folder (``jacreg.outputs.SWEEP_FILES`` should list
#: them; the montages' ``*_display.png`` match its ``montage.*\\.png`` pattern already).
INDEX_NAMES = frozenset({"index.html", "montage_display.png", "montage_grid_display.png"})

#: Montages shown under the table: file name -> caption.
MONTAGES = {
    "montage.png": "the warped image of every run, laid out by the swept keys",
    "montage_grid.png": "the final mesh of every run over the reference",
}

_STYLE = """
table.summary th{cursor:pointer;white-space:nowrap;background:#f3f3f3}
table.summary th[aria-sort=ascending]::after{content:" \\25B2"}
table.summary th[aria-sort=descending]::after{content:" \\25BC"}
tr.failed td{background:#fde8e8}
.scroll{overflow-x:auto;max-width:100%}
table.summary td{white-space:nowrap}table.summary td.error{white-space:normal;min-width:20em}
td.error,span.error{color:#b00020}
"""

# Sort the table on a click of a column head: numbers as numbers (empty cells last), text as
# text; a second click on the same head reverses. Plain DOM calls, no library.
_SCRIPT = """
document.querySelectorAll('table.summary').forEach(function (table) {
  var heads = table.tHead.rows[0].cells;
  Array.prototype.forEach.call(heads, function (head, column) {
    head.addEventListener('click', function () {
      var up = head.getAttribute('aria-sort') !== 'ascending';
      Array.prototype.forEach.call(heads, function (h) { h.removeAttribute('aria-sort'); });
      head.setAttribute('aria-sort', up ? 'ascending' : 'descending');
      var body = table.tBodies[0];
      var rows = Array.prototype.slice.call(body.rows);
      function key(row) { return row.cells[column].getAttribute('data-sort'); }
      rows.sort(function (a, b) {
        var x = key(a), y = key(b);
        if (x === y) { return 0; }
        if (x === '') { return 1; }
        if (y === '') { return -1; }
        var nx = Number(x), ny = Number(y);
        var order = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : (x < y ? -1 : 1);
        return up ? order : -order;
      });
      rows.forEach(function (row) { body.appendChild(row); });
    });
  });
});
"""


def default_run_link(folder: Path, row: Mapping[str, Any]) -> str | None:
    """``<run_id>/report.html`` when that page exists in ``folder``, else ``None``."""
    run_id = str(row.get("run_id", ""))
    if run_id and (folder / run_id / "report.html").is_file():
        return f"{run_id}/report.html"
    return None


def read_summary(folder: str | Path) -> tuple[list[dict[str, str]], list[str]]:
    """The rows and column names of ``folder/summary.csv`` (empty when it is missing)."""
    try:
        with (Path(folder) / "summary.csv").open(encoding="utf-8", newline="") as handle:
            reader = csv.DictReader(handle)
            rows = list(reader)
            return rows, list(reader.fieldnames or [])
    except OSError:
        return [], []


def _cell(value: Any) -> tuple[str, str]:
    """(shown text, sort key) of a value: floats to 4 significant digits, sorted exactly."""
    if value is None or value == "":
        return "", ""
    if isinstance(value, float):
        return f"{value:.4g}", repr(value)
    text = str(value)
    try:
        number = float(text)
    except ValueError:
        return text, text
    shown = f"{number:.4g}" if any(c in text for c in ".eE") else text
    return shown, text


def _row_html(folder: Path, row: Mapping[str, Any], columns: Sequence[str],
              run_link: Callable[[Path, Mapping[str, Any]], str | None]) -> str:
    failed = str(row.get("status", "")) == "failed"
    cells = []
    for column in columns:
        shown, key = _cell(row.get(column))
        text = html.escape(shown)
        if column == "run_id":
            href = run_link(folder, row)
            if href is not None:
                text = f'<a href="{html.escape(href)}">{text}</a>'
        css = ' class="error"' if column == "error" and shown else ""
        cells.append(f'<td data-sort="{html.escape(key)}"{css}>{text}</td>')
    css = ' class="failed"' if failed else ""
    return f"<tr{css}>" + "".join(cells) + "</tr>"


def _failures(rows: Sequence[Mapping[str, Any]]) -> str:
    """The failed runs with their errors, listed where they are seen without scrolling."""
    items = "".join(f'<li>{html.escape(str(row.get("run_id", "")))}: <span class="error">'
                    f'{html.escape(str(row.get("error", "")))}</span></li>'
                    for row in rows if str(row.get("status", "")) == "failed")
    return f"<p>Failed:</p><ul>{items}</ul>\n" if items else ""


def index_html(folder: Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str], *,
               run_link: Callable[[Path, Mapping[str, Any]], str | None] = default_run_link,
               title: str | None = None) -> str:
    """The page's HTML (writes the montages' display copies when they are large)."""
    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join(_row_html(folder, row, columns, run_link) for row in rows)
    failed = sum(str(row.get("status", "")) == "failed" for row in rows)
    table = (f'<div class="scroll"><table class="summary"><thead><tr>{head}</tr></thead>'
             f"<tbody>{body}</tbody></table></div>\n<p>Click a column head to sort by it "
             "(again to reverse); failed runs are shaded, their error in the last column.</p>\n"
             + _failures(rows))
    montages = "".join(figure_html(display_picture(folder, name), caption, wide=True)
                       for name, caption in MONTAGES.items())
    intro = f"<p>{len(rows)} runs, {failed} failed.</p>\n"
    page = page_html(title or f"jacreg sweep {folder.resolve().name}", intro,
                 [("Summary", table), ("Montages", montages)])
    return page.replace("</style>", _STYLE + "</style>", 1).replace(
        "</body>", f"<script>{_SCRIPT}</script></body>", 1)


def write_index(folder: str | Path, rows: Sequence[Mapping[str, Any]] | None = None,
                columns: Sequence[str] | None = None, *,
                run_link: Callable[[Path, Mapping[str, Any]], str | None] = default_run_link,
                title: str | None = None) -> Path:
    """Write ``index.html`` into a sweep or batch folder.

    Parameters
    ----------
    folder : path
        The sweep (or batch) folder; its runs are its sub-folders named by ``run_id``.
    rows : sequence of mappings, optional
        One per run (the summary rows: ``run_id``, ``status``, values, metrics, ``error``);
        default: read from ``folder/summary.csv``.
    columns : sequence of str, optional
        The table's columns in order; default: the summary's, else the first row's keys.
    run_link : callable, optional
        ``run_link(folder, row)`` gives the href of a run's page (relative to ``folder``) or
        ``None`` for no link; default :func:`default_run_link`.
    title : str, optional
        The page's title; default ``jacreg sweep <folder name>``.

    Returns
    -------
    Path
        ``folder/index.html``.

    Raises
    ------
    OutputExistsError
        If ``index.html`` exists in a folder without a jacreg sweep or batch stamp.
    """
    folder = Path(folder)
    if rows is None:
        rows, found = read_summary(folder)
        columns = columns or found
    if columns is None:
        columns = list(rows[0]) if rows else []
    check_may_write(folder, sorted(INDEX_NAMES), ("sweep", "batch"))
    page = folder / "index.html"
    write_text_atomic(page, index_html(folder, rows, columns, run_link=run_link, title=title))
    return page


def try_write_index(folder: str | Path, rows: Sequence[Mapping[str, Any]] | None = None,
                    columns: Sequence[str] | None = None, **options: Any) -> str | None:
    """:func:`write_index`, returning a one-line error instead of raising (``None``: ok)."""
    try:
        write_index(folder, rows, columns, **options)
    except Exception as error:  # noqa: BLE001 - the page never fails the sweep
        return f"index.html skipped: {type(error).__name__}: {error}"
    return None
