"""Specific exceptions of the calibration package."""

from __future__ import annotations


class CalibrationError(RuntimeError):
    """Base class of calibration failures; the message says what went wrong and what to do."""


class NotEnoughViewsError(CalibrationError):
    """Too few usable (flange pose, board pose) pairs to solve or to validate."""


class DegeneratePosesError(CalibrationError):
    """The flange poses do not constrain the hand-eye problem (no rotation, or rotations about one axis)."""


class CalibrationRejectedError(CalibrationError):
    """A solved calibration is outside the thresholds and was not saved (``force`` saves it anyway)."""


class CalibrationFileError(CalibrationError, ValueError):
    """A calibration file is missing, unreadable or malformed; the message names the file and the field."""
