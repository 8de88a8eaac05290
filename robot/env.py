"""``RobotEnv``: one robot, its cameras and their extrinsics, stepped at a fixed rate."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping, Sequence
from types import TracebackType

from robot.agent import Agent
from robot.camera import Camera
from robot.errors import ConfigError
from robot.mounts import CameraMount
from robot.rate import LoopStats, RateKeeper
from robot.robot import Robot
from robot.safety import SafetyReport
from robot.types import Action, CameraRole, Observation

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Attributes:
    control_hz: the control rate (FP3 and DROID: 15 Hz).
    realtime: pace the loop to wall time. ``None`` lets the robot decide: real robots always pace,
        the twin advances its own time with the loop and does not unless asked.
    """

    control_hz: float = 15.0
    realtime: bool | None = None

    def __post_init__(self) -> None:
        if not 0 < self.control_hz <= 1000:
            raise ConfigError(f"env.control_hz must be in (0, 1000], got {self.control_hz}")


class RobotEnv:
    """Composes a robot, its cameras and their mounts into ``observe()`` and ``step(action)``.

    ``step`` sends the action through the robot's safety layer and then waits for the next tick.
    Use as a context manager: connecting connects every device (and disconnects the ones already
    connected if one fails); leaving disconnects all of them.
    """

    def __init__(
        self,
        *,
        robot: Robot,
        cameras: Sequence[Camera],
        mounts: Mapping[CameraRole, CameraMount],
        config: EnvConfig | None = None,
    ) -> None:
        self.config = config or EnvConfig()
        roles = [c.role for c in cameras]
        if len(set(roles)) != len(roles):
            raise ConfigError(f"each camera role may appear once, got {[r.value for r in roles]}")
        missing = [r.value for r in roles if r not in mounts]
        if missing:
            raise ConfigError(f"no extrinsics for camera role(s) {missing}: calibrate them (fp3 calibrate)")
        self.robot = robot
        self.cameras = list(cameras)
        self.mounts = dict(mounts)
        realtime = self.config.realtime
        if realtime is None:
            realtime = not getattr(robot, "advances_own_time", False)
        self.rate = RateKeeper(self.config.control_hz, realtime=realtime)

    def connect(self) -> None:
        done: list[Robot | Camera] = []
        try:
            for device in [self.robot, *self.cameras]:
                device.connect()
                done.append(device)
        except BaseException:
            for device in reversed(done):
                device.disconnect()
            raise
        self.rate.start()

    def disconnect(self) -> None:
        for device in [*self.cameras, self.robot]:
            try:
                device.disconnect()
            except Exception:  # noqa: BLE001 - keep disconnecting the others
                log.exception("error while disconnecting %s", device.name)

    def __enter__(self) -> RobotEnv:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.disconnect()

    def observe(self, instruction: str = "") -> Observation:
        """The robot state, the newest frame of every camera, and each camera's pose at this instant."""
        state = self.robot.state()
        frames = {camera.role: camera.read() for camera in self.cameras}
        T_base_cam = {role: mount.T_base_cam(state.T_base_flange) for role, mount in self.mounts.items()}
        return Observation(
            robot=state,
            frames=frames,
            T_base_cam={r: T_base_cam[r] for r in frames},
            timestamp_ns=state.timestamp_ns,
            instruction=instruction,
        )

    def step(self, action: Action) -> SafetyReport:
        """Send ``action`` for this tick (through the safety layer), then wait for the next tick."""
        report = self.robot.command(action)
        self.rate.wait()
        return report

    def reset(self) -> None:
        """Home the robot and restart the loop timing."""
        self.robot.home()
        self.rate.start()

    def stats(self) -> LoopStats:
        return self.rate.stats()


def run_episode(
    env: RobotEnv,
    agent: Agent,
    *,
    max_steps: int,
    instruction: str = "",
    on_step: Callable[[int, Observation, Action, SafetyReport], bool | None] | None = None,
) -> int:
    """Run ``agent`` in ``env`` for up to ``max_steps`` ticks; returns the number of ticks run.

    ``on_step(step, observation, action, report)`` is called after each tick and may return True to end
    the episode early.
    """
    steps = 0
    for steps in range(1, max_steps + 1):
        obs = env.observe(instruction)
        action = agent.act(obs)
        report = env.step(action)
        if on_step is not None and on_step(steps, obs, action, report):
            break
    return steps
