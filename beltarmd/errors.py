"""User-facing errors: each names what was wrong and where; the CLIs print them without traceback."""


class BeltarmError(Exception):
    """Base class of errors caused by user input (config, URDF, goals, files, frames, payloads)."""


class ConfigError(BeltarmError):
    """An invalid arm description: the message names the file, key path (and line) and what was expected."""


class TrajectoryFileError(BeltarmError):
    """A trajectory file that cannot be tracked: names the file and the field."""


class GoalError(BeltarmError):
    """A goal the daemon refuses; the message is the reason sent back to the client."""
