"""The project's exception tree: every user-facing failure is a JointsenseError."""


class JointsenseError(Exception):
    """Base of every error the project raises on purpose; the CLI prints it on one line."""


class ConfigError(JointsenseError):
    """A parameter file or value is unknown, malformed or physically impossible."""
