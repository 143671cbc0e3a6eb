"""Old path jacreg.render, re-exporting jacreg.core; only for merging issue 12, then deleted."""

from .core.mesh import *  # noqa: F403
