"""Bus and protocol errors, in the project's one exception tree."""

from firmware_py.errors import ConfigError, JointsenseError

__all__ = ["BusError", "ConfigError", "DriveStateError", "JointsenseError", "ProtocolError",
           "Terminated", "UsageError"]


class BusError(JointsenseError):
    """The CAN bus cannot be opened or has gone away."""


class ProtocolError(JointsenseError):
    """A frame is missing from the DBC, malformed, or out of range."""


class UsageError(JointsenseError):
    """A command-line argument is out of range or inconsistent."""


class DriveStateError(JointsenseError):
    """The drive is not in the state the run needs (disabled, faulted, wrong mode)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process was so that every record is closed on the way out."""
