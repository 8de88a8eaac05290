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
from collections.abc import Callable, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.board import BoardConfig
from calibration.detect import BoardDetection, BoardDetector, DetectConfig
from calibration.errors import CalibrationError, NotEnoughViewsError
from calibration.scale import (
    MAX_SCALE_ERROR,
    ScaleEstimate,
    corner_depth_ratios,
    estimate_scale,
    scale_refusal,
    scale_unchecked,
)
from calibration.solve import HandEyeResult, Pair, Setup, SolveConfig, solve_hand_eye
from robot.env import RobotEnv
from robot.geometry import FloatArray, invert_pose, make_pose, pose_error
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


def default_pivot(setup: Setup) -> FloatArray:
    """The pivot (flange frame) when nothing better is known: DROID's gripper board, a camera looking along z."""
    return np.array([0.0, 0.0, 0.07]) if setup is Setup.EYE_TO_HAND else np.array([0.0, 0.0, 0.4])


def pose_candidates(
    T_start: FloatArray,
    *,
    setup: Setup,
    config: PoseSetConfig | None = None,
    safety: SafetyConfig | None = None,
) -> Iterator[FloatArray]:
    """Endless flange targets ``T_base_flange`` around ``T_start`` about the pivot, inside the safety box.

    Gives up (raises :class:`NotEnoughViewsError`) only when 200 draws in a row all fall outside the box.
    """
    config = config or PoseSetConfig()
    safety = safety or SafetyConfig()
    rng = np.random.default_rng(config.seed)
    pivot = (
        np.asarray(config.pivot_in_flange, float)
        if config.pivot_in_flange is not None
        else default_pivot(setup)
    )
    lo = np.asarray(safety.workspace_min) + config.safety_margin
    hi = np.asarray(safety.workspace_max) - config.safety_margin
    misses = 0
    while True:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = config.max_rotation * rng.uniform(0.5, 1.0)
        R = Rotation.from_rotvec(axis * angle).as_matrix()
        # rotate about the pivot (flange frame): T_start @ Tr(p) @ R @ Tr(-p)
        local = make_pose(R, pivot - R @ pivot)
        T = T_start @ local
        T[:3, 3] += rng.uniform(-1.0, 1.0, 3) * np.asarray(config.max_translation)
        if np.all(T[:3, 3] >= lo) and np.all(T[:3, 3] <= hi):
            misses = 0
            yield T
        else:
            misses += 1
            if misses >= 200:
                raise NotEnoughViewsError(
                    f"poses around the start pose do not fit inside the safety box {lo.tolist()}.."
                    f"{hi.tolist()}; start nearer its centre or shrink max_translation"
                )


@dataclasses.dataclass(frozen=True)
class ReachConfig:
    """How the planned views are checked against the arm's reach before it moves to any of them.

    A view is kept when the IK (the drivers' own, :class:`robot.kinematics.PandaKinematics`) from the joints at
    the start pose converges to it with every joint at least ``joint_margin`` inside the IK's limits. Moving to
    a view that fails this leaves the arm stretched against a joint limit, from where the next moves fail too.

    Attributes:
        max_iterations: IK iterations per check (views near the start converge in under 15; an unreachable
            one costs them all).
        joint_margin: rad inside the IK's joint limits (which already keep clear of the server's push-back).
        max_misses: after this many unreachable draws in a row, the spread of the views shrinks ...
        shrink: ... by this factor (rotation and offsets) ...
        min_spread: ... down to this fraction of the planned spread; beyond it the plan gives up.
    """

    max_iterations: int = 60
    joint_margin: float = 0.1
    max_misses: int = 30
    shrink: float = 0.75
    min_spread: float = 0.4


