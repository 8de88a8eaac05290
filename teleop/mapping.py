"""The Quest 2 controller -> robot mapping of DROID's ``VRPolicy``, as a pure state machine (no thread, no SDK).

Source: droid-dataset/droid ``droid/controllers/oculus_controller.py`` and ``droid/robot_ik/robot_ik_solver.py``
(reference/droid-stack.md 1.3 and 3.2). What it does, in DROID's words and with DROID's numbers:

- **Frames.** oculus_reader gives each controller's pose in the headset frame (OpenXR: y up, -z forward, metres).
  ``T_vr = G @ V @ T_controller`` where ``V`` ("vr_to_global") is the inverse of the controller pose latched
  when "forward" was defined, and ``G`` ("global_to_env") is the signed permutation ``rmat_reorder =
  [-2, -1, -3, 4]``: base x = -vr y, base y = -vr x, base z = -vr z.
- **Forward.** ``V`` follows the controller until the grip is held or the joystick is clicked, then latches;
  clicking the joystick re-arms it, so the operator can re-define "forward" by pointing and clicking.
- **Clutch.** Motion is enabled only while the grip is held. Each press (and each release) re-anchors: the
  robot's measured flange pose and the controller pose at that moment become the origins, and the robot
  follows the controller's motion *relative to its own origin*.
- **Per tick.** The position error ``(p_vr - p_vr0) - (p_robot - p_robot0)`` and the rotation error
  ``(q_vr q_vr0^-1)(q_robot q_robot0^-1)^-1`` (as extrinsic Euler "xyz") are scaled by the gains (5, 2),
  norm-limited to 1 and multiplied by the per-tick limits (0.075 m, 0.15 rad): the same step DROID's
  ``cartesian_velocity`` action makes. The gripper error ``1.5 * trigger - gripper`` is scaled by 3, limited to
  1 and multiplied by 0.25 per tick, so the gripper settles at ``min(1.5 * trigger, 1)``.

What differs, on purpose: the output is the *absolute* flange target that this step reaches (our action
space, DROID's ``cartesian_position``) rather than a normalised velocity; releasing the grip *freezes* the last
target (DROID sends zero velocity, which re-reads the sagging measured pose every tick); and a headset that
sends no new message for ``headset_timeout_s`` stops motion (DROID only shows "controller off" after 5 s), and
motion resumes only from a fresh anchor.

Frames and units: poses are 4x4 float64 ``T_base_flange`` in the Panda base frame (x forward, y left, z up);
metres, radians, seconds (``now`` is any monotonic clock in seconds); gripper in [0, 1], 0 open.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from robot.errors import ConfigError
from robot.geometry import FloatArray, make_pose
from robot.types import Action, RobotState

#: DROID's controller-to-robot axis remap (``VRPolicy(rmat_reorder=...)``).
DROID_RMAT_REORDER: tuple[int, int, int, int] = (-2, -1, -3, 4)


def reorder_matrix(vec: Sequence[int]) -> FloatArray:
    """The signed permutation matrix of DROID's ``vec_to_reorder_mat``: row i has ``sign(v_i)`` at column ``|v_i|-1``."""
    n = len(vec)
    X = np.zeros((n, n))
    for i, v in enumerate(vec):
        j = int(abs(v)) - 1
        if not 0 <= j < n or v == 0:
            raise ConfigError(f"rmat_reorder entry {v!r} must be a signed 1-based index into {n} axes")
        X[i, j] = float(np.sign(v))
    if not np.allclose(np.abs(X).sum(axis=0), 1.0):
        raise ConfigError(f"rmat_reorder {list(vec)} must use every axis exactly once")
    return X


