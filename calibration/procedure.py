"""The calibration procedure: the arm moves itself through diverse poses and collects (flange, board) pairs.

The poses are drawn around a start pose (where the board is well in view): each one is a rotation of the
flange about a pivot (the board's centre for eye-to-hand, a point ahead of the wrist camera for eye-in-hand,
so the board stays in view) of a random axis and an angle of 50-100 % of ``max_rotation`` (large and varied
rotations condition the hand-eye problem), plus a random offset of the position. Every pose lies inside
the safety box. The arm reaches each pose in several control ticks (the safety layer bounds each tick),
waits until it has settled, waits ``settle_ticks`` more so the camera frame is fresh, and then records the
measured flange pose and the board detection of the same instant.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.board import BoardConfig
from calibration.detect import BoardDetection, BoardDetector, DetectConfig
from calibration.errors import CalibrationError, NotEnoughViewsError
from calibration.solve import HandEyeResult, Pair, Setup, SolveConfig, solve_hand_eye
from robot.env import RobotEnv
from robot.geometry import FloatArray, make_pose, pose_error
from robot.safety import SafetyConfig
from robot.types import Action, CameraRole

log = logging.getLogger(__name__)

#: The setup each camera role is calibrated with.
SETUP_OF_ROLE = {CameraRole.THIRD_PERSON: Setup.EYE_TO_HAND, CameraRole.WRIST: Setup.EYE_IN_HAND}


@dataclasses.dataclass(frozen=True)
class PoseSetConfig:
    """Attributes:
    n_views: poses to visit (DROID collects about 60; 20-30 suffice with a good spread).
    max_rotation: largest flange rotation (rad) from the start orientation, about the pivot.
    max_translation: (x, y, z) half-ranges (m, base frame) of the random position offsets.
    pivot_in_flange: the point (m, flange frame) the flange rotates about; None picks by setup (the board
        centre ahead of the flange for eye-to-hand, 0.4 m along the flange z axis for eye-in-hand).
    safety_margin: poses are kept this far (m) inside the safety box.
    seed: of the random pose set.
    """

    n_views: int = 24
    max_rotation: float = 0.35
    max_translation: tuple[float, float, float] = (0.06, 0.08, 0.06)
    pivot_in_flange: tuple[float, float, float] | None = None
    safety_margin: float = 0.03
    seed: int = 0


def pose_set(
    T_start: FloatArray,
    *,
    setup: Setup,
    config: PoseSetConfig | None = None,
    safety: SafetyConfig | None = None,
) -> list[FloatArray]:
    """``n_views`` flange targets ``T_base_flange`` around ``T_start``, all inside the safety box."""
    config = config or PoseSetConfig()
    safety = safety or SafetyConfig()
    rng = np.random.default_rng(config.seed)
    if config.pivot_in_flange is not None:
        pivot = np.asarray(config.pivot_in_flange, float)
    else:
        pivot = np.array([0.0, 0.0, 0.07]) if setup is Setup.EYE_TO_HAND else np.array([0.0, 0.0, 0.4])
    lo = np.asarray(safety.workspace_min) + config.safety_margin
    hi = np.asarray(safety.workspace_max) - config.safety_margin
    poses: list[FloatArray] = []
    for _ in range(200 * config.n_views):
        if len(poses) == config.n_views:
            break
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = config.max_rotation * rng.uniform(0.5, 1.0)
        R = Rotation.from_rotvec(axis * angle).as_matrix()
        # rotate about the pivot (flange frame): T_start @ Tr(p) @ R @ Tr(-p)
        local = make_pose(R, pivot - R @ pivot)
        T = T_start @ local
        T[:3, 3] += rng.uniform(-1.0, 1.0, 3) * np.asarray(config.max_translation)
        if np.all(T[:3, 3] >= lo) and np.all(T[:3, 3] <= hi):
            poses.append(T)
    if len(poses) < config.n_views:
        raise NotEnoughViewsError(
            f"only {len(poses)} of {config.n_views} poses around the start pose fit inside the safety box "
            f"{lo.tolist()}..{hi.tolist()}; start nearer its centre or shrink max_translation"
        )
    return poses


@dataclasses.dataclass(frozen=True)
class MoveConfig:
    """Attributes:
    max_ticks: give up on a pose after this many control ticks.
    position_tolerance: the pose counts as reached when the flange is this close (m) to the target ...
    rotation_tolerance: ... and this close (rad) in orientation; otherwise an arm that has come to rest
        within ``rest_tolerance`` (m) of it (IK at a joint limit) is accepted too, since the measured
        flange pose, not the target, enters the solve.
    rest_tolerance: see above (m).
    settled_speed: at rest when every joint moves slower than this (rad/s).
    settle_ticks: ticks to hold still after arriving, so the next camera frame shows the arm at rest
        (DROID pauses 0.5 s; it must exceed the camera latency).
    """

    max_ticks: int = 60
    position_tolerance: float = 0.002
    rotation_tolerance: float = 0.005
    rest_tolerance: float = 0.02
    settled_speed: float = 0.01
    settle_ticks: int = 3


def _toward(
    current: FloatArray, target: FloatArray, max_translation: float, max_rotation: float
) -> FloatArray:
    """The pose on the way from ``current`` to ``target`` that one tick may reach (inside the safety bound)."""
    dp = target[:3, 3] - current[:3, 3]
    rel = Rotation.from_matrix(current[:3, :3].T @ target[:3, :3]).as_rotvec()
    dist, angle = float(np.linalg.norm(dp)), float(np.linalg.norm(rel))
    s = min(1.0, max_translation / dist if dist > 0 else 1.0, max_rotation / angle if angle > 0 else 1.0)
    return make_pose(current[:3, :3] @ Rotation.from_rotvec(s * rel).as_matrix(), current[:3, 3] + s * dp)


def move_to(env: RobotEnv, target: FloatArray, config: MoveConfig | None = None) -> bool:
    """Move to ``target`` in as many ticks as it takes and wait until the arm is at rest there; whether it did.

    Each tick commands the pose one safety step (90 % of the per-tick bounds) from the measured one, so the
    safety layer never has to clip. An arm that comes to rest away from the target (IK at a joint limit)
    gives up early.
    """
    config = config or MoveConfig()
    limits = env.robot.safety.config
    step_t, step_r = 0.9 * limits.max_translation_per_tick, 0.9 * limits.max_rotation_per_tick
    still = 0
    for _ in range(config.max_ticks):
        state = env.robot.state()
        env.step(
            Action(T_base_flange=_toward(state.T_base_flange, target, step_t, step_r), gripper_position=0.0)
        )
        state = env.robot.state()
        dp, dr = pose_error(state.T_base_flange, target)
        at_rest = float(np.max(np.abs(state.joint_velocities))) < config.settled_speed
        still = still + 1 if at_rest else 0
        if at_rest and dp < config.position_tolerance and dr < config.rotation_tolerance:
            break
        if still >= 5:
            if dp < config.rest_tolerance:
                break
            return False
    else:
        return False
    for _ in range(config.settle_ticks):
        env.step(Action(T_base_flange=target, gripper_position=0.0))
    return True


@dataclasses.dataclass(frozen=True)
class View:
    """One stop of the procedure.

    Attributes:
        index: its place in the pose set.
        target: the commanded flange pose.
        T_base_flange: the measured flange pose when the frame was taken (None when the pose was not reached).
        detection: the board in that frame (None when the pose was not reached).
        reason: why the view is unusable ("" when usable).
    """

    index: int
    target: FloatArray
    T_base_flange: FloatArray | None
    detection: BoardDetection | None
    reason: str

    @property
    def ok(self) -> bool:
        return not self.reason


@dataclasses.dataclass(frozen=True)
class Collected:
    """What :func:`collect` gathered.

    Attributes:
        role: the camera calibrated.
        serial: its serial.
        K: its intrinsics (3x3).
        image_size: (width, height) of its frames.
        views: every stop, usable or not.
        seconds: wall time of the collection.
    """

    role: CameraRole
    serial: str
    K: FloatArray
    image_size: tuple[int, int]
    views: list[View]
    seconds: float

    def pairs(self) -> list[Pair]:
        return [
            Pair(
                v.T_base_flange, v.detection.T_cam_board, v.detection.object_points, v.detection.image_points
            )
            for v in self.views
            if v.ok
            and v.T_base_flange is not None
            and v.detection is not None
            and v.detection.T_cam_board is not None
        ]

    def report(self) -> str:
        bad = [v for v in self.views if not v.ok]
        lines = [f"{len(self.views) - len(bad)} of {len(self.views)} views usable ({self.seconds:.1f} s)"]
        lines += [f"  view {v.index}: rejected, {v.reason}" for v in bad]
        return "\n".join(lines)


def collect(
    env: RobotEnv,
    role: CameraRole,
    targets: list[FloatArray],
    *,
    board: BoardConfig | None = None,
    detect: DetectConfig | None = None,
    move: MoveConfig | None = None,
    dist: FloatArray | None = None,
    on_view: Callable[[View], None] | None = None,
) -> Collected:
    """Visit ``targets`` with ``env``'s arm and detect the board in the ``role`` camera at each stop."""
    detector = BoardDetector(board or BoardConfig(), detect)
    camera = next((c for c in env.cameras if c.role is role), None)
    if camera is None:
        raise NotEnoughViewsError(f"the environment has no {role.value} camera")
    start = time.monotonic()
    views: list[View] = []
    K = np.eye(3)
    size = (0, 0)
    home = env.robot.state().T_base_flange.copy()  # where the procedure started: known to be reachable
    for i, target in enumerate(targets):
        if not move_to(env, target, move):
            view = View(i, target, None, None, "the arm did not reach the pose (joint limits or IK)")
            # an arm left at a joint limit can drag the next moves into a bad branch: start them afresh
            move_to(env, home, move)
        else:
            state = env.robot.state()
            frame = camera.read()
            K, size = frame.K, (frame.width, frame.height)
            det = detector.detect(frame.rgb, frame.K, dist)
            view = View(i, target, state.T_base_flange.copy(), det, "" if det.ok else det.reason)
        views.append(view)
        log.info("view %d/%d: %s", i + 1, len(targets), "ok" if view.ok else view.reason)
        if on_view is not None:
            on_view(view)
    return Collected(role, camera.serial, K, size, views, time.monotonic() - start)