def ik_reach_check(q_start: FloatArray, config: ReachConfig | None = None) -> Callable[[FloatArray], bool]:
    """Whether the flange can get to a ``T_base_flange`` from joints ``q_start``, by :class:`ReachConfig`."""
    from robot.kinematics import IKConfig, PandaKinematics

    config = config or ReachConfig()
    kinematics = PandaKinematics(IKConfig(max_iterations=config.max_iterations))
    q0 = np.asarray(q_start, float).copy()

    def reachable(T: FloatArray) -> bool:
        r = kinematics.inverse(T, q0)
        margin = min(np.min(r.q - kinematics.q_min), np.min(kinematics.q_max - r.q))
        return bool(r.converged and margin >= config.joint_margin)

    return reachable


class ReachablePoses:
    """The draws of :func:`pose_candidates` that ``reachable`` accepts, so every planned view (and every
    replacement) is one the arm can get to. When ``reach.max_misses`` draws in a row are out of reach, the
    spread (rotation and offsets) shrinks by ``reach.shrink``, down to ``reach.min_spread`` of the plan's;
    beyond that :class:`NotEnoughViewsError` says so. ``skipped`` counts the draws left out, ``spread`` is the
    fraction of the plan's spread in use."""

    def __init__(
        self,
        T_start: FloatArray,
        *,
        setup: Setup,
        reachable: Callable[[FloatArray], bool],
        config: PoseSetConfig | None = None,
        safety: SafetyConfig | None = None,
        reach: ReachConfig | None = None,
    ) -> None:
        self._T_start, self._setup, self._safety = T_start, setup, safety
        self._config = config or PoseSetConfig()
        self._reachable = reachable
        self._reach = reach or ReachConfig()
        self.skipped = 0
        self.spread = 1.0
        self._misses = 0
        self._draws = pose_candidates(T_start, setup=setup, config=self._config, safety=safety)

    def __iter__(self) -> ReachablePoses:
        return self

    def __next__(self) -> FloatArray:
        reach = self._reach
        while True:
            T = next(self._draws)
            if self._reachable(T):
                self._misses = 0
                return T
            self.skipped += 1
            self._misses += 1
            if self._misses < reach.max_misses:
                continue
            if self.spread * reach.shrink < reach.min_spread - 1e-9:
                raise NotEnoughViewsError(
                    f"the arm cannot reach the views around the start pose: {reach.max_misses} in a row are "
                    f"out of reach (IK from the start joints, {reach.joint_margin} rad inside the joint limits) "
                    f"even with {self.spread:.0%} of the planned rotation and offsets; start nearer the middle "
                    "of the arm's reach (--start) or give a smaller --max-rotation"
                )
            self.spread *= reach.shrink
            self._misses = 0
            c = self._config
            smaller = dataclasses.replace(
                c,
                max_rotation=c.max_rotation * self.spread,
                max_translation=tuple(v * self.spread for v in c.max_translation),
                seed=c.seed + int(round(100 * (1 - self.spread))),  # fresh draws, not the ones just refused
            )
            log.info(
                "views out of the arm's reach: drawing them with %.0f%% of the planned spread",
                100 * self.spread,
            )
            self._draws = pose_candidates(
                self._T_start, setup=self._setup, config=smaller, safety=self._safety
            )


