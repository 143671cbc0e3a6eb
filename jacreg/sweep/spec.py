"""Reading and checking a sweep config; its grid points and run ids (see :mod:`jacreg.sweep`)."""

from __future__ import annotations

import copy
import difflib
import hashlib
import itertools
import json
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import all_keys, load_yaml, resolve, to_dict
from ..errors import ConfigError

SWEEP_SECTIONS = ("sweep", "table")
TABLE_KEYS = ("rows", "columns")
MAX_ID = 120
UNSAFE = re.compile(r"[^A-Za-z0-9.,+=-]+")


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep config.

    Attributes
    ----------
    path : Path
        The config file (relative image paths are relative to its folder).
    raw : dict
        The mapping as read from the file.
    run : dict
        The run part: ``raw`` without ``sweep:`` and ``table:``.
    keys : tuple of str
        Swept dotted keys, in file order.
    values : tuple of tuple
        The values of each swept key.
    rows, columns : tuple of str
        Swept keys labelling the montage's rows and columns.
    """

    path: Path
    raw: dict[str, Any]
    run: dict[str, Any]
    keys: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]
    rows: tuple[str, ...]
    columns: tuple[str, ...]

    @property
    def base_dir(self) -> Path:
        """Folder the run part's relative paths are resolved against."""
        return self.path.parent.resolve()


@dataclass(frozen=True)
class GridPoint:
    """One combination of swept values.

    Attributes
    ----------
    run_id : str
        Folder name of the run (see the module docstring).
    values : dict
        ``{dotted key: value}`` in sweep-key order.
    indices : tuple of int
        Position of each value in its key's list.
    """

    run_id: str
    values: dict[str, Any]
    indices: tuple[int, ...]




# ---------------------------------------------------------------------------
# reading and checking a sweep config


