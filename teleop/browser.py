"""Browser teleoperation: the viewer's gizmo sets a flange goal, a slider the gripper, buttons end the episode.

This module is the agent's side only; the viser widgets belong to the viewer (``viewer/``). The viewer calls,
from its own threads, the small thread-safe API of :class:`BrowserTeleop`:

- ``set_target(T_base_flange)`` when the transform gizmo moves (4x4, base frame, metres);
- ``set_gripper(position)`` when the slider moves ([0, 1], 0 open);
- ``end_episode(success)`` for the Success / Failure buttons, ``discard()`` for Discard;
- ``set_enabled(flag)`` for a "move" toggle (off: the robot holds still, like releasing the Quest's grip);
- ``reanchor()`` for a "gizmo to gripper" button: drop the goal, hold, and put the gizmo back on the flange;
- ``gizmo_pose()`` / ``revision`` to put the gizmo back on the flange after each reset or re-anchor, and
  ``gripper_target()`` / ``enabled`` to put the slider and the toggle back where the agent is.

``viewer.server.LiveViewer.attach_teleop`` builds those widgets; ``fp3 collect --teleop browser`` wires it all.

The control loop calls :meth:`BrowserTeleop.act` once per tick. The robot does not jump to the gizmo: each
tick moves toward it with DROID's gains and per-tick limits (:func:`teleop.mapping.droid_step`), so dragging
the gizmo far away makes a smooth motion, and the safety layer still filters every command.
"""

from __future__ import annotations

import threading

import numpy as np
import numpy.typing as npt

from robot.errors import ConfigError
from robot.geometry import FloatArray, is_rotation
from robot.types import Action, Observation
from teleop.mapping import MappingConfig, droid_gripper_step, droid_step


