"""Old path jacreg.preprocess, re-exporting jacreg.core; only for merging issue 12, then deleted."""

from .core.preprocess import *  # noqa: F403
