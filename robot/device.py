"""The device lifecycle shared by robots and cameras: ``connect()``, ``disconnect()``, context-manager use."""

from __future__ import annotations

import abc
from types import TracebackType

from robot.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError


class Device(abc.ABC):
    """A piece of hardware (or its twin) with an explicit lifecycle.

    Subclasses implement ``_connect`` and ``_disconnect``; the public methods guard the state so that
    connecting twice or using a disconnected device fails with a clear error.
    """

    def __init__(self, *, name: str) -> None:
        self.name = name
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        if self._connected:
            raise DeviceAlreadyConnectedError(f"{self.name} is already connected; call disconnect() first")
        self._connect()
        self._connected = True

    def disconnect(self) -> None:
        if not self._connected:
            return
        try:
            self._disconnect()
        finally:
            self._connected = False

    def require_connected(self) -> None:
        if not self._connected:
            raise DeviceNotConnectedError(
                f"{self.name} is not connected; call connect() or use it as `with ...:`"
            )

    def __enter__(self):  # noqa: ANN204 - returns the subclass
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.disconnect()

    @abc.abstractmethod
    def _connect(self) -> None: ...

    @abc.abstractmethod
    def _disconnect(self) -> None: ...