class BrowserTeleop:
    """The agent behind the viewer's teleop widgets.

    Args:
        mapping: the gains and per-tick limits (DROID's, shared with the Quest 2 mapping).
    """

    def __init__(self, mapping: MappingConfig | None = None) -> None:
        self.mapping = mapping or MappingConfig()
        self._lock = threading.Lock()
        self._goal: FloatArray | None = None
        self._gripper_goal: float | None = None
        self._gripper_cmd: float | None = None
        self._enabled = True
        self._end: bool | None = None
        self._discard = False
        self._held: Action | None = None
        self._last_flange: FloatArray | None = None
        self._step_goal: FloatArray | None = None  # the goal and gripper goal the last act() used
        self._step_gripper_goal: float | None = None
        self.revision = 0  # bumps when the gizmo should be re-placed (reset, re-anchor)
        self.resets = 0  # demos started (reset() calls)
        self.last_movement_enabled = False

    # Called by the viewer (any thread) ------------------------------------------------------------

    def set_target(self, T_base_flange: npt.ArrayLike) -> None:
        """The gizmo's pose: the flange goal, 4x4 in the base frame. Malformed poses are refused."""
        T = np.asarray(T_base_flange, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rotation(T[:3, :3], atol=1e-4):
            raise ConfigError(f"browser teleop: the target must be a finite 4x4 rigid pose, got {T.tolist()}")
        with self._lock:
            self._goal = T.copy()

    def set_gripper(self, position: float) -> None:
        """The slider: gripper goal in [0, 1], 0 open."""
        p = float(position)
        if not np.isfinite(p):
            raise ConfigError(
                f"browser teleop: gripper position must be a number in [0, 1], got {position!r}"
            )
        with self._lock:
            self._gripper_goal = min(max(p, 0.0), 1.0)

    def set_enabled(self, enabled: bool) -> None:
        """Off: the robot holds its last target whatever the gizmo does (the clutch)."""
        with self._lock:
            self._enabled = bool(enabled)
            self._held = None

    def end_episode(self, success: bool) -> None:
        """The Success (True) or Failure (False) button."""
        with self._lock:
            if self._end is None:
                self._end = bool(success)

    def discard(self) -> None:
        """The Discard button: end the episode and throw it away."""
        with self._lock:
            self._discard = True
            if self._end is None:
                self._end = False

    def reanchor(self) -> None:
        """Drop the goal (the robot holds where it is) and ask the viewer to put the gizmo back on the flange.

        For a gizmo dragged somewhere the robot cannot follow (outside the safety box, into the table).
        """
        with self._lock:
            self._goal = None
            self._held = None
            self.revision += 1

    def gripper_target(self) -> float | None:
        """Where the slider should be: the slider's goal if set, else the last commanded gripper position."""
        with self._lock:
            return self._gripper_goal if self._gripper_goal is not None else self._gripper_cmd

    @property
    def enabled(self) -> bool:
        """The "move" toggle's state (not whether the robot moved on the last tick: see movement_enabled)."""
        with self._lock:
            return self._enabled

    def gizmo_pose(self) -> FloatArray | None:
        """Where the gizmo should be: the goal if one was set, else the flange pose of the last tick."""
        with self._lock:
            T = self._goal if self._goal is not None else self._last_flange
            return None if T is None else T.copy()

    # Called by the control loop -----------------------------------------------------------------

    def reset(self) -> None:
        """Before each episode: no goal (the robot holds), buttons cleared, gizmo re-placed on the flange."""
        with self._lock:
            self._goal = None
            self._gripper_goal = None
            self._gripper_cmd = None
            self._end = None
            self._discard = False
            self._held = None
            self._last_flange = None
            self.revision += 1
            self.resets += 1

    def act(self, observation: Observation) -> Action:
        """One tick toward the gizmo (base frame), or hold while there is no goal or motion is off."""
        state = observation.robot
        cfg = self.mapping
        with self._lock:
            self._last_flange = state.T_base_flange.copy()
            goal, enabled = self._goal, self._enabled
            if self._gripper_cmd is None:
                self._gripper_cmd = float(state.gripper_position)
            if self._gripper_goal is not None:
                self._gripper_cmd = droid_gripper_step(self._gripper_cmd, self._gripper_goal, cfg)
            gripper = self._gripper_cmd
            self._step_goal = goal if enabled else None
            self._step_gripper_goal = self._gripper_goal
            if goal is None or not enabled:
                if self._held is None:
                    self._held = Action.hold(state)
                self.last_movement_enabled = False
                return Action(T_base_flange=self._held.T_base_flange.copy(), gripper_position=gripper)
            self._held = None
        T = state.T_base_flange
        T_cmd = droid_step(T, goal[:3, 3] - T[:3, 3], goal[:3, :3] @ T[:3, :3].T, cfg)
        self.last_movement_enabled = True
        return Action(T_base_flange=T_cmd, gripper_position=gripper)

    def step_info(self) -> dict[str, object]:
        """What the session records beside the last act(): the gizmo goal it steered toward (None while
        holding) as ``action/target_cartesian_position``, and the slider's goal."""
        with self._lock:
            goal = None if self._step_goal is None else self._step_goal.copy()
            return {
                "target_T_base_flange": goal,
                "target_gripper_position": self._step_gripper_goal,
                "controller_on": True,
            }

    def episode_end(self) -> bool | None:
        """True after Success, False after Failure or Discard, None while the episode goes on."""
        with self._lock:
            return self._end

    @property
    def labelled_by_operator(self) -> bool:
        """True once a Success / Failure / Discard button ended the episode: that press is the operator's
        review, so the session keeps (or discards) the demo without asking again."""
        with self._lock:
            return self._end is not None

    @property
    def discard_requested(self) -> bool:
        with self._lock:
            return self._discard

    @property
    def movement_enabled(self) -> bool:
        return self.last_movement_enabled

    @property
    def status_message(self) -> str:
        with self._lock:
            if not self._enabled:
                return "motion off: switch it on to follow the gizmo"
            return "drag the gizmo to move" if self._goal is None else ""