@dataclasses.dataclass(frozen=True)
class MappingConfig:
    """The controller -> robot mapping (defaults: DROID's ``VRPolicy`` and ``RobotIKSolver`` values).

    Attributes:
        right_controller: use the right controller (grip ``RG``, joystick ``RJ``, trigger ``rightTrig``,
            success ``A``, failure ``B``); False: the left one (``LG``, ``LJ``, ``leftTrig``, ``X``, ``Y``).
        rmat_reorder: DROID's signed axis permutation from the VR frame to the robot base frame.
        spatial_coeff: metres of robot motion per metre of hand motion.
        pos_action_gain: position error (m) -> normalised velocity gain (DROID: 5).
        rot_action_gain: rotation error (rad, Euler "xyz") -> normalised velocity gain (DROID: 2).
        gripper_action_gain: gripper error -> normalised velocity gain (DROID: 3).
        gripper_trigger_scale: the trigger is scaled by this before it is compared with the gripper (DROID: 1.5,
            so two thirds of the trigger close the gripper fully).
        max_lin_vel, max_rot_vel, max_gripper_vel: norm limits of the normalised velocities (DROID: 1).
        max_lin_delta: metres per control tick at full velocity (DROID: 0.075).
        max_rot_delta: radians per control tick at full velocity (DROID: 0.15).
        max_gripper_delta: gripper change per control tick at full velocity (DROID: 0.25).
        headset_timeout_s: no new message for longer than this stops motion (DROID reports "controller off"
            after 5 s but keeps moving; we stop after half a second, about 36 headset frames).
    """

    right_controller: bool = True
    rmat_reorder: tuple[int, ...] = DROID_RMAT_REORDER
    spatial_coeff: float = 1.0
    pos_action_gain: float = 5.0
    rot_action_gain: float = 2.0
    gripper_action_gain: float = 3.0
    gripper_trigger_scale: float = 1.5
    max_lin_vel: float = 1.0
    max_rot_vel: float = 1.0
    max_gripper_vel: float = 1.0
    max_lin_delta: float = 0.075
    max_rot_delta: float = 0.15
    max_gripper_delta: float = 0.25
    headset_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        reorder_matrix(self.rmat_reorder)
        for name in (
            "spatial_coeff",
            "pos_action_gain",
            "rot_action_gain",
            "gripper_action_gain",
            "gripper_trigger_scale",
            "max_lin_vel",
            "max_rot_vel",
            "max_gripper_vel",
            "max_lin_delta",
            "max_rot_delta",
            "max_gripper_delta",
            "headset_timeout_s",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"teleop.{name} must be a positive number, got {value}")

    # Button names of the chosen controller.
    @property
    def grip_key(self) -> str:
        return "RG" if self.right_controller else "LG"

    @property
    def joystick_key(self) -> str:
        return "RJ" if self.right_controller else "LJ"

    @property
    def trigger_key(self) -> str:
        return "rightTrig" if self.right_controller else "leftTrig"

    @property
    def success_key(self) -> str:
        return "A" if self.right_controller else "X"

    @property
    def failure_key(self) -> str:
        return "B" if self.right_controller else "Y"

    @property
    def pose_key(self) -> str:
        return "r" if self.right_controller else "l"


def _limit_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


def droid_step(
    T_current: FloatArray,
    position_error: FloatArray,
    rotation_error: FloatArray,
    config: MappingConfig,
) -> FloatArray:
    """The flange target one tick from ``T_current`` that DROID's normalised-velocity pipeline would command.

    Args:
        T_current: (4, 4) measured flange pose, base frame.
        position_error: (3,) metres, base frame, still to go.
        rotation_error: (3, 3) rotation still to go, applied on the left (base frame): goal = E @ R_current.
        config: gains and per-tick limits.
    """
    lin = _limit_norm(np.asarray(position_error, float) * config.pos_action_gain, config.max_lin_vel)
    euler = Rotation.from_matrix(rotation_error).as_euler("xyz")
    rot = _limit_norm(euler * config.rot_action_gain, config.max_rot_vel)
    # VRPolicy clips every element to [-1, 1]; the robot then norm-limits each part to 1 and scales it.
    lin = _limit_norm(np.clip(lin, -1.0, 1.0), 1.0) * config.max_lin_delta
    rot = _limit_norm(np.clip(rot, -1.0, 1.0), 1.0) * config.max_rot_delta
    R_new = Rotation.from_euler("xyz", rot).as_matrix() @ T_current[:3, :3]
    return make_pose(R_new, T_current[:3, 3] + lin)