def pose_set(
    T_start: FloatArray,
    *,
    setup: Setup,
    config: PoseSetConfig | None = None,
    safety: SafetyConfig | None = None,
) -> list[FloatArray]:
    """``n_views`` flange targets ``T_base_flange`` around ``T_start``, all inside the safety box (the first
    ones of :func:`pose_candidates`)."""
    config = config or PoseSetConfig()
    poses: list[FloatArray] = []
    try:
        for T in pose_candidates(T_start, setup=setup, config=config, safety=safety):
            if len(poses) == config.n_views:
                break
            poses.append(T)
    except NotEnoughViewsError as exc:
        raise NotEnoughViewsError(f"only {len(poses)} of {config.n_views} poses: {exc}") from None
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
        depth_ratios: per corner with valid depth, measured depth / the depth the board pose implies (the
            printed scale, see :mod:`calibration.scale`); None without a depth image.
        spare: a replacement drawn because a planned view was lost.
    """

    index: int
    target: FloatArray
    T_base_flange: FloatArray | None
    detection: BoardDetection | None
    reason: str
    depth_ratios: FloatArray | None = None
    spare: bool = False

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
        out_of_reach: planned poses left out before moving, because the arm cannot reach them (IK check).
        spread: the fraction of the planned rotation and offsets the views were drawn with (less than 1 where
            the full spread was out of the arm's reach).
    """

    role: CameraRole
    serial: str
    K: FloatArray
    image_size: tuple[int, int]
    views: list[View]
    seconds: float
    out_of_reach: int = 0
    spread: float = 1.0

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

    def scale(self) -> ScaleEstimate:
        """The board's printed size over its declared size, from the depth at the corners of the usable views."""
        ratios = [v.depth_ratios for v in self.views if v.ok and v.depth_ratios is not None]
        return estimate_scale(np.concatenate(ratios) if ratios else np.zeros(0))

    def report(self) -> str:
        bad = [v for v in self.views if not v.ok]
        spares = sum(v.spare for v in self.views)
        lines = [
            f"{len(self.views) - len(bad)} of {len(self.views)} views usable ({self.seconds:.1f} s)"
            + (f", {spares} of them drawn to replace lost views" if spares else "")
        ]
        if self.out_of_reach:
            lines.append(
                f"  {self.out_of_reach} planned pose(s) out of the arm's reach left out before moving"
                + (f"; views drawn with {self.spread:.0%} of the planned spread" if self.spread < 1 else "")
            )
        lines += [f"  view {v.index}: rejected, {v.reason}" for v in bad]
        s = self.scale()
        if s.n_corners:
            lines.append(
                f"  board scale from depth: {s.scale:.4f} of the declared size ({s.n_corners} corners, "
                f"IQR {s.spread:.4f})"
            )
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
    spares: Iterator[FloatArray] | None = None,
    max_spares: int | None = None,
) -> Collected:
    """Visit ``targets`` with ``env``'s arm and detect the board in the ``role`` camera at each stop.

    With ``spares`` (more targets around the same pivot, e.g. the rest of :func:`pose_candidates`), every
    view lost (unreachable, or the board not usable there) is made up by the next spare until as many views
    are usable as there are ``targets``, trying at most ``max_spares`` (default: as many as ``targets``).
    """
    detector = BoardDetector(board or BoardConfig(), detect)
    camera = next((c for c in env.cameras if c.role is role), None)
    if camera is None:
        raise NotEnoughViewsError(f"the environment has no {role.value} camera")
    start = time.monotonic()
    views: list[View] = []
    K = np.eye(3)
    size = (0, 0)
    home = env.robot.state().T_base_flange.copy()  # where the procedure started: known to be reachable
    queue = list(targets)
    budget = len(targets) if max_spares is None else max_spares
    usable = 0
    while True:
        spare = False
        if queue:
            target = queue.pop(0)
        elif spares is not None and usable < len(targets) and budget > 0:
            try:
                target = next(spares)
            except (StopIteration, NotEnoughViewsError):
                break
            budget -= 1
            spare = True
        else:
            break
        i = len(views)
        if not move_to(env, target, move):
            view = View(
                i, target, None, None, "the arm did not reach the pose (joint limits or IK)", spare=spare
            )
            # an arm left at a joint limit can drag the next moves into a bad branch: start them afresh
            move_to(env, home, move)
        else:
            state = env.robot.state()
            frame = camera.read()
            K, size = frame.K, (frame.width, frame.height)
            det = detector.detect(frame.rgb, frame.K, dist)
            ratios = corner_depth_ratios(det, frame.depth) if det.ok and frame.depth is not None else None
            view = View(
                i, target, state.T_base_flange.copy(), det, "" if det.ok else det.reason, ratios, spare
            )
        usable += view.ok
        views.append(view)
        log.info(
            "view %d (%d usable of %d): %s", i + 1, usable, len(targets), "ok" if view.ok else view.reason
        )
        if on_view is not None:
            on_view(view)
    return Collected(role, camera.serial, K, size, views, time.monotonic() - start)


