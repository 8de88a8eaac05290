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
