"""Experiment configuration: reading, layering and validating config files.

A config is read from YAML, layered as ``defaults < preset < file < --set`` and
validated by the pydantic models of :mod:`jacreg.schema`, whose fields are the documented
keys. Errors come out as one line naming the dotted key, with a ``difflib`` suggestion for
typos.
"""

from __future__ import annotations

import copy
import difflib
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from .core.settings import (
    CoreSettings,
    MultiscaleSettings,
    PreprocessSettings,
    StepSettings,
    StopSettings,
)
from .errors import ConfigError
from .schema import (  # noqa: F401 - the schema's names are the config's too
    PRESETS,
    THESIS_DAMPING,
    ApplyTo,
    BatchConfig,
    BlurConfig,
    Method,
    Mode,
    MultiscaleConfig,
    OptimizeConfig,
    OutputConfig,
    PeronaMalikConfig,
    Prealign,
    PreprocessConfig,
    RegularizationConfig,
    RunConfig,
    StopConfig,
)

# ---------------------------------------------------------------------------
# key checking with suggestions


def _model_keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    """All dotted key paths of ``model`` (sections and leaves)."""
    keys = []
    for name, field in model.model_fields.items():
        path = f"{prefix}{name}"
        keys.append(path)
        sub = field.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            keys.extend(_model_keys(sub, path + "."))
    return keys


def all_keys() -> list[str]:
    """Every valid dotted key of a run config."""
    return _model_keys(RunConfig)


def _suggest(key: str, candidates: list[str]) -> str:
    close = difflib.get_close_matches(key, candidates, n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""


def check_keys(raw: dict[str, Any], model: type[BaseModel] = RunConfig, prefix: str = "") -> None:
    """Raise :class:`ConfigError` for the first key ``model`` does not know."""
    for key, value in raw.items():
        path = f"{prefix}{key}"
        fields = model.model_fields
        if not isinstance(key, str) or key not in fields:
            leaf_suggestion = _suggest(str(key), list(fields))
            if leaf_suggestion:
                close = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.5)[0]
                leaf_suggestion = f" (did you mean '{prefix}{close}'?)"
            else:
                leaf_suggestion = _suggest(path, all_keys())
            raise ConfigError(f"unknown config key '{path}'{leaf_suggestion}")
        sub = fields[key].annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            if not isinstance(value, dict):
                raise ConfigError(f"config key '{path}' must be a mapping of keys, got {value!r}")
            check_keys(value, sub, path + ".")


# ---------------------------------------------------------------------------
# layering


def deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """Return ``base`` updated recursively by ``top`` (neither is modified)."""
    merged = copy.deepcopy(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def parse_override(item: str) -> tuple[str, Any]:
    """Split ``key.path=value``; the value is parsed as YAML (``1e-3``, ``true``, ``[1, 2]``)."""
    if "=" not in item:
        raise ConfigError(f"--set expects key.path=value, got '{item}'")
    key, _, text = item.partition("=")
    key = key.strip()
    try:
        value = yaml.load(text, Loader=UniqueKeyLoader) if text.strip() else None  # noqa: S506
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {key}: cannot parse value '{text}': {_yaml_problem(exc)}"
                          ) from None
    return key, value