#: The smallest square (px, at the image's focal length) in which the 5x5-bit markers of DROID's board are
#: still found in the twin's 1280x720 renders (its 20 mm squares are lost beyond about 0.6 m).
MIN_SQUARE_PX = 17.0


def detection_range(board: BoardConfig, K: FloatArray) -> float:
    """How far (m) from a camera with intrinsics ``K`` the board can be and still be detected, roughly."""
    return float(K[1, 1]) * board.square_length / MIN_SQUARE_PX


#: The fewest squares a suggested board has: at 1.16 m from the camera, 6 x 4 squares of 45 mm (15 corners) were
#: refused (held-out 0.67 deg) where 7 x 5 of 45 mm (24 corners) calibrated to 0.50 mm / 0.017 deg (twin, 720p).
MIN_BOARD_SQUARES = (7, 5)
#: The largest board suggested (m): an A3 sheet, the largest common print size.
MAX_BOARD_SIZE = (0.42, 0.297)


def board_for_distance(
    distance: float,
    K: FloatArray,
    board: BoardConfig,
    *,
    min_squares: tuple[int, int] = MIN_BOARD_SQUARES,
) -> BoardConfig:
    """A board of about ``board``'s outer size (at least ``min_squares``) whose squares are large enough at
    ``distance`` (m)."""
    need = distance * MIN_SQUARE_PX / float(K[1, 1]) * 1.15  # a margin: views tilt away from square-on
    square = float(np.ceil(need / 0.005) * 0.005)
    w, h = board.size
    sx, sy = max(min_squares[0], int(w // square)), max(min_squares[1], int(h // square))
    return dataclasses.replace(
        board, squares_x=sx, squares_y=sy, square_length=square, marker_length=round(0.75 * square, 4)
    )


def out_of_range_message(distance: float, K: FloatArray, board: BoardConfig, role: CameraRole) -> str:
    """What to do when the camera is farther from the board than the board can be detected: the board that
    would work, or, when none of :data:`MIN_BOARD_SQUARES` fits on :data:`MAX_BOARD_SIZE`, how near the camera
    must be."""
    big = board_for_distance(distance, K, board)
    w, h = (1000 * v for v in big.size)
    resolution = f"{int(round(2 * K[0, 2] + 1))}x{int(round(2 * K[1, 2] + 1))}"
    where = (
        "the arm can hold the board"
        if role is CameraRole.THIRD_PERSON
        else "the camera can look at the board"
    )
    said = (
        f"the {role.value} camera is {distance:.2f} m from the nearest place {where}, but "
        f"this board ({board.square_length * 1000:g} mm squares) is detectable only to about "
        f"{detection_range(board, K):.2f} m at {resolution}. "
    )
    if big.size[0] > MAX_BOARD_SIZE[0] + 1e-9 or big.size[1] > MAX_BOARD_SIZE[1] + 1e-9:
        square = (
            np.floor(
                min(MAX_BOARD_SIZE[0] / MIN_BOARD_SQUARES[0], MAX_BOARD_SIZE[1] / MIN_BOARD_SQUARES[1])
                / 0.005
            )
            * 0.005
        )
        largest = dataclasses.replace(board, square_length=float(square), marker_length=0.75 * float(square))
        reach = detection_range(largest, K) / 1.15  # the margin board_for_distance keeps
        return said + (
            f"No board of {MIN_BOARD_SQUARES[0]} x {MIN_BOARD_SQUARES[1]} squares or more that fits an A3 sheet "
            f"({MAX_BOARD_SIZE[0] * 1000:.0f} x {MAX_BOARD_SIZE[1] * 1000:.0f} mm; squares up to "
            f"{square * 1000:g} mm) is detectable that far: put the camera within about {reach:.2f} m of where "
            f"{where} (nearer the table), or calibrate at a higher resolution (--width/--height)"
        )
    return said + (
        f"A board of {big.squares_x} x {big.squares_y} squares of {big.square_length * 1000:g} mm "
        f"({w:.0f} x {h:.0f} mm) would work: print it with `fp3 calibrate board --board.squares-x "
        f"{big.squares_x} --board.squares-y {big.squares_y} --board.square-length {big.square_length:g} "
        f"--board.marker-length {big.marker_length:g} --out board.pdf` (at 100 %), and give the same --board.* "
        "options to `fp3 calibrate run`"
    )


class BoardOutOfRangeError(NotEnoughViewsError):
    """The camera is beyond the detection range of the board wherever the arm can hold it."""


class BoardOutOfViewError(NotEnoughViewsError):
    """The camera does not see any place where the arm can hold the board."""


#: The board's centre must lie in this central fraction of the image (each way), so most of it is in view.
VIEW_FRACTION = 0.8


def in_view(T_base_cam: FloatArray, K: FloatArray, point: FloatArray) -> bool:
    """Whether ``point`` (base frame) is in front of the camera and inside :data:`VIEW_FRACTION` of its image."""
    x, y, z = invert_pose(T_base_cam)[:3, :3] @ np.asarray(point, float) + invert_pose(T_base_cam)[:3, 3]
    if z <= 0:
        return False
    return abs(x / z) <= VIEW_FRACTION * K[0, 2] / K[0, 0] and abs(y / z) <= VIEW_FRACTION * K[1, 2] / K[1, 1]


def out_of_view_message(T_base_cam: FloatArray, K: FloatArray, places: list[FloatArray]) -> str:
    """What to do when none of ``places`` (base frame) where the arm can hold the board is in the camera's view."""
    eye, axis = T_base_cam[:3, 3], T_base_cam[:3, 2]

    def off_axis(point: FloatArray) -> float:
        to = (np.asarray(point, float) - eye) / np.linalg.norm(np.asarray(point, float) - eye)
        return float(np.rad2deg(np.arccos(np.clip(axis @ to, -1.0, 1.0))))

    nearest = min(places, key=off_axis)
    off = off_axis(nearest)
    half_w = float(np.rad2deg(np.arctan(K[0, 2] / K[0, 0])))
    half_h = float(np.rad2deg(np.arctan(K[1, 2] / K[1, 1])))
    return (
        f"the third_person camera at {np.round(eye, 2).tolist()} m looking along {np.round(axis, 2).tolist()} "
        f"does not see anywhere the arm can hold the board: the place nearest its line of sight, "
        f"{np.round(nearest, 2).tolist()} m, is {off:.0f} deg off its optical axis (its view is +-{half_w:.0f} x "
        f"+-{half_h:.0f} deg). Turn the camera towards the arm's workspace (e.g. to look at (0.45, 0, 0.2) m in "
        "the base frame, the middle of the table) and give its new pose"
    )


@dataclasses.dataclass(frozen=True)
class StartConfig:
    """How the start pose is chosen from a rough prior of the camera's pose.

    Attributes:
        distance: wanted distance (m) from the camera to the board's centre.
        min_distance: nearest acceptable (m; the ZED's depth starts at 0.3 m).
        safety_margin: the start flange position is kept this far (m) inside the safety box, so the views
            around it fit too.
        reference: the flange orientation (base frame) the start stays closest to (pointing down; the arm
            reaches it comfortably), among those that face the board to the camera.
    """

    distance: float = 0.45
    min_distance: float = 0.3
    safety_margin: float = 0.06
    reference: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))


