"""Experiment configuration: schema, defaults, presets and validation.

A config is read from YAML, layered as ``defaults < preset < file < --set`` and
validated by pydantic models whose fields are the documented keys. Errors come
out as one line naming the dotted key, with a ``difflib`` suggestion for typos.
"""

from __future__ import annotations

import copy
import difflib
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .core.settings import (
    CoreSettings,
    MultiscaleSettings,
    PreprocessSettings,
    StepSettings,
    StopSettings,
)
from .errors import ConfigError

ApplyTo = Literal["both", "reference", "matching", "none"]
Mode = Literal["global", "local-rigid", "local-non-rigid"]
Method = Literal["jacobian", "opencv-dis", "opencv-farneback", "simpleitk-demons"]
Prealign = Literal["none", "translation", "rigid", "similarity", "affine"]

#: The thesis's determinant threshold of 1 on a 0..255 scale, on the [0, 1] scale used here.
THESIS_DAMPING = 1.0 / 255.0**2


class _Section(BaseModel):
    # inf and NaN are refused for every float key: they would turn node positions into NaN
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class PeronaMalikConfig(_Section):
    iterations: int = Field(0, ge=0, le=100_000, description="Perona–Malik iterations (0 = off).")
    conductance: float = Field(0.2, gt=0, le=1e3, description="Conductance K (edge threshold).")
    dt: float = Field(0.2, gt=0, le=0.25, description="Explicit time step (stable up to 0.25).")
    function: Literal["exponential", "rational"] = Field(
        "exponential", description="Edge-stopping g(s): exp(-(s/K)^2) or 1/(1+(s/K)^2)."
    )
    conductance_scale: Literal["absolute", "relative"] = Field(
        "absolute",
        description="K on the [0, 1] intensity scale, or relative to the RMS gradient (ITK).",
    )
    apply_to: ApplyTo = Field("both", description="Which images are filtered.")


class BlurConfig(_Section):
    count: int = Field(64, ge=0, le=10_000, description="Passes of a 3x3 Gaussian (blur count B).")
    apply_to: ApplyTo = Field("both", description="Which images are blurred.")


class PreprocessConfig(_Section):
    perona_malik: PeronaMalikConfig = Field(default_factory=PeronaMalikConfig)
    blur: BlurConfig = Field(default_factory=BlurConfig)


class MultiscaleConfig(_Section):
    enabled: bool = Field(True, description="Coarse-to-fine cycles over decreasing blur counts.")
    step: int | None = Field(
        4, ge=1, description="Blur decrement per cycle (None: max(1, B // 8))."
    )
    schedule: Literal["linear", "halving"] | Annotated[
        list[Annotated[int, Field(ge=0, le=10_000)]], Field(min_length=1)
    ] = Field(
        "linear", description="'linear' (B, B-s, ..., 0), 'halving', or an explicit list."
    )
    downsample: bool = Field(
        True,
        description="Run blurred cycles on a mesh downsampled by a power of two (see "
        "downsample_sigma); off in the thesis preset.",
    )
    downsample_sigma: float = Field(
        2.0,
        gt=0,
        le=1e3,
        description="Downsample a cycle by f only while its blur sqrt(B/2) spans at least "
        "this many coarse pixels.",
    )


class RegularizationConfig(_Section):
    weight: float = Field(2.0, ge=0, le=1e6,
                          description="lambda: weight of the neighbour term (0 = off).")
    kind: Literal["neighbour-average", "gaussian", "spring"] = Field(
        "neighbour-average",
        description="Neighbour term: the thesis's weighted 8-neighbour average, none "
        "('gaussian': the sigmas alone), or springs. The sigmas apply with every kind.",
    )
    distance: bool = Field(True, description="Use the distance weight 1/|p_n - p_k|.")
    information: bool = Field(True, description="Use the information weight |gM_n|/|d_n|.")
    fluid_sigma: float = Field(0.0, ge=0, le=500,
                               description="Gaussian sigma (px) on the step field.")
    elastic_sigma: float = Field(2.5, ge=0, le=500,
                                 description="Gaussian sigma (px) on the displacement.")
    scale_with_blur: bool = Field(
        True,
        description="Widen both sigmas by the blur of each cycle: sqrt(sigma^2 + B/2).",
    )
    spring_stiffness: float = Field(
        0.5, ge=0, le=1, description="Spring kind: pull toward the neighbours' mean offset."
    )
    information_unit: Literal["unit", "8-bit"] = Field(
        "unit",
        description="Intensity unit of the information weight |gM_n|/|d_n|: the [0, 1] "
        "scale, or 8-bit 0..255 as in the thesis (1/255 of it).",
    )


