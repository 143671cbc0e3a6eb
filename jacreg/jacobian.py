"""Old path jacreg.jacobian, re-exporting jacreg.core; only for merging issue 12, then deleted."""

from .core.objectives import *  # noqa: F403
from .core.sampling import *  # noqa: F403
