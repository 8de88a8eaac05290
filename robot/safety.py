"""The one safety layer between every agent and every robot, the twin included.

It bounds the flange target to a workspace box, limits the translation and rotation per control tick
relative to the measured pose (DROID's 7.5 cm and 0.15 rad per 1/15 s), keeps joint targets inside the
joint limits less a margin, refuses NaN/inf or malformed targets (the robot holds its pose), and latches a
stop that only :meth:`SafetyLayer.release_stop` releases. Every clip or refusal is reported, never silent.

On the real robot it also knows the limits of the Polymetis server behind it (:class:`PolymetisLimits`):
``franka_panda_client`` ends the controller (a reflex: the arm freezes 1 s) when the end effector leaves its
Cartesian box or a joint passes its velocity limit, and its safety controller pushes back from a margin inside
each. :meth:`SafetyConfig.within_polymetis` narrows the workspace box to the server's box less that margin, and
:meth:`SafetyLayer.joint_step_bounds` turns the velocity limits less their margin into a bound on each joint's
step per control tick (the Franka driver scales its IK step to it).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import numpy as np
from scipy.spatial.transform import Rotation

from robot import panda
from robot.errors import ConfigError
from robot.geometry import FloatArray, is_rotation
from robot.types import Action, RobotState

log = logging.getLogger(__name__)

_NUMBERS = (int, float)


@dataclasses.dataclass(frozen=True)
class PolymetisLimits:
    """The limits of the Polymetis Franka client (``franka_panda_client.cpp``, ``checkStateLimits``), as its
    ``robot_client/franka_hardware.yaml`` sets them. Past a hard limit the client throws: a reflex (the arm
    freezes for ``RECOVERY_WAIT_SECS``, 1 s) after which the server ends the controller. The safety controller
    pushes back from a margin inside each limit with a spring (stiffness 200 N/m on the position, 20 Nm s/rad on
    the velocity).

    Attributes:
        cartesian_pos_lower: ``limits.cartesian_pos_lower`` (m, base frame), checked on ``O_T_EE``: the flange
            when Desk's end-effector transformation is the identity (DROID's ``endeffector-config.json``); with
            another transformation, move the box by it.
        cartesian_pos_upper: ``limits.cartesian_pos_upper`` (m).
        cartesian_pos_margin: ``safety_controller.margins.cartesian_pos`` (m): push-back from this far inside.
        joint_vel: ``limits.joint_vel`` (rad/s), per joint.
        joint_vel_margin: ``safety_controller.margins.joint_vel`` (rad/s): push-back from this far below.
    """

    cartesian_pos_lower: tuple[float, float, float]
    cartesian_pos_upper: tuple[float, float, float]
    cartesian_pos_margin: float = 0.05
    joint_vel: tuple[float, ...] = (2.075, 2.075, 2.075, 2.075, 2.51, 2.51, 2.51)
    joint_vel_margin: float = 0.5

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.cartesian_pos_lower, float), np.asarray(self.cartesian_pos_upper, float)
        m = self.cartesian_pos_margin
        if lo.shape != (3,) or hi.shape != (3,) or not (isinstance(m, _NUMBERS) and m >= 0):
            raise ConfigError(
                f"safety.polymetis: cartesian_pos_lower / cartesian_pos_upper must be 3 numbers and "
                f"cartesian_pos_margin >= 0, got {self.cartesian_pos_lower}, {self.cartesian_pos_upper}, {m!r}"
            )
        if not np.all(lo + m < hi - m):
            raise ConfigError(
                f"safety.polymetis: the box {self.cartesian_pos_lower} .. {self.cartesian_pos_upper} less its "
                f"{m} m push-back margin is empty"
            )
        vel, vm = np.asarray(self.joint_vel, float), self.joint_vel_margin
        if vel.shape != (7,) or not (isinstance(vm, _NUMBERS) and 0 <= vm) or not np.all(vel - vm > 0):
            raise ConfigError(
                f"safety.polymetis: joint_vel must be 7 numbers above joint_vel_margin >= 0, got "
                f"{self.joint_vel}, {vm!r}"
            )

    @property
    def pushback_box(self) -> tuple[FloatArray, FloatArray]:
        """The box (m) inside which the safety controller does not push: the Cartesian limits less the margin."""
        lo, hi = np.asarray(self.cartesian_pos_lower, float), np.asarray(self.cartesian_pos_upper, float)
        return lo + self.cartesian_pos_margin, hi - self.cartesian_pos_margin

    @property
    def pushback_joint_vel(self) -> FloatArray:
        """The joint speeds (rad/s) from which the safety controller pushes back: the limits less the margin."""
        return np.asarray(self.joint_vel, float) - self.joint_vel_margin


#: ``robot_client/franka_hardware.yaml`` of fairo at 0a01a7fa (the commit DROID pins), as Polymetis ships it:
#: x 0.1 .. 1.0, y -0.4 .. 0.4, z -0.05 .. 1.0 m, so pushing back from x 0.15, |y| 0.35 and z 0.0.
FAIRO_LIMITS = PolymetisLimits(cartesian_pos_lower=(0.1, -0.4, -0.05), cartesian_pos_upper=(1.0, 0.4, 1.0))
#: DROID's ``config/panda/franka_hardware.yaml`` (droid-dataset/droid 1548722), copied over fairo's by its NUC
#: set-up: the box widened to -1 .. 1 m on every axis; the joint velocity limits and margins are fairo's.
DROID_LIMITS = PolymetisLimits(cartesian_pos_lower=(-1.0, -1.0, -1.0), cartesian_pos_upper=(1.0, 1.0, 1.0))
#: The server configurations by name (``[safety.polymetis] preset``).
POLYMETIS_PRESETS: dict[str, PolymetisLimits] = {"fairo": FAIRO_LIMITS, "droid": DROID_LIMITS}
#: What the Franka driver assumes when the site config names none: the stock file, the tighter box (a site
#: that runs DROID's file and keeps this default loses reach, logged, instead of its controller).
DEFAULT_POLYMETIS_PRESET = "fairo"


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Limits applied to every command.

    Attributes:
        workspace_min: lower corner (m) of the box the flange target must stay in, base frame.
        workspace_max: upper corner (m) of that box.
        max_translation_per_tick: bound (m) on the target's distance from the measured flange position.
        max_rotation_per_tick: bound (rad) on the target's rotation from the measured flange orientation.
        joint_limit_margin: joint targets are kept this far (rad) inside the joint limits the Polymetis server
            enforces (:data:`robot.panda.JOINT_LIMITS`); at least the 0.2 rad where its safety controller pushes
            back (see :mod:`robot.panda`).
        rotation_tolerance: how far from orthonormal (max abs entry of R^T R - I) a target may be before
            it is refused as malformed.
        polymetis: the limits of the Polymetis server behind the robot, or None (the twin). The Franka driver
            sets :data:`DEFAULT_POLYMETIS_PRESET`'s when none is given and narrows the workspace to them
            (:meth:`within_polymetis`).
        control_hz: the control rate the per-tick bounds are for; the joint velocity limits of ``polymetis``
            become a bound on each joint's step per tick at this rate.
    """

    workspace_min: tuple[float, float, float] = (0.15, -0.65, 0.12)
    workspace_max: tuple[float, float, float] = (0.85, 0.65, 0.95)
    max_translation_per_tick: float = 0.075
    max_rotation_per_tick: float = 0.15
    joint_limit_margin: float = panda.JOINT_LIMIT_MARGIN
    rotation_tolerance: float = 1e-3
    polymetis: PolymetisLimits | None = None
    control_hz: float = 15.0

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min), np.asarray(self.workspace_max)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ConfigError(
                f"safety.workspace_min {self.workspace_min} must be below workspace_max {self.workspace_max} "
                "on every axis"
            )
        for name in ("max_translation_per_tick", "max_rotation_per_tick", "control_hz"):
            value = getattr(self, name)
            if not (isinstance(value, _NUMBERS) and math.isfinite(value) and value > 0):
                raise ConfigError(f"safety.{name} must be a positive number, got {value}")
        panda.check_joint_limit_margin("safety.joint_limit_margin", self.joint_limit_margin)
        if self.polymetis is not None and not isinstance(self.polymetis, PolymetisLimits):
            raise ConfigError(f"safety.polymetis must be PolymetisLimits, got {self.polymetis!r}")

    def within_polymetis(self, limits: PolymetisLimits) -> SafetyConfig:
        """This config for a robot behind a Polymetis server with ``limits``: the workspace box narrowed to
        the server's Cartesian box less its push-back margin (a flange target outside it would be pushed back,
        and past the box the server ends the controller), and ``polymetis`` set (the joint step bound)."""
        lo, hi = limits.pushback_box
        new_lo = np.maximum(np.asarray(self.workspace_min, float), lo)
        new_hi = np.minimum(np.asarray(self.workspace_max, float), hi)
        if not np.all(new_lo < new_hi):
            raise ConfigError(
                f"safety.workspace_min/max {self.workspace_min} .. {self.workspace_max} lie outside the Polymetis "
                f"server's Cartesian box less its push-back margin ({lo.tolist()} .. {hi.tolist()})"
            )
        return dataclasses.replace(
            self,  # rounded to the nm: 0.1 + 0.05 is 0.15000000000000002 in binary
            workspace_min=tuple(round(float(v), 9) for v in new_lo),
            workspace_max=tuple(round(float(v), 9) for v in new_hi),
            polymetis=limits,
        )


