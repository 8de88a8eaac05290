"""The one safety layer between every agent and every robot, the twin included.

It bounds the flange target to a workspace box, limits the translation and rotation per control tick
relative to the measured pose (DROID's 7.5 cm and 0.15 rad per 1/15 s), keeps joint targets inside the
joint limits less a margin, refuses NaN/inf or malformed targets (the robot holds its pose), and latches a
stop that only :meth:`SafetyLayer.release_stop` releases. Every clip or refusal is reported, never silent.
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
    """

    workspace_min: tuple[float, float, float] = (0.15, -0.65, 0.12)
    workspace_max: tuple[float, float, float] = (0.85, 0.65, 0.95)
    max_translation_per_tick: float = 0.075
    max_rotation_per_tick: float = 0.15
    joint_limit_margin: float = panda.JOINT_LIMIT_MARGIN
    rotation_tolerance: float = 1e-3

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min), np.asarray(self.workspace_max)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ConfigError(
                f"safety.workspace_min {self.workspace_min} must be below workspace_max {self.workspace_max} "
                "on every axis"
            )
        for name in ("max_translation_per_tick", "max_rotation_per_tick"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"safety.{name} must be a positive number, got {value}")
        panda.check_joint_limit_margin("safety.joint_limit_margin", self.joint_limit_margin)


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
        lo, hi = np.asarray(cfg.workspace_min), np.asarray(cfg.workspace_max)
        boxed = np.clip(target_p, lo, hi)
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