def set_path(raw: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    """Return a copy of ``raw`` with ``dotted`` set to ``value`` (the key must exist)."""
    if dotted not in all_keys():
        raise ConfigError(f"unknown config key '{dotted}'{_suggest(dotted, all_keys())}")
    out = copy.deepcopy(raw)
    node = out
    parts = dotted.split(".")
    for part in parts[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child
    node[parts[-1]] = value
    return out


def expand_dotted(raw: dict[str, Any]) -> dict[str, Any]:
    """Nest dotted keys: ``{"stop.patience": 5}`` becomes ``{"stop": {"patience": 5}}``.

    So a config file may use the dotted paths of ``--set`` as keys too.
    """
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if isinstance(value, dict):
            value = expand_dotted(value)
        if isinstance(key, str) and "." in key:
            head, _, rest = key.partition(".")
            value = {rest: value}
            value = expand_dotted(value)
            key = head
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _format_validation_error(exc: ValidationError) -> str:
    """One line for the most specific error: the dotted key, pydantic's message, the value.

    For a union (``schedule``: a name or a list), pydantic reports every branch;
    the deepest location names the actual problem, and branch tags are dropped.
    """
    # the deepest error; for a list given to a name-or-list key, the list branch's error
    err = max(exc.errors(), key=lambda e: (len(e["loc"]), not (
        e["type"] == "literal_error" and isinstance(e.get("input"), list))))
    if err["type"] == "too_short":
        err = {**err, "msg": "needs at least one entry"}
    parts = []
    for part in err["loc"]:
        if isinstance(part, int):
            parts[-1:] = [f"{parts[-1]}[{part}]"] if parts else [f"[{part}]"]
        elif "[" not in str(part):
            parts.append(str(part))
    value = err.get("input")
    shown = "" if isinstance(value, dict) else f" (got {value!r})"
    return f"config key '{'.'.join(parts)}': {err['msg']}{shown}"


def resolve(
    raw: dict[str, Any] | None = None,
    overrides: list[str] | dict[str, Any] | None = None,
    base_dir: Path | None = None,
) -> RunConfig:
    """Build a validated :class:`RunConfig` from a raw mapping.

    Parameters
    ----------
    raw : dict, optional
        The mapping read from a config file (may be empty).
    overrides : list of str or dict, optional
        ``key.path=value`` strings (as given to ``--set``) or a ``{dotted: value}`` mapping.
    base_dir : Path, optional
        Folder relative image paths are resolved against (the config file's folder).

    Returns
    -------
    RunConfig
        The resolved config, defaults and preset filled in, paths absolute.
    """
    raw = copy.deepcopy(raw or {})
    if not isinstance(raw, dict):
        raise ConfigError("the config's top level must be a mapping of keys")
    if isinstance(overrides, dict):
        items = overrides.items()
    else:
        items = map(parse_override, overrides or [])
    raw = expand_dotted(raw)
    for key, value in items:
        raw = set_path(raw, key, value)
    check_keys(raw)
    preset = raw.get("preset")
    if preset is not None:
        if preset not in PRESETS:
            hint = _suggest(str(preset), list(PRESETS))
            raise ConfigError(
                f"config key 'preset': unknown preset {preset!r}{hint}"
                f"; choose one of {', '.join(PRESETS)}"
            )
        raw = deep_merge(PRESETS[preset], raw)
    try:
        config = RunConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc)) from None
    if base_dir is not None:
        for key in ("reference", "matching", "ground_truth", "reference_mask", "matching_mask"):
            value = getattr(config, key)
            if value is not None and not Path(value).is_absolute():
                setattr(config, key, str((base_dir / value).resolve()))
    return config


class _DuplicateKeyError(yaml.YAMLError):
    """A mapping names the same key twice (PyYAML would keep the last silently)."""


class UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a key repeated within one mapping."""

    def construct_mapping(self, node, deep=False):
        first: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # '<<' merges may override
                continue
            key = self.construct_object(key_node, deep=True)
            line = key_node.start_mark.line + 1
            try:
                if key in first:
                    raise _DuplicateKeyError(f"duplicate key {key!r} at line {line} "
                                             f"(first at line {first[key]})")
                first[key] = line
            except TypeError:  # an unhashable key: construct_mapping reports it
                pass
        return super().construct_mapping(node, deep=deep)


def _yaml_problem(exc: yaml.YAMLError) -> str:
    """One line for a YAML error: what is wrong and where (PyYAML's text spans lines)."""
    if isinstance(exc, _DuplicateKeyError):
        return str(exc)
    mark = getattr(exc, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
    problem = getattr(exc, "problem", None)
    return f"malformed YAML{where}" + (f" ({problem})" if problem else "")


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping, with one-line errors for missing, malformed or ambiguous files."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {path} is a directory, not a YAML file")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=UniqueKeyLoader)  # noqa: S506
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: {_yaml_problem(exc)}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read config: {exc}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of keys")
    return data


