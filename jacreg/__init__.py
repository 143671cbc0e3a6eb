"""jacreg: elastic registration of 2D gray images along the Jacobian nullset.

The public surface is small: :func:`register` runs the whole pipeline on numpy
arrays and returns a :class:`Registration`; :func:`load_config` and
:func:`run_experiment` do what ``jacreg run`` does.
"""

from ._version import __version__
from .config import RunConfig, load_config, resolve
from .errors import ConfigError, ImageError, JacregError, UsageError
from .methods import register
from .result import Registration, RegistrationResult

__all__ = [
    "ConfigError",
    "ImageError",
    "JacregError",
    "Registration",
    "RegistrationResult",
    "RunConfig",
    "UsageError",
    "__version__",
    "load_config",
    "register",
    "resolve",
    "run_experiment",
]


def run_experiment(*args, **kwargs):
    """Run a config file's experiment and write its output folder (see :mod:`jacreg.run`)."""
    from .run import run_experiment as _run

    return _run(*args, **kwargs)
