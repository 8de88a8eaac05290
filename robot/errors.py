"""Specific exceptions of the hardware contract."""


class RobotError(RuntimeError):
    """Base class of every error raised by a robot, camera or environment."""


class DeviceNotConnectedError(RobotError):
    """A device was used before ``connect()`` or after ``disconnect()``."""


class DeviceAlreadyConnectedError(RobotError):
    """``connect()`` was called on a device that is already connected."""


class ConfigError(RobotError, ValueError):
    """A configuration value is missing or out of range; the message says which and where to set it."""


class RobotFaultError(RobotError):
    """The robot or its controller stopped working; the message names the host and what to check."""


class CameraError(RobotError):
    """A camera failed to deliver frames; the message names the camera."""


class MissingDependencyError(RobotError, ImportError):
    """An optional SDK is not installed; the message says how to install it."""


class DataError(RuntimeError):
    """Base class of the errors of recorded data files (raw episodes here; processed ones in ``fp3.data``)."""


class EpisodeFormatError(DataError, ValueError):
    """A raw or processed episode file is missing a key, has a wrong shape, or cannot be read."""


class EpisodeStateError(DataError):
    """An episode writer was used after close/discard, or asked to do something out of order."""