def load_config(path: str | Path, overrides: list[str] | None = None) -> RunConfig:
    """Read, layer and validate the config at ``path``; image paths become absolute."""
    path = Path(path)
    raw = load_yaml(path)
    if "sweep" in raw:
        raise ConfigError(f"{path} is a sweep config (it has a 'sweep:' section); run it with "
                          f"'jacreg sweep {path}'")
    if "batch" in raw or isinstance(raw.get("matching"), list):
        raise ConfigError(f"{path} is a batch config (a 'batch:' section or a list of matching "
                          f"images); run it with 'jacreg batch {path}'")
    return resolve(raw, overrides, base_dir=path.parent.resolve())


def to_dict(config: RunConfig) -> dict[str, Any]:
    """The config as plain Python data, suitable for YAML."""
    return config.model_dump(mode="json")


def dump_yaml(config: RunConfig) -> str:
    """The resolved config as YAML text (every key, defaults filled in)."""
    return yaml.safe_dump(to_dict(config), sort_keys=False)


def flattened(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested config data as ``{dotted key: value}``."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(flattened(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def changed_keys(given: dict[str, Any], used: dict[str, Any]) -> list[str]:
    """The keys whose values differ between two nested config dicts, as ``key: old -> new``.

    In the order of ``used`` (the schema's, for dumped configs).
    """
    before, after = flattened(given), flattened(used)
    return [f"{key}: {before.get(key)} -> {value}" for key, value in after.items()
            if before.get(key) != value]


def config_changes(given: RunConfig, used: RunConfig) -> list[str]:
    """:func:`changed_keys` of two configs: what ``auto`` settings changed for a pair."""
    return changed_keys(to_dict(given), to_dict(used))


def blur_schedule(config: RunConfig) -> list[int]:
    """Blur counts of the successive cycles (METHOD section 6).

    Without multi-scale one cycle at ``B``; with it ``B, B - s, ..., 0`` for
    ``schedule: linear`` (``s`` = ``multiscale.step`` or ``max(1, B // 8)``),
    ``B, B // 2, ..., 1, 0`` for ``halving``, or the explicit list.
    """
    top = config.preprocess.blur.count
    ms = config.multiscale
    if not ms.enabled:
        return [top]
    if isinstance(ms.schedule, list):
        if any(b < 0 for b in ms.schedule) or not ms.schedule:
            raise ConfigError("config key 'multiscale.schedule': blur counts must be >= 0")
        return list(ms.schedule)
    if ms.schedule == "halving":
        counts = [top]
        while counts[-1] > 0:
            counts.append(counts[-1] // 2)
        return counts
    step = ms.step or max(1, top // 8)
    counts = list(range(top, 0, -step))
    return counts + [0]


def reference_rows(
    model: type[BaseModel] = RunConfig, prefix: str = ""
) -> list[tuple[str, str, str]]:
    """``(dotted key, default, description)`` for every leaf key, for the README's table."""
    rows = []
    for name, info in model.model_fields.items():
        sub = info.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            rows.extend(reference_rows(sub, f"{prefix}{name}."))
            continue
        default = info.get_default(call_default_factory=True)
        rows.append((f"{prefix}{name}", yaml.safe_dump(default).strip().removesuffix("..."
                                                                                    ).strip(),
                     (info.description or "").replace("|", "\\|")))
    return rows


def reference_markdown() -> str:
    """The README's config table (``python -c "import jacreg.config as c;
    print(c.reference_markdown())"`` regenerates it)."""
    lines = ["| key | default | meaning |", "| --- | --- | --- |"]
    lines += [f"| `{key}` | `{default}` | {text} |" for key, default, text in reference_rows()]
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# the numerical core's plain settings


def core_settings(config: RunConfig) -> CoreSettings:
    """The settings the numerical core reads, as its frozen dataclasses (:mod:`jacreg.core`).

    The one place where the config schema becomes the core's settings: each
    section's fields carry over by name (``optimize`` is the core's step settings).
    """
    return CoreSettings(
        mode=config.mode,
        step=StepSettings.coerce(config.optimize),
        stop=StopSettings.coerce(config.stop),
        preprocess=PreprocessSettings.coerce(config.preprocess),
        multiscale=MultiscaleSettings.coerce(config.multiscale),
    )
