"""Scripted agents: follow a list of flange waypoints, as a teleoperator would, through the same contract."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from robot.geometry import FloatArray
from robot.types import Action, Observation


@dataclasses.dataclass(frozen=True)
class Waypoint:
    """A flange target (base frame) reached by straight-line interpolation over ``duration`` seconds.

    Attributes:
        T_base_flange: (4, 4) the target pose.
        gripper_position: gripper target in [0, 1] once the waypoint starts (0 open).
        duration: seconds to go from the previous waypoint to this one.
        hold: seconds to stay once there (e.g. to let the gripper close).
        label: printed as the phase name.
    """

    T_base_flange: FloatArray
    gripper_position: float
    duration: float
    hold: float = 0.0
    label: str = ""


class WaypointAgent:
    """Interpolates from the pose at reset through each waypoint, one control tick at a time.

    Args:
        waypoints: the path.
        control_hz: the loop rate (ticks per second), to turn durations into ticks.
    """

    def __init__(self, waypoints: Sequence[Waypoint], *, control_hz: float = 15.0) -> None:
        if not waypoints:
            raise ValueError("a scripted path needs at least one waypoint")
        self.waypoints = list(waypoints)
        self.control_hz = control_hz
        self._start: FloatArray | None = None
        self._tick = 0
        self.phase = ""

    def reset(self) -> None:
        self._start = None
        self._tick = 0
        self.phase = ""

    @property
    def done(self) -> bool:
        return self._start is not None and self._tick >= self.total_ticks

    @property
    def total_ticks(self) -> int:
        return sum(self._ticks(w.duration) + self._ticks(w.hold) for w in self.waypoints)

    def act(self, observation: Observation) -> Action:
        if self._start is None:
            self._start = observation.robot.T_base_flange.copy()
        tick = self._tick
        self._tick += 1
        previous = self._start
        for w in self.waypoints:
            move, hold = self._ticks(w.duration), self._ticks(w.hold)
            if tick < move + hold:
                self.phase = w.label
                s = min(1.0, (tick + 1) / move) if move else 1.0
                s = 0.5 - 0.5 * np.cos(np.pi * s)  # ease in and out
                return Action(
                    T_base_flange=_interpolate(previous, w.T_base_flange, s),
                    gripper_position=w.gripper_position,
                )
            tick -= move + hold
            previous = w.T_base_flange
        last = self.waypoints[-1]
        self.phase = last.label
        return Action(T_base_flange=last.T_base_flange.copy(), gripper_position=last.gripper_position)

    def _ticks(self, seconds: float) -> int:
        return int(round(seconds * self.control_hz))


def _interpolate(T_a: FloatArray, T_b: FloatArray, s: float) -> FloatArray:
    T = np.eye(4)
    T[:3, 3] = (1 - s) * T_a[:3, 3] + s * T_b[:3, 3]
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T_a[:3, :3], T_b[:3, :3]])))
    T[:3, :3] = slerp([s]).as_matrix()[0]
    return T
