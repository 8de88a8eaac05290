"""The robot interface. Every command goes through the robot's :class:`~robot.safety.SafetyLayer`."""

from __future__ import annotations

import abc

from robot.device import Device
from robot.errors import RobotFaultError
from robot.safety import SafetyConfig, SafetyLayer, SafetyReport
from robot.types import Action, RobotState


class Robot(Device):
    """An arm with a gripper under absolute Cartesian control of the flange.

    Subclasses implement the ``_``-prefixed hooks. The public methods guard the lifecycle and route
    every command through the safety layer, so no subclass can send an unfiltered target.
    """

    def __init__(self, *, name: str, safety: SafetyConfig | None = None) -> None:
        super().__init__(name=name)
        self.safety = SafetyLayer(safety)

    def state(self) -> RobotState:
        """The latest reading of joints, flange pose and gripper."""
        self.require_connected()
        return self._read_state()

    def command(self, action: Action) -> SafetyReport:
        """Filter ``action`` through the safety layer and send it for this control tick (non-blocking).

        Returns the report of what the safety layer did; the report's action is what was sent.
        """
        self.require_connected()
        state = self._read_state()
        report = self.safety.filter(action, state)
        self._send(report.action, state)
        return report

    def home(self) -> None:
        """Open the gripper and move to the home posture (blocking)."""
        self.require_connected()
        if self.safety.stopped:
            raise RobotFaultError(
                f"{self.name}: cannot home while the stop is latched ({self.safety.stop_reason})"
            )
        self._home()

    def stop(self, reason: str = "stop requested") -> None:
        """Latch the stop and hold the current pose. Only :meth:`release_stop` lets commands through again."""
        self.safety.latch_stop(reason)
        if self.is_connected:
            self._halt()

    def release_stop(self) -> None:
        self.safety.release_stop()

    @abc.abstractmethod
    def _read_state(self) -> RobotState: ...

    @abc.abstractmethod
    def _send(self, action: Action, state: RobotState) -> None:
        """Send an already-filtered target; implementations clamp joint targets with ``self.safety``."""

    @abc.abstractmethod
    def _home(self) -> None: ...

    @abc.abstractmethod
    def _halt(self) -> None:
        """Hold the current pose now."""
