"""The twin's robot: the Panda + 2F-85 in MuJoCo under absolute Cartesian control of the flange."""

from __future__ import annotations

import logging

import numpy as np

from robot import panda
from robot.kinematics import IKConfig, PandaKinematics
from robot.robot import Robot
from robot.safety import SafetyConfig
from robot.sim.world import SimWorld
from robot.types import Action, RobotState

log = logging.getLogger(__name__)


class SimRobot(Robot):
    """Each :meth:`command` is one control tick: safety, IK to joint targets, then ``1/control_hz`` s of physics.

    The IK is the real driver's (:class:`robot.kinematics.PandaKinematics`, damped least squares on the same
    MJCF), so the twin exercises the same path from a flange target to joint targets as the robot.

    Sim time advances with the loop, not with wall time (``advances_own_time``), so a twin episode runs as
    fast as the machine allows; ``RobotEnv`` paces it to wall time only when asked.
    """

    advances_own_time = True

    def __init__(
        self,
        world: SimWorld,
        *,
        control_hz: float = 15.0,
        safety: SafetyConfig | None = None,
        ik: IKConfig | None = None,
        home_speed: float = 0.6,
    ) -> None:
        super().__init__(name="sim robot (MuJoCo twin)", safety=safety)
        self.world = world
        self.control_period = 1.0 / control_hz
        self.ik = PandaKinematics(ik)
        self.home_speed = home_speed
        self.ik_failures = 0

    def _connect(self) -> None:
        self.world.set_arm_targets(self.world.q_arm, self.world.gripper_position)

    def _disconnect(self) -> None:
        pass

    def _read_state(self) -> RobotState:
        w = self.world
        return RobotState(
            joint_positions=w.q_arm,
            joint_velocities=w.qd_arm,
            T_base_flange=w.T_base_flange(),
            gripper_position=w.gripper_position,
            timestamp_ns=w.time_ns,
        )

    def _send(self, action: Action, state: RobotState) -> None:
        result = self.ik.inverse(action.T_base_flange, state.joint_positions)
        if not result.converged and (result.position_error > 1e-3 or result.rotation_error > 1e-2):
            self.ik_failures += 1
            log.debug("IK did not converge: %.4f m, %.4f rad", result.position_error, result.rotation_error)
        q, _ = self.safety.clamp_joint_targets(result.q)
        self.world.set_arm_targets(q, action.gripper_position)
        self.world.advance(self.control_period)

    def _home(self) -> None:
        """Open the gripper and move to DROID's reset posture along a joint-space ramp, then settle."""
        w = self.world
        start = w.q_arm
        goal, _ = self.safety.clamp_joint_targets(panda.HOME_JOINT_POSITIONS)
        duration = max(0.5, float(np.max(np.abs(goal - start))) / self.home_speed)
        steps = int(np.ceil(duration / self.control_period))
        for i in range(1, steps + 1):
            w.set_arm_targets(start + (goal - start) * (i / steps), 0.0)
            w.advance(self.control_period)
        for _ in range(int(2.0 / self.control_period)):
            if np.max(np.abs(w.qd_arm)) < 1e-2 and np.max(np.abs(w.q_arm - goal)) < 1e-3:
                break
            w.advance(self.control_period)

    def _halt(self) -> None:
        self.world.set_arm_targets(self.world.q_arm, self.world.gripper_position)

    def advance(self, seconds: float) -> None:
        """Let sim time pass with the current targets (the robot idles)."""
        self.require_connected()
        self.world.advance(seconds)
