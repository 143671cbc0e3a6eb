"""Old path jacreg.optimize, re-exporting jacreg.core; only for merging issue 12, then deleted."""

from .core.mesh import *  # noqa: F403
from .core.optimizer import *  # noqa: F403
from .core.regularizers import *  # noqa: F403