def calibrate(
    env: RobotEnv,
    role: CameraRole,
    T_start: FloatArray,
    *,
    board: BoardConfig | None = None,
    poses: PoseSetConfig | None = None,
    detect: DetectConfig | None = None,
    move: MoveConfig | None = None,
    solve: SolveConfig | None = None,
    safety: SafetyConfig | None = None,
) -> tuple[Collected, HandEyeResult]:
    """The whole procedure for one camera: move to the start pose, collect the views, solve and validate."""
    setup = SETUP_OF_ROLE[role]
    if not move_to(env, T_start, move):
        raise NotEnoughViewsError("the arm could not reach the calibration start pose")
    camera = next((c for c in env.cameras if c.role is role), None)
    if camera is None:
        raise NotEnoughViewsError(f"the environment has no {role.value} camera")
    frame = camera.read()
    first = BoardDetector(board or BoardConfig(), detect).detect(frame.rgb, frame.K)
    if not first.ok:
        where = "on the gripper" if setup is Setup.EYE_TO_HAND else "on the table"
        raise NotEnoughViewsError(
            f"the board is not usable in the {role.value} camera ({camera.serial}) at the start pose: {first.reason}. "
            f"Put the board {where} and the arm where the camera sees all of it, about 0.3-0.6 m away"
        )
    targets = pose_set(T_start, setup=setup, config=poses, safety=safety or env.robot.safety.config)
    collected = collect(env, role, targets, board=board, detect=detect, move=move)
    try:
        result = solve_hand_eye(collected.pairs(), setup=setup, K=collected.K, config=solve)
    except CalibrationError as exc:  # say which views were lost, and why
        raise type(exc)(f"{exc}\n{collected.report()}") from None
    return collected, result