def _suggestion(word: str, candidates: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _check_grid_key(key: Any, values: Any, known: list[str]) -> None:
    if not isinstance(key, str) or key not in known:
        raise ConfigError(f"unknown sweep key 'sweep.{key}'{_suggestion(str(key), known)}")
    if key == "output" or key.startswith("output.folder"):
        raise ConfigError(f"sweep key '{key}' cannot be swept: each grid point writes OUT/<run id>")
    if not isinstance(values, list) or not values:
        raise ConfigError(f"sweep key '{key}' must map to a non-empty list of values, "
                          f"e.g. '{key}: [a, b]' (got {values!r})")
    seen = Counter(_canonical(v) for v in values)
    twice = [v for v in values if seen[_canonical(v)] > 1]
    if twice:
        raise ConfigError(f"sweep key '{key}' lists the value {twice[0]!r} more than once")


def parse_grid(section: Any) -> tuple[tuple[str, ...], tuple[tuple[Any, ...], ...]]:
    """Check a ``sweep:`` section and return its keys and value lists."""
    if not isinstance(section, dict) or not section:
        raise ConfigError("a sweep config needs a 'sweep:' section mapping dotted config keys "
                          "to lists of values, e.g. 'sweep: {mode: [global, local-rigid]}'")
    known = all_keys()
    for key, values in section.items():
        _check_grid_key(key, values, known)
    keys = tuple(section)
    for a, b in itertools.permutations(keys, 2):
        if b.startswith(a + "."):
            raise ConfigError(f"sweep keys '{a}' and '{b}' overlap; sweep one of them")
    return keys, tuple(tuple(section[k]) for k in keys)


def _table_side(section: dict[str, Any], side: str, keys: tuple[str, ...]) -> list[str] | None:
    if side not in section:
        return None
    value = section[side]
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"table.{side} must be a swept key or a list of them (got {value!r})")
    for name in names:
        if name not in keys:
            raise ConfigError(f"table.{side}: '{name}' is not a swept key"
                              f"{_suggestion(name, keys)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"table.{side} names a key twice")
    return names


def parse_table(section: Any, keys: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Check a ``table:`` section and return the row keys and column keys."""
    section = {} if section is None else section
    if not isinstance(section, dict):
        raise ConfigError("'table:' must be a mapping with 'rows:' and/or 'columns:'")
    for name in section:
        if name not in TABLE_KEYS:
            raise ConfigError(f"unknown key 'table.{name}'{_suggestion(str(name), TABLE_KEYS)}")
    rows = _table_side(section, "rows", keys)
    columns = _table_side(section, "columns", keys)
    if rows is None and columns is None:
        rows = list(keys[:1]) if len(keys) > 1 else []
    if rows is None:
        rows = [k for k in keys if k not in columns]
    if columns is None:
        columns = [k for k in keys if k not in rows]
    both = set(rows) & set(columns)
    if both:
        raise ConfigError(f"table: '{sorted(both)[0]}' is in both rows and columns")
    left = [k for k in keys if k not in rows and k not in columns]
    if left:
        raise ConfigError(f"table: swept key '{left[0]}' is in neither rows nor columns")
    return tuple(rows), tuple(columns)


def parse_sweep(raw: dict[str, Any], path: str | Path) -> Sweep:
    """Check a sweep config mapping read from ``path`` and return the :class:`Sweep`.

    Raises
    ------
    ConfigError
        For a malformed ``sweep:`` or ``table:`` section, an unknown key, or an invalid run part.
    """
    path = Path(path)
    run = {k: v for k, v in raw.items() if k not in SWEEP_SECTIONS}
    keys, values = parse_grid(raw.get("sweep"))
    rows, columns = parse_table(raw.get("table"), keys)
    base = resolve(run, base_dir=path.parent.resolve())
    for name in ("reference", "matching"):
        if getattr(base, name) is None and name not in keys:
            raise ConfigError(f"config key '{name}' is required (an image path)")
    return Sweep(path, copy.deepcopy(raw), run, keys, values, rows, columns)


def load_sweep(path: str | Path) -> Sweep:
    """Read and check the sweep config file at ``path``."""
    return parse_sweep(load_yaml(path), path)


# ---------------------------------------------------------------------------
# grid points and run ids


def label(value: Any) -> str:
    """A swept value as written in YAML: ``true``, ``0.5``, ``global``, ``[32, 0]``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(label(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {label(v)}" for k, v in value.items()) + "}"
    return str(value)


def _id_value(value: Any) -> str:
    if isinstance(value, list | tuple):
        text = ",".join(_id_value(v) for v in value)
    elif isinstance(value, dict):
        text = ",".join(f"{k}={_id_value(v)}" for k, v in value.items())
    else:
        text = label(value)
    return UNSAFE.sub("~", text) or "~"


def short_names(keys: Sequence[str]) -> list[str]:
    """The shortest trailing part of each dotted key that no other key ends with."""
    split = [key.split(".") for key in keys]
    names = []
    for index, parts in enumerate(split):
        for size in range(1, len(parts) + 1):
            tail = parts[-size:]
            if all(other[-size:] != tail for j, other in enumerate(split) if j != index):
                break
        names.append(".".join(tail))
    return names


def _digest(values: Sequence[Any]) -> str:
    return hashlib.sha1(_canonical(list(values)).encode()).hexdigest()[:8]


def run_ids(keys: Sequence[str], combos: Sequence[Sequence[Any]]) -> list[str]:
    """Readable, file-system safe, unique folder names of grid points (see the module doc)."""
    names = short_names(keys)
    plain = ["_".join(f"{n}-{_id_value(v)}" for n, v in zip(names, combo, strict=True))
             for combo in combos]
    counts = Counter(text.casefold() for text in plain)
    ids = [f"{text[:MAX_ID]}-h{_digest(combo)}"
           if counts[text.casefold()] > 1 or len(text) > MAX_ID else text
           for text, combo in zip(plain, combos, strict=True)]
    if len({text.casefold() for text in ids}) != len(ids):  # pragma: no cover - hash clash
        raise ConfigError("sweep: cannot make unique run ids for these values")
    return ids


def grid_points(sweep: Sweep) -> list[GridPoint]:
    """Every combination of the swept values, the last key varying fastest."""
    index_combos = list(itertools.product(*(range(len(v)) for v in sweep.values)))
    combos = [tuple(sweep.values[k][i] for k, i in enumerate(c)) for c in index_combos]
    ids = run_ids(sweep.keys, combos)
    return [GridPoint(run_id, dict(zip(sweep.keys, combo, strict=True)), indices)
            for run_id, combo, indices in zip(ids, combos, index_combos, strict=True)]


def resolve_point(sweep: Sweep, point: GridPoint, folder: Path) -> dict[str, Any]:
    """The resolved config of ``point`` as plain data; raises :class:`ConfigError`."""
    overrides = dict(point.values)
    overrides["output.folder"] = str(folder / point.run_id)
    return to_dict(resolve(sweep.run, overrides, base_dir=sweep.base_dir))
