"""Plain settings of the numerical core: small frozen dataclasses, no schema library.

The attribute names are those of the config keys (``optimize.step`` is
``StepSettings.step``, ``optimize.regularization.weight`` is
``StepSettings.regularization.weight``), so the config layer converts a
validated config in one place (:func:`jacreg.config.core_settings`) and the
core never sees the user-facing schema. Defaults are the config's defaults.
The core reads these by attribute only, so any object with the same
attributes works too; :meth:`StepSettings.coerce` turns one into the dataclass
where a copy with changes is made (:func:`dataclasses.replace`).
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from typing import Any

#: The thesis's determinant threshold of 1 on a 0..255 scale, on the [0, 1] scale used here.
THESIS_DAMPING = 1.0 / 255.0**2


def _from_attributes(cls: type, source: Any, nested: dict[str, type] | None = None) -> Any:
    """An instance of dataclass ``cls`` with the same-named attributes of ``source``."""
    if isinstance(source, cls):
        return source
    nested = nested or {}
    values = {}
    for item in fields(cls):
        if item.default is not MISSING and not hasattr(source, item.name):
            values[item.name] = item.default  # a key added later: sources need not have it
            continue
        value = getattr(source, item.name)
        if item.name in nested:
            value = nested[item.name].coerce(value)
        elif isinstance(value, list):
            value = tuple(value)  # frozen settings hold no mutable lists
        values[item.name] = value
    return cls(**values)


@dataclass(frozen=True)
class RegularizationSettings:
    """The neighbour term and step filters (config section ``optimize.regularization``)."""

    weight: float = 2.0
    kind: str = "neighbour-average"
    distance: bool = True
    information: bool = True
    fluid_sigma: float = 0.0
    elastic_sigma: float = 2.5
    scale_with_blur: bool = True
    spring_stiffness: float = 0.5
    information_unit: str = "unit"

    @classmethod
    def coerce(cls, source: Any) -> RegularizationSettings:
        """``source`` itself if it is one, else the settings read from its attributes."""
        return _from_attributes(cls, source)


@dataclass(frozen=True)
class StepSettings:
    """One iteration's objective and step (config section ``optimize``)."""

    step: float = 0.3
    adaptive_step: bool = False
    damping: float = 1e-4
    objective: str = "ngf"
    edge_eps: float = 0.1
    intensity_weight: float = 30.0
    plateau_threshold: float = 0.0
    near_zero: float = 1e-9
    fold_guard: bool = True
    regularization: RegularizationSettings = field(default_factory=RegularizationSettings)
    gradient: str = "central"
    keep_inside: bool = True
    outside: str = "replicate"
    similarity: str = "auto"
    ncc_radius: int = 2
    mi_bins: int = 16
    max_displacement: float = 0.25
    integrator: str = "rk4"
    step_scale: str = "auto"
    step_percentile: float = 50.0
    cost_gradient: str = "analytic"
    compiled: bool = True

    @classmethod
    def coerce(cls, source: Any) -> StepSettings:
        """``source`` itself if it is one, else the settings read from its attributes."""
        return _from_attributes(cls, source, {"regularization": RegularizationSettings})


def settled_step_scale(step_scale: str, decoupled: bool) -> str:
    """``optimize.step_scale`` with ``auto`` decided: ``percentile`` in global mode, else ``unit``.

    The percentile ``P`` of ``|grad c|`` is one figure of the whole mesh; in the local
    modes (``decoupled``) it would let the images inside one region change the steps
    outside it, which the decomposition must not (METHOD section 4), so they take
    unit steps.
    """
    if step_scale != "auto":
        return step_scale
    return "unit" if decoupled else "percentile"


@dataclass(frozen=True)
class StopSettings:
    """The stopping rule of a cycle (config section ``stop``)."""

    patience: int = 10
    max_iterations: int = 500
    tol: float = 1e-3
    stall: int = 0
    net_tol: float = 0.004
    net_tol_downsampled: bool = True

    @classmethod
    def coerce(cls, source: Any) -> StopSettings:
        """``source`` itself if it is one, else the settings read from its attributes."""
        return _from_attributes(cls, source)


@dataclass(frozen=True)
class PeronaMalikSettings:
    """Perona–Malik diffusion (config section ``preprocess.perona_malik``)."""

    iterations: int = 0
    conductance: float = 0.2
    dt: float = 0.2
    function: str = "exponential"
    conductance_scale: str = "absolute"
    apply_to: str = "both"

    @classmethod
    def coerce(cls, source: Any) -> PeronaMalikSettings:
        """``source`` itself if it is one, else the settings read from its attributes."""
        return _from_attributes(cls, source)


@dataclass(frozen=True)
class BlurSettings:
    """The blur passes (config section ``preprocess.blur``)."""

    count: int = 64
    apply_to: str = "both"

    @classmethod
    def coerce(cls, source: Any) -> BlurSettings:
        """``source`` itself if it is one, else the settings read from its attributes."""
        return _from_attributes(cls, source)


@dataclass(frozen=True)
class PreprocessSettings:
    """Preprocessing of the pair (config section ``preprocess``)."""

    perona_malik: PeronaMalikSettings = field(default_factory=PeronaMalikSettings)
    blur: BlurSettings = field(default_factory=BlurSettings)

    @classmethod
    def coerce(cls, source: Any) -> PreprocessSettings:
        """``source`` itself if it is one, else the settings read from its attributes."""
        return _from_attributes(cls, source, {"perona_malik": PeronaMalikSettings,
                                              "blur": BlurSettings})


@dataclass(frozen=True)
class MultiscaleSettings:
    """Coarse-to-fine cycles (config section ``multiscale``)."""

    enabled: bool = True
    step: int | None = 4
    schedule: str | tuple[int, ...] = "linear"
    downsample: bool = True
    downsample_sigma: float = 2.0
    skip_quiet: int = 12
    skip_quiet_levels: bool = True
    blur_on_level: bool = True
    finest_side: int = 512
    scale_step: bool = True
    first_downsample_sigma: float = 1.0

    @classmethod
    def coerce(cls, source: Any) -> MultiscaleSettings:
        """``source`` itself if it is one, else the settings read from its attributes."""
        return _from_attributes(cls, source)


@dataclass(frozen=True)
class CoreSettings:
    """Everything the core reads of a run's config, section by section."""

    mode: str = "global"
    step: StepSettings = field(default_factory=StepSettings)
    stop: StopSettings = field(default_factory=StopSettings)
    preprocess: PreprocessSettings = field(default_factory=PreprocessSettings)
    multiscale: MultiscaleSettings = field(default_factory=MultiscaleSettings)

