"""jacreg: elastic registration of 2D gray images along the Jacobian nullset.

The public surface is :data:`__all__`; every other module and name is internal
and may change between releases (docs/architecture.md shows the layers).

- :func:`register` runs a method on two arrays and returns a :class:`Registration`
  (the field, the warped image, the metrics, ``warp(image)`` for other images);
- :func:`flow` is the same as arrays in, an ``(H, W, 2)`` displacement out;
- :func:`load_config`, :func:`run_experiment` and :func:`run_sweep` do what
  ``jacreg run`` and ``jacreg sweep`` do;
- the errors: :class:`JacregError` and below it :class:`UsageError`
  (:class:`ConfigError`, :class:`ImageError`) and :class:`RunError`.

Examples
--------
>>> import numpy as np, jacreg
>>> y, x = np.mgrid[0:32, 0:32]
>>> ref = np.exp(-((x - 15) ** 2 + (y - 16) ** 2) / 40.0)
>>> mat = np.exp(-((x - 16) ** 2 + (y - 16) ** 2) / 40.0)
>>> result = jacreg.register(ref, mat, {"preprocess.blur.count": 4, "stop.max_iterations": 60})
>>> result.field.shape, result.metrics["ncc_after"] > result.metrics["ncc_before"]
((32, 32, 2), True)
>>> labels = (mat > 0.5).astype(np.uint8)
>>> sorted(np.unique(result.warp(labels, order=0)).tolist())
[0, 1]
"""

from ._version import __version__
from .config import load_config
from .errors import ConfigError, ImageError, JacregError, RunError, UsageError
from .methods import flow, register
from .result import Registration, RegistrationResult  # noqa: F401 - the old name, one release

__all__ = [
    "ConfigError",
    "ImageError",
    "JacregError",
    "Registration",
    "RunError",
    "UsageError",
    "__version__",
    "flow",
    "load_config",
    "register",
    "run_experiment",
    "run_sweep",
]


def run_experiment(*args, **kwargs):
    """Run a config file's experiment and write its output folder (see :mod:`jacreg.run`)."""
    from .run import run_experiment as _run

    return _run(*args, **kwargs)


def run_sweep(*args, **kwargs):
    """Run a sweep config's grid into one folder (see :mod:`jacreg.sweep`)."""
    from .sweep import run_sweep as _run

    return _run(*args, **kwargs)
