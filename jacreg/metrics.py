"""Old path jacreg.metrics, re-exporting jacreg.core; only for merging issue 12, then deleted."""

from .core.metrics import *  # noqa: F403
