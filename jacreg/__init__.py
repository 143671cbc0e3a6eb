"""jacreg: elastic registration of 2D gray images along the Jacobian nullset.

The public surface is small: :func:`register` runs the whole pipeline on numpy
arrays and returns a :class:`RegistrationResult`; :func:`load_config` and
:func:`run_experiment` do what ``jacreg run`` does.
"""

__version__ = "0.1.0"

from .config import RunConfig, load_config, resolve  # noqa: E402
from .errors import ConfigError, ImageError, JacregError, UsageError  # noqa: E402
from .schedule import RegistrationResult, register  # noqa: E402

__all__ = [
    "ConfigError",
    "ImageError",
    "JacregError",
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
