"""Exception hierarchy of jacreg.

Every error a user can cause derives from :class:`JacregError`. The CLI turns
:class:`UsageError` subclasses into one line on stderr and exit status 2, and
:class:`RunError` into one line and exit status 1. Nothing else is caught, so a
genuine bug still shows its traceback.
"""


class JacregError(Exception):
    """Base class of every error jacreg raises on purpose."""


class UsageError(JacregError):
    """The user's input is wrong; fixing the input fixes the problem (exit 2)."""


class ConfigError(UsageError):
    """A config file is malformed, names an unknown key, or holds a bad value."""


class ImageError(UsageError):
    """An image is missing, unreadable, of the wrong kind or holds no information."""


class OutputExistsError(UsageError):
    """The output folder exists and ``--force`` was not given."""


class OutputFolderError(UsageError):
    """The output folder is one jacreg never writes into (the current or home folder, one
    holding the inputs, ...) or cannot use (read-only, no permission)."""


class OutputInUseError(UsageError):
    """Another jacreg process is writing the same output folder."""


class MissingExtraError(UsageError):
    """An optional dependency is needed for the requested feature."""


class RunError(JacregError):
    """A run failed for a reason other than bad input (exit 1)."""


class JacregWarning(UserWarning):
    """A run finished, but its result is probably not what the user wants.

    The library emits it with :func:`warnings.warn`; the CLI shows it as one
    ``jacreg: warning: ...`` line on stderr.
    """


class JacregNotice(UserWarning):
    """How an input was read (frame, channels, intensity scale): the CLI's ``jacreg: note:``."""