def droid_gripper_step(current: float, goal: float, config: MappingConfig) -> float:
    """The gripper position one tick from ``current`` toward ``goal`` (both in [0, 1]) under DROID's gains."""
    v = float(
        np.clip(
            (goal - current) * config.gripper_action_gain, -config.max_gripper_vel, config.max_gripper_vel
        )
    )
    v = float(np.clip(v, -1.0, 1.0))
    return float(np.clip(current + v * config.max_gripper_delta, 0.0, 1.0))


@dataclasses.dataclass(frozen=True)
class TeleopCommand:
    """One tick of the mapping's output.

    Attributes:
        action: the absolute flange target and gripper position to send this tick.
        movement_enabled: the grip is held and the headset is live (DROID's ``movement_enabled``).
        controller_on: a new headset message arrived within the timeout (DROID's ``controller_on``).
        target_T_base_flange: the origin-anchored goal the robot is converging to (DROID's
            ``target_cartesian_position``), or None when not moving.
        target_gripper_position: the trigger value (DROID's ``target_gripper_position``), or None.
        message: why the robot is not moving, for the operator ("" when it is).
    """

    action: Action
    movement_enabled: bool
    controller_on: bool
    target_T_base_flange: FloatArray | None = None
    target_gripper_position: float | None = None
    message: str = ""