def _closest_about(R: FloatArray, axis: FloatArray, reference: FloatArray) -> FloatArray:
    """``R`` turned about the unit ``axis`` (base frame) to the orientation closest to ``reference``.

    Closed form: with ``Rt = Rot(axis, t) @ R`` the angle between ``Rt`` and ``reference`` is smallest where
    ``trace(Rot(axis, t) @ M)`` (``M = R @ reference.T``) is largest, which is ``a cos t + b sin t + c`` with the
    ``a``, ``b`` below, so at ``t = atan2(b, a)``.
    """
    a_hat = np.asarray(axis, float) / np.linalg.norm(axis)
    M = R @ reference.T
    along = float(a_hat @ M @ a_hat)
    skew = np.array([[0.0, -a_hat[2], a_hat[1]], [a_hat[2], 0.0, -a_hat[0]], [-a_hat[1], a_hat[0], 0.0]])
    theta = np.arctan2(float(np.trace(skew @ M)), float(np.trace(M)) - along)
    return Rotation.from_rotvec(a_hat * theta).as_matrix() @ R


def _align(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(np.dot(a, b))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(v / s * np.arctan2(s, c)).as_matrix()


def start_facing_camera(
    T_base_cam: FloatArray,
    *,
    board_centre_in_flange: FloatArray,
    board_normal_in_flange: FloatArray,
    K: FloatArray,
    board: BoardConfig,
    config: StartConfig | None = None,
    safety: SafetyConfig | None = None,
    position: FloatArray | None = None,
    reachable: Callable[[FloatArray], bool] | None = None,
) -> FloatArray:
    """Eye-to-hand: a start ``T_base_flange`` that holds the board square-on to the camera of (rough) pose
    ``T_base_cam``, about ``config.distance`` along its optical axis, inside the safety box.

    With ``position`` the flange goes there, turned so the board faces the camera. ``reachable`` (e.g. an IK
    check) picks, among the places near the wanted distance that the camera sees, the first the arm can reach.
    Raises :class:`BoardOutOfViewError` when the camera sees none of them (it looks away from the workspace)
    and :class:`BoardOutOfRangeError` (naming a board that would work, or how near the camera must be) when the
    place chosen is beyond the board's detection range.
    """
    config = config or StartConfig()
    safety = safety or SafetyConfig()
    ref = np.asarray(config.reference, float)
    c_f = np.asarray(board_centre_in_flange, float)
    n_f = np.asarray(board_normal_in_flange, float) / np.linalg.norm(board_normal_in_flange)
    eye, axis = T_base_cam[:3, 3], T_base_cam[:3, 2]
    lo = np.asarray(safety.workspace_min) + config.safety_margin
    hi = np.asarray(safety.workspace_max) - config.safety_margin

    def facing(b: FloatArray) -> FloatArray:
        to_cam = (eye - b) / np.linalg.norm(eye - b)
        R = _align(ref @ n_f, to_cam) @ ref
        return _closest_about(R, to_cam, ref)

    if position is not None:
        p = np.asarray(position, float)
        R = facing(p + ref @ c_f)
        for _ in range(3):  # the board centre moves with the orientation: settle it
            R = facing(p + R @ c_f)
        b = p + R @ c_f
    else:
        reach = max(config.distance, detection_range(board, K))
        candidates: list[tuple[float, FloatArray, FloatArray, FloatArray]] = []
        for t in np.linspace(config.min_distance, max(reach, 2.5), 60):
            b = eye + t * axis
            R = facing(b)
            p = b - R @ c_f
            inside = np.clip(p, lo, hi)
            outside = float(np.linalg.norm(p - inside))
            for _ in range(3):  # clipped off the axis: face the camera from where the board now is
                R = facing(inside + R @ c_f)
            b = inside + R @ c_f
            candidates.append(
                (outside * 10.0 + abs(float(np.linalg.norm(b - eye)) - config.distance), inside, R, b)
            )
        candidates.sort(key=lambda c: c[0])
        seen = [c for c in candidates if in_view(T_base_cam, K, c[3])]
        if not seen:
            raise BoardOutOfViewError(out_of_view_message(T_base_cam, K, [c[3] for c in candidates]))
        chosen = seen[0]
        if reachable is not None:  # the first the arm can reach, in order of preference
            found = next((c for c in seen[:12] if reachable(make_pose(c[2], c[1]))), None)
            if found is None:
                raise NotEnoughViewsError(
                    f"the arm cannot hold the board facing the third_person camera at {np.round(eye, 2).tolist()} m "
                    f"anywhere it sees (IK: {min(12, len(seen))} places along its line of sight, "
                    f"{config.min_distance}-{max(reach, 2.5):.1f} m away, all out of reach with the board turned "
                    "to the camera): the gripper would have to turn past its joints' limits. Move the camera "
                    "so that it looks at the table from the front or the sides of the workspace, or give a start "
                    "flange position the arm reaches (--start)"
                )
            chosen = found
        _, p, R, b = chosen
    distance = float(np.linalg.norm(b - eye))
    if distance > detection_range(board, K):
        raise BoardOutOfRangeError(out_of_range_message(distance, K, board, CameraRole.THIRD_PERSON))
    return make_pose(R, p)


def start_above_board(
    T_flange_cam: FloatArray,
    *,
    board_centre: FloatArray,
    K: FloatArray,
    board: BoardConfig,
    config: StartConfig | None = None,
    safety: SafetyConfig | None = None,
    position: FloatArray | None = None,
    reachable: Callable[[FloatArray], bool] | None = None,
) -> FloatArray:
    """Eye-in-hand: a start ``T_base_flange`` that puts the wrist camera (rough mount ``T_flange_cam``) about
    ``config.distance`` above the board's centre (base frame, on the table), looking straight down at it.

    With ``position`` the flange goes there, turned so the camera looks at the board's centre. ``reachable``
    as for :func:`start_facing_camera`.
    """
    config = config or StartConfig()
    safety = safety or SafetyConfig()
    ref = np.asarray(config.reference, float)
    b = np.asarray(board_centre, float)
    lo = np.asarray(safety.workspace_min) + config.safety_margin
    hi = np.asarray(safety.workspace_max) - config.safety_margin
    R_fc, t_fc = T_flange_cam[:3, :3], T_flange_cam[:3, 3]

    def flange_for(eye: FloatArray) -> FloatArray:
        look = (b - eye) / np.linalg.norm(b - eye)
        # camera z along ``look``; the roll about it that leaves the flange closest to the reference
        R_cam = _align(ref @ R_fc[:, 2], look) @ ref @ R_fc
        R_cam = _closest_about(R_cam, look, ref @ R_fc)
        R = R_cam @ R_fc.T
        return make_pose(R, eye - R @ t_fc)

    if position is not None:
        p = np.asarray(position, float)
        T = make_pose(ref, p)
        for _ in range(3):  # the camera moves with the orientation: settle it
            eye = p + T[:3, :3] @ t_fc
            T = flange_for(eye)
            T[:3, 3] = p
        eye = p + T[:3, :3] @ t_fc
    else:
        options: list[tuple[float, FloatArray]] = []
        for t in np.linspace(config.min_distance, max(config.distance, detection_range(board, K)), 40):
            T = flange_for(b + np.array([0.0, 0.0, t]))
            inside = np.clip(T[:3, 3], lo, hi)
            outside = float(np.linalg.norm(T[:3, 3] - inside))
            T[:3, 3] = inside
            options.append((outside * 10.0 + abs(t - config.distance), T))
        options.sort(key=lambda o: o[0])
        T = options[0][1]
        if reachable is not None:
            T = next((o[1] for o in options[:12] if reachable(o[1])), T)
        eye = T[:3, 3] + T[:3, :3] @ t_fc
    distance = float(np.linalg.norm(b - eye))
    if distance > detection_range(board, K):
        raise BoardOutOfRangeError(out_of_range_message(distance, K, board, CameraRole.WRIST))
    return T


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
    prior: FloatArray | None = None,
    max_scale_error: float = MAX_SCALE_ERROR,
    replace_lost_views: bool = True,
    reach: ReachConfig | None = None,
    check_reach: bool = True,
    on_view: Callable[[View], None] | None = None,
) -> tuple[Collected, HandEyeResult]:
    """The whole procedure for one camera: move to the start pose, collect the views, solve and validate.

    ``prior`` is a rough camera pose (``T_base_cam`` for the third-person camera, ``T_flange_cam`` for the
    wrist camera; a few cm and degrees off is fine): with it the views pivot on the board's centre as the
    first detection places it, instead of on a fixed point of the flange. Lost views are replaced by others
    around the same pivot (``replace_lost_views``). The board's printed size is checked against the depth at
    its corners; beyond ``max_scale_error`` the result is refused. With ``check_reach`` every view is first
    checked against the arm's reach from the start joints (:class:`ReachConfig`; both drivers run the same IK)
    and only reachable ones are visited. ``on_view`` is called after each view (a progress line).
    """
    board = board or BoardConfig()
    poses = poses or PoseSetConfig()
    setup = SETUP_OF_ROLE[role]
    if not move_to(env, T_start, move):
        raise NotEnoughViewsError("the arm could not reach the calibration start pose")
    camera = next((c for c in env.cameras if c.role is role), None)
    if camera is None:
        raise NotEnoughViewsError(f"the environment has no {role.value} camera")
    frame = camera.read()
    first = BoardDetector(board, detect).detect(frame.rgb, frame.K)
    if not first.ok:
        reach = detection_range(board, frame.K)
        where = "on the gripper" if setup is Setup.EYE_TO_HAND else "on the table"
        raise NotEnoughViewsError(
            f"the board is not usable in the {role.value} camera ({camera.serial}) at the start pose: "
            f"{first.reason}. Put the board {where} and the arm where the camera sees all of it, about 0.3-"
            f"{min(0.6, reach):.1f} m away (this board is detectable to about {reach:.2f} m at this "
            "resolution; a farther camera needs larger squares)"
        )
    if poses.pivot_in_flange is None and prior is not None:
        w, h = board.size
        assert first.T_cam_board is not None
        centre_cam = first.T_cam_board @ np.array([w / 2, h / 2, 0.0, 1.0])
        if setup is Setup.EYE_TO_HAND:
            T_flange_base = invert_pose(env.robot.state().T_base_flange)
            pivot = (T_flange_base @ np.asarray(prior, float) @ centre_cam)[:3]
        else:
            pivot = (np.asarray(prior, float) @ centre_cam)[:3]
        poses = dataclasses.replace(poses, pivot_in_flange=tuple(float(v) for v in pivot))
        log.info("views pivot on the board's centre, %s m in the flange frame", np.round(pivot, 3).tolist())
    safety = safety or env.robot.safety.config
    candidates: Iterator[FloatArray]
    if check_reach:
        candidates = ReachablePoses(
            T_start,
            setup=setup,
            reachable=ik_reach_check(env.robot.state().joint_positions, reach),
            config=poses,
            safety=safety,
            reach=reach,
        )
    else:
        candidates = pose_candidates(T_start, setup=setup, config=poses, safety=safety)
    targets = [next(candidates) for _ in range(poses.n_views)]
    collected = collect(
        env,
        role,
        targets,
        board=board,
        detect=detect,
        move=move,
        spares=candidates if replace_lost_views else None,
        on_view=on_view,
    )
    if isinstance(candidates, ReachablePoses):
        collected = dataclasses.replace(collected, out_of_reach=candidates.skipped, spread=candidates.spread)
    try:
        result = solve_hand_eye(collected.pairs(), setup=setup, K=collected.K, config=solve)
    except CalibrationError as exc:  # say which views were lost, and why
        raise type(exc)(f"{exc}\n{collected.report()}") from None
    scale = collected.scale()
    unchecked = scale_unchecked(scale, declared_square_m=board.square_length)
    if unchecked:
        log.warning(unchecked)
    refusal = scale_refusal(scale, declared_square_m=board.square_length, max_error=max_scale_error)
    if refusal:
        result = dataclasses.replace(result, refusals=(*result.refusals, refusal))
    return collected, result
