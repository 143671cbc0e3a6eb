"""Old path jacreg.levels, re-exporting jacreg.core; only for merging issue 12, then deleted."""

from .core.mesh import *  # noqa: F403
from .core.pyramid import *  # noqa: F403