@dataclasses.dataclass(frozen=True)
class SafetyReport:
    """What the safety layer did with one command.

    Attributes:
        action: the action that may be sent (the hold action when refused).
        refused: why the command was refused, or None.
        clipped: which limits clipped the command (``workspace``, ``translation``, ``rotation``,
            ``gripper``, ``joint_limits``).
    """

    action: Action
    refused: str | None = None
    clipped: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.refused is None and not self.clipped


class SafetyLayer:
    """Filters actions and joint targets. One instance per robot; it owns the latched stop."""

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = config or SafetyConfig()
        self._stop_reason: str | None = None
        self.n_refused = 0
        self.n_clipped = 0
        self._clip_log: dict[str, tuple[float, int]] = {}
        lower, upper = panda.JOINT_LIMITS
        self._q_lo = lower + self.config.joint_limit_margin
        self._q_hi = upper - self.config.joint_limit_margin
        # The box targets are clipped to: the workspace, and inside the server's push-back box (should a config
        # carry server limits without having been narrowed by within_polymetis).
        self._box_lo = np.asarray(self.config.workspace_min, dtype=np.float64)
        self._box_hi = np.asarray(self.config.workspace_max, dtype=np.float64)
        if self.config.polymetis is not None:
            lo, hi = self.config.polymetis.pushback_box
            self._box_lo, self._box_hi = np.maximum(self._box_lo, lo), np.minimum(self._box_hi, hi)

    # The latched stop -----------------------------------------------------------------------------

    @property
    def stopped(self) -> bool:
        return self._stop_reason is not None

    @property
    def stop_reason(self) -> str | None:
        return self._stop_reason

    def latch_stop(self, reason: str) -> None:
        """Refuse every command until :meth:`release_stop`."""
        if self._stop_reason is None:
            log.warning("safety stop latched: %s", reason)
            self._stop_reason = reason

    def release_stop(self) -> None:
        if self._stop_reason is not None:
            log.warning("safety stop released (was: %s)", self._stop_reason)
        self._stop_reason = None

    # Filtering ------------------------------------------------------------------------------------

    def filter(self, action: object, state: RobotState) -> SafetyReport:
        """The safe version of ``action`` given the measured ``state``.

        Args:
            action: the agent's output; anything that is not a well-formed :class:`Action` is refused.
            state: the robot's latest reading, which defines the hold pose and the per-tick bounds.
        """
        if self._stop_reason is not None:
            return self._refuse(state, f"stop latched ({self._stop_reason})", quiet=True)
        problem = _malformed(action, self.config.rotation_tolerance)
        if problem is not None:
            return self._refuse(state, problem)
        assert isinstance(action, Action)
        cfg = self.config
        clipped: list[str] = []

        target_p = action.T_base_flange[:3, 3].astype(np.float64)
        boxed = np.clip(target_p, self._box_lo, self._box_hi)
        if not np.array_equal(boxed, target_p):
            clipped.append("workspace")

        current_p = state.T_base_flange[:3, 3]
        delta = boxed - current_p
        dist = float(np.linalg.norm(delta))
        if dist > cfg.max_translation_per_tick:
            boxed = current_p + delta * (cfg.max_translation_per_tick / dist)
            clipped.append("translation")

        R_target = _orthonormalise(action.T_base_flange[:3, :3])
        R_current = state.T_base_flange[:3, :3]
        rotvec = Rotation.from_matrix(R_target @ R_current.T).as_rotvec()
        angle = float(np.linalg.norm(rotvec))
        if angle > cfg.max_rotation_per_tick:
            rotvec = rotvec * (cfg.max_rotation_per_tick / angle)
            R_target = Rotation.from_rotvec(rotvec).as_matrix() @ R_current
            clipped.append("rotation")

        gripper = float(action.gripper_position)
        if not 0.0 <= gripper <= 1.0:
            gripper = min(max(gripper, 0.0), 1.0)
            clipped.append("gripper")

        T = np.eye(4)
        T[:3, :3] = R_target
        T[:3, 3] = boxed
        if clipped:
            self.n_clipped += 1
            self._log_clip(", ".join(clipped))
        return SafetyReport(action=Action(T_base_flange=T, gripper_position=gripper), clipped=tuple(clipped))

    def joint_step_bounds(self) -> FloatArray:
        """The largest step (rad) each joint target may take from the measured joint in one control tick: the
        server's joint velocity less its push-back margin, over one tick (``inf`` without server limits). At
        fairo's (and DROID's) limits and 15 Hz: 1.575 / 15 = 0.105 rad on joints 1-4, 2.01 / 15 = 0.134 rad on
        joints 5-7, where DROID's 0.2 rad per tick would ask for 3 rad/s."""
        if self.config.polymetis is None:
            return np.full(7, np.inf)
        return self.config.polymetis.pushback_joint_vel / self.config.control_hz

    def note_joint_step_bounded(self) -> None:
        """Count and log (rate-limited) a joint step the driver scaled down to :meth:`joint_step_bounds`."""
        self.n_clipped += 1
        self._log_clip("the Polymetis joint velocity limits")

    def clamp_joint_targets(self, q: FloatArray) -> tuple[FloatArray, bool]:
        """Joint targets kept inside the limits less the margin; also whether anything was clamped."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joint targets must be 7 finite numbers, got {q}")
        out = np.clip(q, self._q_lo, self._q_hi)
        clamped = not np.array_equal(out, q)
        if clamped:
            self.n_clipped += 1
            self._log_clip(f"joint limits less {self.config.joint_limit_margin:.2f} rad")
        return out, clamped

    def _log_clip(self, what: str) -> None:
        """Log a clip at most once per second per kind: following a far target clips every tick, and the
        count in the log line (and ``n_clipped``, and each report) keeps every one of them visible."""
        now = time.monotonic()
        last, count = self._clip_log.get(what, (-np.inf, 0))
        if now - last >= 1.0:
            suffix = (
                f" ({count + 1} times in the last {now - last:.0f} s)" if count and np.isfinite(last) else ""
            )
            log.info("command clipped by %s%s", what, suffix)
            self._clip_log[what] = (now, 0)
        else:
            self._clip_log[what] = (last, count + 1)

    def _refuse(self, state: RobotState, reason: str, *, quiet: bool = False) -> SafetyReport:
        self.n_refused += 1
        if not quiet:
            log.warning("command refused, holding pose: %s", reason)
        return SafetyReport(action=Action.hold(state), refused=reason)


def _malformed(action: object, rotation_tolerance: float) -> str | None:
    if not isinstance(action, Action):
        return f"not an Action but {type(action).__name__}"
    T = np.asarray(action.T_base_flange)
    if T.shape != (4, 4):
        return f"target pose has shape {T.shape}, expected (4, 4)"
    if not np.all(np.isfinite(T)):
        return "target pose contains NaN or inf"
    if not np.allclose(T[3], [0, 0, 0, 1]):
        return f"target pose's last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    if not is_rotation(T[:3, :3], atol=rotation_tolerance):
        return "target rotation is not a proper rotation matrix"
    try:
        gripper = float(action.gripper_position)
    except (TypeError, ValueError):
        return f"gripper position {action.gripper_position!r} is not a number"
    if not math.isfinite(gripper):
        return "gripper position is NaN or inf"
    return None


def _orthonormalise(R: FloatArray) -> FloatArray:
    u, _, vt = np.linalg.svd(R)
    return u @ vt
