"""tiltlink's own error types. A user's mistake is one of these, never a traceback."""


class TiltlinkError(Exception):
    """Base of every error tiltlink raises on purpose."""


class ConfigError(TiltlinkError):
    """A setting (file, key, value) or a command-line argument is wrong. Exit code 2."""


class InputError(TiltlinkError):
    """An input file (CSV, recording) is missing or malformed; the message names file and line."""


class DriverError(TiltlinkError):
    """The sensor cannot be opened or read (unplugged, read error, device gone)."""


class OutputError(TiltlinkError):
    """An output (MAVLink link, Rerun sink) cannot be opened."""


__all__ = [
    "ConfigError",
    "DriverError",
    "InputError",
    "OutputError",
    "TiltlinkError",
]
