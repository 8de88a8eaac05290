"""The camera interface."""

from __future__ import annotations

import abc

from robot.device import Device
from robot.types import CameraFrame, CameraRole


class Camera(Device):
    """An RGB-D camera. ``read()`` returns the newest frame, with metric depth and intrinsics."""

    def __init__(self, *, serial: str, role: CameraRole) -> None:
        super().__init__(name=f"camera {serial} ({role.value})")
        self.serial = serial
        self.role = role

    def read(self) -> CameraFrame:
        """The newest frame. Raises ``DeviceNotConnectedError`` before ``connect()``."""
        self.require_connected()
        return self._read()

    @abc.abstractmethod
    def _read(self) -> CameraFrame: ...
