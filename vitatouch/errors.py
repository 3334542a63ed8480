"""Errors a user can act on.

Anything raised as :class:`VitaTouchError` is shown to the user as one line (CLI: on stderr with a
non-zero exit; app: as an operator message). Everything else is a bug and keeps its traceback.
"""


def one_line(text: object) -> str:
    """A message as one line (drivers and libraries add hints and tracebacks on lines of their own)."""
    return " ".join(str(text).split())


class VitaTouchError(Exception):
    """A problem with the user's input or environment, explained in one sentence."""


class ImageError(VitaTouchError):
    """An image that cannot be used: missing, empty, corrupt, too large or of the wrong kind."""


class CalibrationError(VitaTouchError):
    """A calibration that cannot be fitted, loaded or applied."""


class SensorError(VitaTouchError):
    """A tactile sensor or camera that cannot be found, opened or read."""
