"""The package's exception hierarchy.

The CLI maps ``UsageError`` and its subclasses (``ConfigError``; ``TopicError``, a configured
topic absent or of the wrong type; ``ModelError``, a URDF or joint/frame choice deflect cannot
use) to exit status 2, and every other ``DeflectError`` (``RecordingError``, ...) to exit
status 1, printing the message as one line.
"""


class DeflectError(Exception):
    """Base of every error deflect raises on purpose."""


class UsageError(DeflectError):
    """A config or command-line problem: exit status 2."""


class ConfigError(UsageError):
    """A config key with a bad value, an unknown key, a missing key."""


class RecordingError(DeflectError):
    """A recording that cannot be read: missing, unknown format, damaged."""


class TopicError(UsageError):
    """A configured topic that is absent or of the wrong type for its role."""


class ModelError(UsageError):
    """A URDF or joint/frame selection that deflect cannot use."""