class OptimizeConfig(_Section):
    step: float = Field(0.5, gt=0, le=10, description="RK4 step length h in pixels.")
    adaptive_step: bool = Field(
        False, description="Per-node h: halve when a node's step reverses, regrow up to step."
    )
    damping: float = Field(
        THESIS_DAMPING, ge=0, le=1e6,
        description="d_ref of w_d = min(|d|/d_ref, 1); 0 disables damping."
    )
    objective: Literal["determinant", "normalized-determinant", "ngf", "ngf-relative"] = Field(
        "ngf",
        description="Cost per node: det, det of edge-normalised gradients, or NGF 1 - cos^2 "
        "(ngf-relative: edge_eps a fraction of each image's mean gradient norm, so "
        "contrast-invariant).",
    )
    edge_eps: float = Field(
        0.1, ge=1e-6, le=1e3, description="eps of the edge normalisation g / sqrt(|g|^2 + eps^2)."
    )
    intensity_weight: float = Field(
        30000.0, ge=0, le=1e6,
        description="Weight of an added intensity term (R(p) - M_k)^2 (0 = off)."
    )
    plateau_threshold: float = Field(
        0.0, ge=0, le=1e3,
        description="Gradient norm below which a position neither attracts nor holds."
    )
    near_zero: float = Field(
        1e-9, ge=0, le=1e3,
        description="|d| below this is the near-zero class (no sign, no crossing)."
    )
    fold_guard: bool = Field(True, description="Shorten steps that would flip a mesh triangle.")
    regularization: RegularizationConfig = Field(default_factory=RegularizationConfig)
    gradient: Literal["central", "forward"] = Field(
        "central",
        description="Image gradients: central differences, or forward ones (zero on the "
        "last row and column) as in the thesis.",
    )
    keep_inside: bool = Field(
        True, description="Keep nodes within a margin of the image (a tenth of a side, >= 2 px)."
    )
    outside: Literal["replicate", "zero"] = Field(
        "replicate",
        description="What the reference's fields read outside the image: the border's values, "
        "or zero (the thesis preset: a node that leaves the image stops).",
    )
    similarity: Literal["ssd", "ncc", "mi"] = Field(
        "ssd",
        description="Intensity term weighted by intensity_weight: SSD (R(p) - M_k)^2, local "
        "NCC^2 (ANTs CC) or mutual information (Mattes); ncc and mi work across modalities.",
    )
    ncc_radius: int = Field(2, ge=1, le=50, description="Window radius (px) of similarity: ncc.")
    mi_bins: int = Field(16, ge=4, le=256, description="Histogram bins per image (similarity mi).")
    max_displacement: float = Field(
        0.25, ge=0, le=10,
        description="Nodes travel at most this fraction of the image side (0 = no bound).",
    )


class StopConfig(_Section):
    patience: int = Field(10, ge=0, description="SAD rises tolerated per cycle before stopping.")
    max_iterations: int = Field(500, ge=1, le=1_000_000, description="Iterations per cycle.")
    tol: float = Field(1e-3, ge=0, le=1e3,
                       description="Stop a cycle when mean |v| (px) falls below.")


class OutputConfig(_Section):
    folder: str | None = Field(None, description="Output folder (the CLI's -o wins).")
    snapshots: int = Field(0, ge=0, description="Save the mesh every N iterations (0 = off).")
    pictures: Literal["all", "basic", "none"] = Field(
        "all", description="Pictures drawn: all, basic or none (see the output folder list)."
    )
    report: bool = Field(
        True, description="Write report.html (a page of the pictures and numbers) last."
    )


class RunConfig(_Section):
    """A whole experiment; see the README's config reference for every key."""

    preset: Literal["thesis", "default"] | None = Field(
        None, description="Named settings layered under the file: 'thesis' or 'default'."
    )
    reference: str | None = Field(None, description="Reference (fixed) image path.")
    matching: str | None = Field(None, description="Matching (moving) image path.")
    ground_truth: str | None = Field(None, description="Optional .npy field (H, W, 2).")
    mode: Mode = Field("global", description="global, local-rigid or local-non-rigid.")
    method: Method = Field("jacobian", description="jacobian or a baseline.")
    prealign: Prealign = Field(
        "none",
        description="Global transform estimated first (none, translation, rigid, similarity, "
        "affine); the registration starts from it and every output is of the composed map.",
    )
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig)
    multiscale: MultiscaleConfig = Field(default_factory=MultiscaleConfig)
    optimize: OptimizeConfig = Field(default_factory=OptimizeConfig)
    stop: StopConfig = Field(default_factory=StopConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)


class BatchConfig(_Section):
    """The ``batch:`` section of a ``jacreg batch`` config (not a key of a single run)."""

    reference: Literal["fixed", "previous"] = Field(
        "fixed", description="fixed: every frame to `reference`; previous: frame k to frame "
        "k-1 (the first to `reference`), the fields composed back to `reference`."
    )


#: Settings layered under a config file by ``preset:``.
PRESETS: dict[str, dict[str, Any]] = {
    # The thesis's chapter-5 settings: ITK's relative Perona-Malik conductance 0.2
    # (K_eff = sqrt(2) 0.2 x the RMS gradient, exponential edge stop, ITK's stable 2-D
    # time step 0.125), 32 blur passes with multi-scale, forward-difference gradients,
    # the 8-neighbour weighted average with both weights (the information weight in
    # 8-bit units), no fold guard, nodes free to leave the image, and a node per pixel
    # in every cycle (no downsampled cycles).
    "thesis": {
        "prealign": "none",
        "preprocess": {
            "perona_malik": {"conductance": 0.2, "conductance_scale": "relative",
                             "dt": 0.125, "function": "exponential"},
            "blur": {"count": 32},
        },
        "multiscale": {"enabled": True, "schedule": "linear", "step": None, "downsample": False},
        "stop": {"patience": 10, "max_iterations": 500, "tol": 1e-3},
        "optimize": {
            "objective": "determinant",
            "step": 0.5,
            "damping": THESIS_DAMPING,
            "plateau_threshold": 0.0,
            "intensity_weight": 0.0,
            "adaptive_step": False,
            "fold_guard": False,
            "near_zero": 1e-9,
            "gradient": "forward",
            "keep_inside": False,
            "outside": "zero",
            "max_displacement": 0.0,
            "regularization": {
                "kind": "neighbour-average",
                "weight": 1.0,
                "distance": True,
                "information": True,
                "fluid_sigma": 0.0,
                "elastic_sigma": 0.0,
                "scale_with_blur": False,
                "information_unit": "8-bit",
            },
        },
    },
    "default": {},
}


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
        for key in ("reference", "matching", "ground_truth"):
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
