"""fp3 calibrate: ChArUco hand-eye calibration of the third-person (eye-to-hand) and wrist (eye-in-hand) cameras.

fp3 calibrate board --out board.pdf                 print this, at 100 %, and fix it to the gripper / table
fp3 calibrate run --robot sim --camera third_person  move through poses, solve, validate, save
fp3 calibrate run --robot sim --camera wrist
fp3 calibrate verify --robot sim                     the clouds against the robot model and each other
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
from typing import Annotated, Literal

import tyro

from calibration.board import BoardConfig
from fp3.commands._placement import TwinPlacement

log = logging.getLogger(__name__)

#: exit status when a calibration is refused (outside the thresholds) or cannot be made
REFUSED = 1


@dataclasses.dataclass(frozen=True)
class Board:
    """Write the printable board."""

    out: str = "board.pdf"
    """the PDF to write"""
    board: BoardConfig = dataclasses.field(default_factory=BoardConfig)
    """the board (DROID's by default)"""
    dpi: float = 600.0
    """print resolution (adjusted so a square is a whole number of pixels)"""
    margin_mm: float = 8.0
    """white margin around the board (mm); the default page (296 x 206 mm) fits A4 landscape"""
    overwrite: bool = False
    """replace an existing --out file"""


@dataclasses.dataclass(frozen=True)
class Run(TwinPlacement):
    """Calibrate one camera: the arm moves through poses with the board in view; solve; validate; save."""

    robot: Literal["sim", "real"] = "sim"
    """``sim``: the MuJoCo twin with a rendered board; ``real``: the robot and cameras of ``--config``"""
    camera: Literal["third_person", "wrist"] = "third_person"
    """third_person (board on the gripper, eye-to-hand) or wrist (board on the table, eye-in-hand)"""
    config: str = ""
    """real: the site config (TOML); the arm starts from where it is, with the board in view"""
    file: str = ""
    """the calibration file to create or update (default: the site config's [calibration] file; sim:
    calibration.json)"""
    settle_s: float = 0.5
    """pause at each pose before the frame is taken (DROID: 0.5 s; it must exceed the camera latency)"""
    yes: bool = False
    """real: start moving without asking for confirmation"""
    board: BoardConfig = dataclasses.field(default_factory=BoardConfig)
    """the board"""
    views: int = 24
    """poses to visit"""
    progress: bool = True
    """a status line while the views are collected (usable views, ETA); --no-progress: none"""
    max_rotation: float = 0.35
    """largest flange rotation from the start pose (rad)"""
    method: str = "auto"
    """hand-eye method: auto (compare all, keep the most consistent), tsai, park, horaud, andreff, daniilidis, shah, li"""
    max_translation_mm: float = 5.0
    """refuse when the held-out flange-position RMS error exceeds this (mm)"""
    max_rotation_deg: float = 0.5
    """refuse when the held-out flange-rotation RMS error exceeds this (deg)"""
    max_scale_error: float = 0.01
    """refuse when the board's printed size (measured by the depth camera, or with a ruler) differs from the
    declared one by more than this fraction"""
    square_measured_mm: float | None = None
    """real: the length of one printed square as measured with a ruler (mm); without it `run` asks"""
    prior_pose: tuple[float, float, float, float, float, float] | None = None
    """a rough pose of the camera (6 numbers, as a calibration file's "pose"; T_base_cam or T_flange_cam; a
    few cm and degrees off is fine): the views then pivot on the board's centre. sim: default the twin's
    placement"""
    start_distance: float = 0.45
    """sim: the start pose puts the board this far (m) from the camera, facing it"""
    twin_print_scale: float = 1.0
    """sim: render the board printed at this fraction of its declared size (to see the scale check refuse)"""
    force: bool = False
    """save even when outside the thresholds (the file records that it was forced)"""
    width: int = 1280
    """sim: render width (the ZED's HD720)"""
    height: int = 720
    """sim: render height"""
    start: tuple[float, float, float] | None = None
    """sim: start flange position (m, base frame), turned so the board faces the camera; default: the board
    --start-distance from the camera along its optical axis (third_person) or the camera that far above
    the table's board (wrist)"""
    seed: int = 0
    """of the pose set and the validation split"""


def _check_run_options(cmd: Run) -> str:
    """What is wrong with the options of ``run`` ("" when nothing), checked before anything renders or moves."""
    from calibration.solve import METHODS, SolveConfig

    least = SolveConfig().min_pairs
    if cmd.method != "auto" and cmd.method not in METHODS:
        return f"--method must be auto or one of {', '.join(METHODS)}, got {cmd.method!r}"
    if cmd.views < least:
        return f"--views must be >= {least} (the solve needs {least} views), got {cmd.views}"
    if not cmd.settle_s >= 0:
        return f"--settle-s must be >= 0, got {cmd.settle_s}"
    if not 0 < cmd.max_rotation <= 3.1416:
        return f"--max-rotation must be in (0, pi] rad, got {cmd.max_rotation}"
    if not (cmd.max_translation_mm > 0 and cmd.max_rotation_deg > 0):
        return "--max-translation-mm and --max-rotation-deg must be > 0"
    if not (16 <= cmd.width <= 4096 and 16 <= cmd.height <= 4096):
        return f"--width and --height must be within 16..4096 pixels, got {cmd.width} x {cmd.height}"
    if not 0 < cmd.max_scale_error < 0.5:
        return f"--max-scale-error must be a fraction in (0, 0.5) (0.01: 1 %), got {cmd.max_scale_error}"
    if not 0.5 <= cmd.twin_print_scale <= 2.0:
        return f"--twin-print-scale must be within 0.5..2 (0.97: printed at 97 %), got {cmd.twin_print_scale}"
    if not 0 < cmd.start_distance < 5:
        return f"--start-distance must be in (0, 5) m, got {cmd.start_distance}"
    if cmd.square_measured_mm is not None and not 0 < cmd.square_measured_mm < 1000:
        return f"--square-measured-mm must be a length in mm, got {cmd.square_measured_mm}"
    for flag, value in (("--prior-pose", cmd.prior_pose), ("--start", cmd.start)):
        if value is not None and not all(math.isfinite(v) for v in value):
            return f"{flag} must be finite numbers, got {' '.join(str(v) for v in value)}"
    return ""


def _check_verify_options(cmd: Verify) -> str:
    """What is wrong with the options of ``verify`` ("" when nothing), checked before anything renders."""
    if not (cmd.max_translation_mm > 0 and cmd.max_rotation_deg > 0):
        return (
            "--max-translation-mm and --max-rotation-deg must be > 0, got "
            f"{cmd.max_translation_mm} and {cmd.max_rotation_deg}"
        )
    if not cmd.max_age_hours >= 0:
        return f"--max-age-hours must be >= 0, got {cmd.max_age_hours}"
    if not (16 <= cmd.width <= 4096 and 16 <= cmd.height <= 4096):
        return f"--width and --height must be within 16..4096 pixels, got {cmd.width} x {cmd.height}"
    if not 0 < cmd.port < 65536:
        return f"--port must be in 1..65535, got {cmd.port}"
    return ""


@dataclasses.dataclass(frozen=True)
class Verify(TwinPlacement):
    """Check the saved calibration: PASS or FAIL per camera, from each cloud against the robot model, the board
    seen by both cameras, and the two clouds against each other (exits 1 on FAIL)."""

    robot: Literal["sim", "real"] = "sim"
    """``sim``: the twin of the calibration file's camera placements, the arm moved so the wrist camera looks
    at a board that the third-person camera sees too; ``real``: the robot of ``--config`` is only read (lay
    the board flat where both cameras see it and put the arm in the third-person view first; nothing moves)"""
    config: str = ""
    """real: the site config (TOML)"""
    file: str = ""
    """the calibration file (default: the site config's [calibration] file; sim: calibration.json)"""
    max_age_hours: float = 1.0
    """warn when a calibration is older than this (DROID: 1 h)"""
    width: int = 1280
    """sim: render width"""
    height: int = 720
    """sim: render height"""
    board: BoardConfig = dataclasses.field(default_factory=BoardConfig)
    """the board both cameras see (real: the one on the table; sim: when too small for the third-person camera's
    distance, a board with larger squares is laid on the twin's table instead, and named)"""
    max_translation_mm: float = 2.5
    """FAIL a camera whose checks imply an error above this (mm; half the 5 mm a calibration is held to)"""
    max_rotation_deg: float = 0.25
    """FAIL a camera whose checks imply a rotation error above this (deg)"""
    view: bool = False
    """serve the fused cloud over the robot model in viser and wait for Ctrl-C"""
    port: int = 8080
    """viser port (bound to 127.0.0.1)"""


class _ViewProgress:
    """The status line of a calibration run: usable views of the plan's count, the views tried, an ETA."""

    def __init__(self, cmd) -> None:  # noqa: ANN001 - Run or the real robot's options
        from robot.progress import Progress

        self._bar = Progress(label="calibrate", total=cmd.views, unit="usable views", enabled=cmd.progress)
        self._tried = self._usable = 0

    def on_view(self, view) -> None:  # noqa: ANN001 - calibration.procedure.View
        self._tried += 1
        self._usable += bool(view.ok)
        self._bar.set(min(self._usable, self._bar.total), note=f"{self._tried} tried")

    def close(self) -> None:
        self._bar.close(f"{self._usable} usable views of {self._tried} tried")


@dataclasses.dataclass(frozen=True)
class Config:
    command: Annotated[
        Annotated[Board, tyro.conf.subcommand("board")]
        | Annotated[Run, tyro.conf.subcommand("run")]
        | Annotated[Verify, tyro.conf.subcommand("verify")],
        tyro.conf.arg(name=""),
    ]


def main(config: Config) -> int:
    cmd = config.command
    if isinstance(cmd, Board):
        return _board(cmd)
    misprint = isinstance(cmd, Run) and cmd.twin_print_scale != 1.0
    if cmd.robot == "real" and (cmd.placement_given() or misprint):
        print(
            "fp3 calibrate: --third-person-pose, --wrist-mount, --scene and --twin-print-scale place the twin's "
            "cameras and board (--robot sim); the real ones are where they are",
            file=sys.stderr,
        )
        return 2
    if isinstance(cmd, Run):
        if problem := _check_run_options(cmd):
            print(f"fp3 calibrate: {problem}; nothing was moved", file=sys.stderr)
            return 2
        return _run_real(cmd) if cmd.robot == "real" else _run_sim(cmd)
    if problem := _check_verify_options(cmd):
        print(f"fp3 calibrate verify: {problem}", file=sys.stderr)
        return 2
    return _verify_real(cmd) if cmd.robot == "real" else _verify_sim(cmd)


def _board(cmd: Board) -> int:
    from calibration.board import write_board_pdf
    from robot.paths import check_output_file

    check_output_file(cmd.out, option="--out", suffixes=(".pdf",), overwrite=cmd.overwrite)
    printed = write_board_pdf(cmd.board, cmd.out, dpi=cmd.dpi, margin_mm=cmd.margin_mm)
    w, h = printed.page_size_mm
    print(f"wrote {printed.path}: {cmd.board.describe()}")
    print(
        f"page {w:.1f} x {h:.1f} mm at {printed.dpi:.2f} dpi; print at 100 % and check one square measures "
        f"{cmd.board.square_length * 1000:g} mm"
    )
    return 0


def _reachable(twin):
    """An IK check from the twin's current joints (more iterations than one control tick gets): can the arm
    get its flange to ``T``?"""
    from robot.kinematics import IKConfig, PandaKinematics

    kinematics = PandaKinematics(IKConfig(max_iterations=300))
    q0 = twin.world.q_arm.copy()
    return lambda T: kinematics.inverse(T, q0).converged


def _place_arm_at(twin, T) -> None:  # noqa: ANN001 - robot.sim.Twin
    """Put the twin's arm at the start pose ``T``, as the operator puts the robot's there by hand.

    Moving there from home in Cartesian steps can fail where the pose itself is reachable: a board facing a
    right-side camera yawed 30 deg needs the flange turned some 150 deg, and the straight path runs joints into
    their limits ("could not reach the calibration start pose")."""
    import numpy as np

    from robot.kinematics import IKConfig, PandaKinematics
    from robot.types import Action

    ik = PandaKinematics(IKConfig(max_iterations=300)).inverse(T, twin.world.q_arm.copy())
    if not ik.converged:
        return
    twin.reset(ik.q)
    # the IK's pull towards home then moves the elbow with the flange held still (a camera beside the base:
    # 0.03 rad/s after 60 ticks); let it settle here, so the procedure finds the arm at rest
    for _ in range(300):
        twin.robot.command(Action(T_base_flange=T, gripper_position=0.0))
        if float(np.max(np.abs(twin.world.qd_arm))) < 0.005:
            break


def _run_sim(cmd: Run) -> int:
    import numpy as np

    from calibration.errors import CalibrationError
    from calibration.procedure import (
        MoveConfig,
        PoseSetConfig,
        StartConfig,
        calibrate,
        start_above_board,
        start_facing_camera,
    )
    from calibration.solve import SolveConfig
    from calibration.twin_board import GripperBoard, TableBoard, TwinBoardConfig
    from fp3.commands._placement import PlacementError
    from robot.errors import ConfigError
    from robot.geometry import cartesian_position_from_pose, pose_error, pose_from_cartesian_position
    from robot.sim import Twin, TwinConfig
    from robot.types import CameraRole

    role = CameraRole(cmd.camera)
    if _check_file(cmd.file or "calibration.json") is None:
        return 2
    try:
        scene = cmd.scene_config()
        twin_board = TwinBoardConfig(board=cmd.board, print_scale=cmd.twin_print_scale)
    except (PlacementError, ValueError) as exc:
        print(f"fp3 calibrate: {exc}", file=sys.stderr)
        return 2
    placement = (
        GripperBoard(config=twin_board) if role is CameraRole.THIRD_PERSON else TableBoard(config=twin_board)
    )
    solve = SolveConfig(
        method=cmd.method,
        seed=cmd.seed,
        max_translation_mm=cmd.max_translation_mm,
        max_rotation_deg=cmd.max_rotation_deg,
    )
    poses = PoseSetConfig(n_views=cmd.views, max_rotation=cmd.max_rotation, seed=cmd.seed)
    move = MoveConfig(settle_ticks=max(1, round(cmd.settle_s * 15.0)))
    try:
        twin = Twin(TwinConfig(width=cmd.width, height=cmd.height, scene=scene), edit_spec=placement.edit)
    except ConfigError as exc:
        print(f"fp3 calibrate: {exc}", file=sys.stderr)
        return 2
    with twin:
        true = twin.true_T_base_cam(role) if role is CameraRole.THIRD_PERSON else twin.true_T_flange_cam()
        # the prior a user gives of where they put the camera; in the twin, its placement
        prior = pose_from_cartesian_position(cmd.prior_pose) if cmd.prior_pose is not None else true
        camera = next(c for c in twin.cameras if c.role is role)
        start_config = StartConfig(distance=cmd.start_distance)
        position = None if cmd.start is None else np.asarray(cmd.start, float)
        with twin.env(roles=(role,)) as env:
            try:
                if role is CameraRole.THIRD_PERSON:
                    start = start_facing_camera(
                        prior,
                        board_centre_in_flange=placement.centre_in_flange,
                        board_normal_in_flange=placement.normal_in_flange,
                        K=camera.K,
                        board=cmd.board,
                        config=start_config,
                        safety=env.robot.safety.config,
                        position=position,
                        reachable=_reachable(twin),
                    )
                else:
                    w, h = twin_board.printed_size
                    centre = (placement.T_base_board @ np.array([w / 2, h / 2, 0.0, 1.0]))[:3]
                    start = start_above_board(
                        prior,
                        board_centre=centre,
                        K=camera.K,
                        board=cmd.board,
                        config=start_config,
                        safety=env.robot.safety.config,
                        position=position,
                        reachable=_reachable(twin),
                    )
                _place_arm_at(twin, start)
                bar = _ViewProgress(cmd)
                collected, result = calibrate(
                    env,
                    role,
                    start,
                    board=cmd.board,
                    poses=poses,
                    solve=solve,
                    move=move,
                    prior=prior,
                    max_scale_error=cmd.max_scale_error,
                    on_view=bar.on_view,
                )
                bar.close()
            except CalibrationError as exc:
                print(f"fp3 calibrate: {exc}", file=sys.stderr)
                return REFUSED
    print(collected.report())
    print(result.report())
    dp, dr = pose_error(result.X, true)
    print(f"twin ground truth: error {dp * 1000:.2f} mm, {np.rad2deg(dr):.3f} deg")
    twin_pose = tuple(cartesian_position_from_pose(true))
    return _save(cmd, collected, result, cmd.file or "calibration.json", twin_pose=twin_pose)


def _check_file(file: str):
    """Before the arm moves: the calibration file can be written, and an existing one can be read (it is
    updated, not replaced). The store, or None after saying why not."""
    from calibration.errors import CalibrationError
    from calibration.store import CalibrationStore
    from robot.errors import ConfigError
    from robot.paths import check_output_file

    try:
        check_output_file(file, option="--file")
        return CalibrationStore.load_or_empty(file)
    except (CalibrationError, ConfigError) as exc:
        print(f"fp3 calibrate: {exc}; nothing was moved", file=sys.stderr)
        return None


def _save(cmd: Run, collected, result, file: str, twin_pose=None) -> int:
    from calibration.errors import CalibrationError
    from calibration.store import CalibrationStore, entry_from_result

    try:
        entry = entry_from_result(
            result,
            serial=collected.serial,
            K=collected.K,
            image_size=collected.image_size,
            duration_s=collected.seconds,
            force=cmd.force,
            twin_pose=twin_pose,
        )
        store = CalibrationStore.load_or_empty(file)
    except CalibrationError as exc:
        print(f"fp3 calibrate: {exc}", file=sys.stderr)
        return REFUSED
    store.put(entry)
    try:
        path = store.save()
    except (OSError, CalibrationError) as exc:
        # the path was fine before the run; it is not now (a full disk, a folder removed): keep the result
        fallback = _fallback_path(entry.serial)
        CalibrationStore({entry.serial: entry}, path=fallback).save()
        print(
            f"fp3 calibrate: could not write {file} ({exc}); the {entry.role.value} calibration is saved in "
            f"{fallback} instead (copy its camera entry into {file})",
            file=sys.stderr,
        )
        return REFUSED
    print(
        f"saved the {entry.role.value} calibration of {entry.serial} to {path}"
        + (" (FORCED)" if entry.forced else "")
    )
    return 0


def _run_real(cmd: Run) -> int:
    """The procedure on the robot and camera named in the site config, from the arm's current pose."""
    import numpy as np

    from calibration.errors import CalibrationError
    from calibration.procedure import MoveConfig, PoseSetConfig, calibrate, move_to
    from calibration.scale import check_ruler
    from calibration.solve import SolveConfig
    from robot.env import EnvConfig, RobotEnv
    from robot.errors import RobotError
    from robot.geometry import pose_from_cartesian_position
    from robot.mounts import CameraMount
    from robot.site_config import load_site_config
    from robot.types import CameraRole

    if not cmd.config:
        print("fp3 calibrate run --robot real: give the site config with --config SITE.toml", file=sys.stderr)
        return 2
    role = CameraRole(cmd.camera)
    try:
        site = load_site_config(cmd.config)
    except RobotError as exc:
        print(f"fp3 calibrate: {exc}", file=sys.stderr)
        return 2
    camera = next((c for c in site.make_cameras() if c.role is role), None)
    if camera is None:
        print(
            f"fp3 calibrate: {site.path} names no {role.value} camera ([[cameras]] with role = "
            f'"{role.value}")',
            file=sys.stderr,
        )
        return 2
    file = cmd.file or (str(site.calibration_file) if site.calibration_file else "")
    if not file:
        print(
            f"fp3 calibrate: {site.path} has no [calibration] file and no --file was given", file=sys.stderr
        )
        return 2
    if _check_file(file) is None:
        return 2
    where = (
        "held by the gripper, facing the camera" if role is CameraRole.THIRD_PERSON else "flat on the table"
    )
    print(
        f"calibrating the {role.value} camera {camera.serial}: the board ({cmd.board.describe()}) must be {where} "
        f"and in view. The arm will move by itself through {cmd.views} poses within "
        f"{np.rad2deg(cmd.max_rotation):.0f} deg and a few cm of where it is now, inside the safety box."
    )
    if not cmd.yes:
        try:
            answer = input("start? [y/N] ")
        except EOFError:
            answer = ""
        if answer.strip().lower() not in ("y", "yes"):
            print("nothing was done")
            return REFUSED
    measured = cmd.square_measured_mm
    if measured is None and not cmd.yes:
        try:
            text = input(
                f"measure one printed square with a ruler: its length in mm (Enter: it is "
                f"{cmd.board.square_length * 1000:g} mm)? "
            ).strip()
        except EOFError:
            text = ""
        try:
            measured = float(text) if text else cmd.board.square_length * 1000
        except ValueError:
            print(f"fp3 calibrate: {text!r} is not a length in mm; nothing was done", file=sys.stderr)
            return 2
    if measured is not None:
        why = check_ruler(measured, declared_square_m=cmd.board.square_length, max_error=cmd.max_scale_error)
        if why:
            print(f"fp3 calibrate: {why}; nothing was done", file=sys.stderr)
            return REFUSED
    else:
        print("note: no ruler measurement (--square-measured-mm): the board's size is checked by depth only")
    # the camera's pose is what is being found: the env needs a placeholder that no observation uses here
    env = RobotEnv(
        robot=site.make_robot(),
        cameras=[camera],
        mounts={role: CameraMount(role, np.eye(4), "uncalibrated: being calibrated")},
        config=EnvConfig(control_hz=15.0),
    )
    solve = SolveConfig(
        method=cmd.method,
        seed=cmd.seed,
        max_translation_mm=cmd.max_translation_mm,
        max_rotation_deg=cmd.max_rotation_deg,
    )
    poses = PoseSetConfig(n_views=cmd.views, max_rotation=cmd.max_rotation, seed=cmd.seed)
    move = MoveConfig(settle_ticks=max(1, round(cmd.settle_s * 15.0)))
    try:
        with env:
            start = env.robot.state().T_base_flange.copy()
            bar = _ViewProgress(cmd)
            collected, result = calibrate(
                env,
                role,
                start,
                board=cmd.board,
                poses=poses,
                solve=solve,
                move=move,
                prior=None if cmd.prior_pose is None else pose_from_cartesian_position(cmd.prior_pose),
                max_scale_error=cmd.max_scale_error,
                on_view=bar.on_view,
            )
            bar.close()
            move_to(env, start, move)  # back where the operator left it
    except (CalibrationError, RobotError) as exc:
        print(f"fp3 calibrate: {exc}", file=sys.stderr)
        return REFUSED
    print(collected.report())
    print(result.report())
    return _save(cmd, collected, result, file)


def _fallback_path(serial: str):
    """Where a calibration goes when its file cannot be written at the end: the current folder (where the
    run's output is), else the temporary folder; never an existing file."""
    import os
    import tempfile
    import time
    from pathlib import Path

    name = f"calibration-{serial}-{time.strftime('%Y%m%d-%H%M%S')}.json"
    for folder in (Path.cwd(), Path(tempfile.gettempdir())):
        if os.access(folder, os.W_OK) and not (folder / name).exists():
            return folder / name
    return Path(tempfile.mkdtemp(prefix="fp3-calibration-")) / name


def _load_mounts(cmd: Verify, file: str, serials=None):
    """The calibrated cameras' mounts; a file with nothing to verify is refused (CalibrationFileError)."""
    from calibration.errors import CalibrationFileError
    from calibration.store import CalibrationStore
    from robot.types import CameraRole

    store = CalibrationStore.load(file)
    if not store.entries:
        raise CalibrationFileError(
            f"{file}: the file holds no camera calibration (its 'cameras' is empty), so there is nothing to "
            "verify; run `fp3 calibrate run --camera third_person` (and `--camera wrist`) first"
        )
    for line in store.stale(max_age_s=cmd.max_age_hours * 3600):
        print(f"warning: {line}")
    roles = tuple(r for r in CameraRole if any(e.role is r for e in store.entries.values()))
    if serials is not None:
        roles = tuple(r for r in roles if r in serials)
        if not roles:
            raise CalibrationFileError(
                f"{file}: none of its cameras ({', '.join(sorted(store.entries))}) has a role that the site "
                "config names a camera for; nothing to verify"
            )
    return store.mounts(roles, serials=serials, max_age_s=cmd.max_age_hours * 3600)


def _print_report(report) -> int:
    """Print the figures and the verdict per camera; the exit status (REFUSED on any FAIL)."""
    for line in report.lines():
        print(line)
    for role, g in report.gripper.items():
        if g.n_points == 0:
            print(
                f"note: no {role.value} cloud point lies near the gripper model: is the gripper in that view?"
            )
    verdicts = report.verdicts()
    for verdict in verdicts.values():
        print(verdict.line())
    failed = [v.role.value for v in verdicts.values() if not v.passed]
    print("verify: FAIL (" + ", ".join(failed) + ")" if failed else "verify: PASS")
    return REFUSED if failed else 0


def _verify_real(cmd: Verify) -> int:
    """Read the robot and both cameras once (nothing moves) and report the figures."""
    from calibration.errors import CalibrationError
    from calibration.verify import RobotModel, show, verify_observation
    from robot.env import EnvConfig, RobotEnv
    from robot.errors import RobotError
    from robot.site_config import load_site_config

    if not cmd.config:
        print(
            "fp3 calibrate verify --robot real: give the site config with --config SITE.toml", file=sys.stderr
        )
        return 2
    try:
        site = load_site_config(cmd.config)
        file = cmd.file or (str(site.calibration_file) if site.calibration_file else "")
        if not file:
            print(
                f"fp3 calibrate verify: {site.path} has no [calibration] file and no --file", file=sys.stderr
            )
            return 2
        mounts = _load_mounts(cmd, file, serials=site.serials)
        cameras = [c for c in site.make_cameras() if c.role in mounts]
        env = RobotEnv(
            robot=site.make_robot(read_only=True),
            cameras=cameras,
            mounts=mounts,
            config=EnvConfig(control_hz=15.0),
        )
        with env:
            obs = env.observe()
    except (CalibrationError, RobotError) as exc:
        print(f"fp3 calibrate verify: {exc}", file=sys.stderr)
        return REFUSED
    model = RobotModel()
    report, clouds = verify_observation(
        obs,
        model,
        stride=2 if max(f.width for f in obs.frames.values()) > 640 else 1,
        board=cmd.board,
        thresholds=_thresholds(cmd),
    )
    rc = _print_report(report)
    if cmd.view:
        _serve(show(clouds, model.points(obs.robot.joint_positions), port=cmd.port), cmd.port)
    return rc


def _thresholds(cmd: Verify):
    from calibration.verify import VerifyThresholds

    return VerifyThresholds(max_translation_mm=cmd.max_translation_mm, max_rotation_deg=cmd.max_rotation_deg)


def _serve(server, port: int) -> None:
    import time

    print(f"viewer on http://127.0.0.1:{port} (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


def _verify_scene(cmd: Verify, store):
    """The twin's scene: the placements the calibration file recorded (or the options'); and where it came from."""
    import dataclasses as dc

    from robot.sim.scene import SceneConfig
    from robot.types import CameraRole

    if cmd.placement_given():
        return cmd.scene_config(), "the command-line placement"
    changes, said = {}, []
    for entry in store.entries.values():
        if entry.twin_pose is not None:
            field = "third_person_pose" if entry.role is CameraRole.THIRD_PERSON else "wrist_pose_in_flange"
            changes[field] = tuple(entry.twin_pose)
            said.append(entry.role.value)
    where = f"the calibration file's twin placement ({', '.join(said)})" if said else "the default placement"
    return dc.replace(SceneConfig(), **changes), where


def _board_spot(twin, board, margin: float = 0.15):
    """Table spots (centre x, y) for the verify board that the third-person camera sees, nearest first, with
    the board to use there (``board`` or one with larger squares when the camera is too far for it)."""
    import numpy as np

    from calibration.procedure import board_for_distance, detection_range
    from robot.types import CameraRole

    cam = next(c for c in twin.cameras if c.role is CameraRole.THIRD_PERSON)
    K, W, H = cam.K, cam.config.width, cam.config.height
    T_cam_base = np.linalg.inv(twin.true_T_base_cam(CameraRole.THIRD_PERSON))
    spots = []
    for x in np.arange(0.35, 0.71, 0.05):
        for y in np.arange(-0.35, 0.36, 0.05):
            p = T_cam_base @ np.array([x, y, 0.0, 1.0])
            if p[2] <= 0.3:
                continue
            u, v = K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]
            if margin * W < u < (1 - margin) * W and margin * H < v < (1 - margin) * H:
                spots.append((float(np.linalg.norm(p[:3])), float(x), float(y)))
    out = []
    for d, x, y in sorted(spots):
        # a table board can be large: enough squares that a few hidden by the arm still leave plenty
        use = (
            board
            if detection_range(board, K) >= 1.1 * d
            else board_for_distance(1.1 * d, K, board, min_squares=(7, 5))
        )
        out.append(((x, y), use))
    return out


def _verify_sim(cmd: Verify) -> int:
    import numpy as np

    from calibration.errors import CalibrationError
    from calibration.procedure import (
        BoardOutOfRangeError,
        StartConfig,
        move_to,
        start_above_board,
        start_facing_camera,
    )
    from calibration.store import CalibrationStore
    from calibration.twin_board import GripperBoard, TableBoard, TwinBoardConfig
    from calibration.verify import RobotModel, show, verify_observation
    from fp3.commands._placement import PlacementError
    from robot.errors import ConfigError
    from robot.geometry import make_pose, pose_error
    from robot.sim import Twin, TwinConfig
    from robot.types import CameraRole

    file = cmd.file or "calibration.json"
    try:
        mounts = _load_mounts(cmd, file)
        scene, where = _verify_scene(cmd, CalibrationStore.load(file))
        roles = tuple(mounts)
        with Twin(TwinConfig(width=cmd.width, height=cmd.height, scene=scene)) as bare:
            spots = _board_spot(bare, cmd.board)
    except (CalibrationError, PlacementError, ConfigError) as exc:
        print(f"fp3 calibrate verify: {exc}", file=sys.stderr)
        return REFUSED if isinstance(exc, CalibrationError) else 2
    print(f"twin scene: cameras at {where}")
    model = RobotModel()
    attempt = None
    for (x, y), board in spots[:3] or [((0.5, 0.0), cmd.board)]:
        placement = TableBoard(config=TwinBoardConfig(board=board), centre=(x, y))
        config = TwinConfig(width=cmd.width, height=cmd.height, scene=scene)
        with Twin(config, edit_spec=placement.edit) as twin:
            truth = twin.true_mounts()
            wrist = next(c for c in twin.cameras if c.role is CameraRole.WRIST)
            with twin.env(mounts=mounts, roles=roles) as env:
                if CameraRole.WRIST in mounts:
                    # the wrist camera (as calibrated) looking down at the board; the arm in the third-person view
                    try:
                        target = start_above_board(
                            mounts[CameraRole.WRIST].T_parent_cam,
                            board_centre=[x, y, 0.0],
                            K=wrist.K,
                            board=board,
                            safety=env.robot.safety.config,
                            reachable=_reachable(twin),
                        )
                    except BoardOutOfRangeError as exc:
                        print(f"fp3 calibrate verify: {exc}", file=sys.stderr)
                        continue
                else:  # the gripper facing the third-person camera (as calibrated), well inside its view
                    gb = GripperBoard()
                    try:
                        target = start_facing_camera(
                            mounts[CameraRole.THIRD_PERSON].T_parent_cam,
                            board_centre_in_flange=gb.centre_in_flange,
                            board_normal_in_flange=gb.normal_in_flange,
                            K=next(c for c in twin.cameras if c.role is CameraRole.THIRD_PERSON).K,
                            board=board,
                            config=StartConfig(distance=0.6),
                            safety=env.robot.safety.config,
                        )
                    except BoardOutOfRangeError:  # only the arm has to be seen: any pose in the view does
                        target = make_pose(np.diag([1.0, -1.0, -1.0]), [0.5, 0.1, 0.35])
                move_to(env, target)
                obs = env.observe()
            report, clouds = verify_observation(
                obs, model, stride=1 if cmd.width <= 640 else 2, board=board, thresholds=_thresholds(cmd)
            )
        attempt = (report, clouds, obs, board, (x, y), truth)
        if report.board is not None or len(roles) < 2:
            break
    if attempt is None:
        return REFUSED
    report, clouds, obs, board, (x, y), truth = attempt
    if len(roles) == 2:
        print(f"board on the twin's table at ({x:.2f}, {y:.2f}) m: {board.describe()}")
    for role, mount in mounts.items():
        dp, dr = pose_error(mount.T_parent_cam, truth[role].T_parent_cam)
        print(
            f"{role.value:>12s} calibration vs twin ground truth: {dp * 1000:.2f} mm, {np.rad2deg(dr):.3f} deg"
        )
    rc = _print_report(report)
    if cmd.view:
        _serve(show(clouds, model.points(obs.robot.joint_positions), port=cmd.port), cmd.port)
    return rc
