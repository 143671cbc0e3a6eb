"""Old path jacreg.nullset, re-exporting jacreg.core; only for merging issue 12, then deleted."""

from .core.nullset import *  # noqa: F403