class ControllerMapping:
    """DROID's ``VRPolicy`` state machine, fed readings by :meth:`update` and queried per tick by :meth:`command`.

    :meth:`update` is what DROID's 50 Hz reader thread does with each read; :meth:`command` is
    ``VRPolicy.forward``. Neither blocks or reads a clock: the caller passes ``now`` (monotonic seconds), so
    a recorded sequence replays exactly. Not thread-safe by itself; :class:`teleop.oculus.OculusAgent` locks.
    """

    def __init__(self, config: MappingConfig | None = None) -> None:
        self.config = config or MappingConfig()
        self._G = reorder_matrix(self.config.rmat_reorder)
        self.vr_to_global = np.eye(4)
        self.reset_orientation = True
        self._pose: FloatArray | None = None
        self._buttons: dict[str, Any] = {}
        self._last_message_time: float | None = None
        self.reset()

    # Episode state ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the episode (DROID's ``reset_state``); the definition of "forward" is kept."""
        self.movement_enabled = False
        self.update_sensor = True
        self.reset_origin = True
        self._robot_origin: FloatArray | None = None
        self._vr_origin: FloatArray | None = None
        self._vr_state: tuple[FloatArray, float] | None = None
        self._frozen: Action | None = None
        self._end: bool | None = None
        self._prev_end_buttons = {self.config.success_key: True, self.config.failure_key: True}
        # buttons already held at reset do not end the new episode: an edge needs a release first

    # Readings -----------------------------------------------------------------------------------

    def update(
        self, transforms: Mapping[str, Any], buttons: Mapping[str, Any], now: float, *, new: bool = True
    ) -> None:
        """Take one read of ``OculusReader.get_transformations_and_buttons()``.

        Args:
            transforms: ``{'r': 4x4, 'l': 4x4}`` controller poses in the headset frame (may be empty).
            buttons: oculus_reader's buttons dict.
            now: monotonic seconds.
            new: whether this is a new headset message (False: the reader returned the previous one again).
        """
        cfg = self.config
        if not new:
            return
        if not transforms or cfg.pose_key not in transforms:
            return  # DROID skips reads before the first message
        pose = np.asarray(transforms[cfg.pose_key], dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            return
        if self._last_message_time is not None and now - self._last_message_time > cfg.headset_timeout_s:
            # the headset came back: never jump to where the hand went meanwhile
            self.reset_origin = True
        self._last_message_time = now
        grip = bool(buttons.get(cfg.grip_key, False))
        joystick = bool(buttons.get(cfg.joystick_key, False))
        toggled = self.movement_enabled != grip
        self.update_sensor = self.update_sensor or grip
        self.reset_orientation = self.reset_orientation or joystick
        self.reset_origin = self.reset_origin or toggled
        self._pose = pose
        self._buttons = dict(buttons)
        self.movement_enabled = grip
        if self.reset_orientation:
            if joystick or grip:
                self.reset_orientation = False
            try:
                self.vr_to_global = np.linalg.inv(pose)
            except np.linalg.LinAlgError:
                self.vr_to_global = np.eye(4)
                self.reset_orientation = True
        for key, outcome in ((cfg.success_key, True), (cfg.failure_key, False)):
            pressed = bool(buttons.get(key, False))
            if pressed and not self._prev_end_buttons.get(key, False) and self._end is None:
                self._end = outcome
            self._prev_end_buttons[key] = pressed

    def controller_on(self, now: float) -> bool:
        """Whether a new message arrived within ``headset_timeout_s`` of ``now``."""
        return (
            self._last_message_time is not None
            and now - self._last_message_time <= self.config.headset_timeout_s
        )

    def episode_end(self) -> bool | None:
        """True once A (X) was pressed, False once B (Y) was pressed, None while the episode goes on."""
        return self._end

    @property
    def buttons(self) -> dict[str, Any]:
        return dict(self._buttons)

    # Per tick -----------------------------------------------------------------------------------

    def vr_pose(self) -> FloatArray | None:
        """The latest controller pose in the robot's axes (``G @ V @ T_controller``), or None before any."""
        if self._pose is None:
            return None
        return self._G @ self.vr_to_global @ self._pose

    def command(self, state: RobotState, now: float) -> TeleopCommand:
        """This tick's absolute target, given the measured robot ``state`` (DROID's ``forward``)."""
        cfg = self.config
        on = self.controller_on(now)
        if self._pose is None:
            return self._freeze(state, on, "no headset message yet: is oculus_reader running?")
        if not on:
            self.reset_origin = True
            return self._freeze(
                state,
                False,
                f"headset lost: no new pose for over {cfg.headset_timeout_s:.2f} s; motion stopped",
            )
        if not self.movement_enabled:
            return self._freeze(state, True, "hold the grip to move")

        if self.update_sensor:
            T = self.vr_pose()
            trig = self._buttons.get(cfg.trigger_key, (0.0,))
            trigger = float(trig[0] if isinstance(trig, (tuple, list, np.ndarray)) else trig)
            assert T is not None
            T_vr = T.copy()
            T_vr[:3, 3] *= cfg.spatial_coeff
            self._vr_state = (T_vr, float(np.clip(trigger, 0.0, 1.0)))
            self.update_sensor = False
        assert self._vr_state is not None
        T_vr, trigger = self._vr_state
        T_robot = state.T_base_flange
        if self.reset_origin or self._robot_origin is None or self._vr_origin is None:
            self._robot_origin = T_robot.copy()
            self._vr_origin = T_vr.copy()
            self.reset_origin = False
        R_vr_offset = T_vr[:3, :3] @ self._vr_origin[:3, :3].T
        p_goal = self._robot_origin[:3, 3] + (T_vr[:3, 3] - self._vr_origin[:3, 3])
        R_goal = R_vr_offset @ self._robot_origin[:3, :3]
        position_error = p_goal - T_robot[:3, 3]
        rotation_error = R_goal @ T_robot[:3, :3].T
        T_cmd = droid_step(T_robot, position_error, rotation_error, cfg)
        gripper = droid_gripper_step(state.gripper_position, trigger * cfg.gripper_trigger_scale, cfg)
        action = Action(T_base_flange=T_cmd, gripper_position=gripper)
        self._frozen = action
        return TeleopCommand(
            action=action,
            movement_enabled=True,
            controller_on=True,
            target_T_base_flange=make_pose(R_goal, p_goal),
            target_gripper_position=trigger,
        )

    def _freeze(self, state: RobotState, on: bool, message: str) -> TeleopCommand:
        # the last commanded target (or, before any, the measured pose): a released clutch holds still
        if self._frozen is None:
            self._frozen = Action.hold(state)
        held = Action(
            T_base_flange=self._frozen.T_base_flange.copy(), gripper_position=self._frozen.gripper_position
        )
        return TeleopCommand(action=held, movement_enabled=False, controller_on=on, message=message)
