"""Calibration wherever the cameras are: the twin's placement options, start poses that face the board to the
camera, lost views replaced, the board's scale checked, and the CLI at placements other than the default."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.board import BoardConfig
from calibration.procedure import (
    BoardOutOfRangeError,
    BoardOutOfViewError,
    detection_range,
    start_above_board,
    start_facing_camera,
)
from calibration.scale import check_ruler, corner_depth_ratios, estimate_scale, scale_refusal
from calibration.twin_board import GripperBoard
from fp3.commands._placement import PlacementError, TwinPlacement
from robot import CameraRole
from robot.geometry import cartesian_position_from_pose, make_pose, pose_error, pose_from_cartesian_position
from robot.sim.scene import SceneConfig, look_at_quat

#: the twin's 1280x720 third-person intrinsics (ZED 2 vertical field of view, 70 deg)
K_720 = np.array([[514.1, 0.0, 639.5], [0.0, 514.1, 359.5], [0.0, 0.0, 1.0]])


def look_at_pose(eye, target, up=(0.0, 0.0, 1.0)) -> tuple[float, ...]:
    """6 numbers (OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    w, x, y, z = look_at_quat(np.asarray(eye, float), np.asarray(target, float), np.asarray(up, float))
    R = Rotation.from_quat([x, y, z, w]).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    return tuple(cartesian_position_from_pose(make_pose(R, eye)))


def test_scene_places_the_cameras_at_the_poses_given():
    from robot.sim import Twin, TwinConfig

    tp = look_at_pose([0.9, -0.7, 0.8], [0.45, 0.05, 0.1])
    wrist = tuple(
        cartesian_position_from_pose(
            make_pose(Rotation.from_euler("xyz", [0.3, -0.2, 1.2]).as_matrix(), [0.07, 0.03, 0.02])
        )
    )
    with Twin(TwinConfig(scene=SceneConfig(third_person_pose=tp, wrist_pose_in_flange=wrist))) as twin:
        dp, dr = pose_error(twin.true_T_base_cam(CameraRole.THIRD_PERSON), pose_from_cartesian_position(tp))
        assert dp < 1e-9 and dr < 1e-6
        dp, dr = pose_error(twin.true_T_flange_cam(), pose_from_cartesian_position(wrist))
        assert dp < 1e-9 and dr < 1e-6


def test_placement_options_and_scene_file(tmp_path):
    f = tmp_path / "scene.toml"
    f.write_text("[third_person]\nposition = [1.0, -0.65, 0.65]\ntarget = [0.4, 0.0, 0.15]\n")
    scene = TwinPlacement(scene=str(f)).scene_config()
    assert scene.third_person_position == (1.0, -0.65, 0.65) and scene.third_person_pose is None
    # the command line wins over the file
    scene = TwinPlacement(scene=str(f), wrist_mount=(0.0, 0.08, 0.03, 0.0, 0.0, 0.0)).scene_config()
    assert scene.wrist_pose_in_flange == (0.0, 0.08, 0.03, 0.0, 0.0, 0.0)
    j = tmp_path / "scene.json"
    j.write_text(json.dumps({"wrist": {"pose": [0.0, 0.08, 0.03, 0.1, 0.0, 0.0]}}))
    assert TwinPlacement(scene=str(j)).scene_config().wrist_pose_in_flange[3] == 0.1
    for text, match in [
        ("[third_person]\npose = [1, 2, 3]\n", "6 finite numbers"),
        ("[third_person]\nposition = [1, 2, 3]\n", "both position and target"),
        ("[third_person]\npose = [1, 2, 3, 0, 0, 0]\ntarget = [0, 0, 0]\n", "not both"),
        ("[wrist]\nroll = 1\n", r"unknown key\(s\) \['roll'\]"),
        ("[table]\n", "unknown table"),
        ("[wrist\n", "not valid TOML"),
    ]:
        f.write_text(text)
        with pytest.raises(PlacementError, match=match):
            TwinPlacement(scene=str(f)).scene_config()
    with pytest.raises(PlacementError, match="cannot read"):
        TwinPlacement(scene=str(tmp_path / "missing.toml")).scene_config()


def test_run_and_eval_refuse_a_bad_placement_before_doing_anything(tmp_path, capsys):
    from fp3.cli import main as fp3_main

    bad = tmp_path / "s.toml"
    bad.write_text("[wrist]\npose = [0, 0]\n")
    assert fp3_main(["eval", "--policy", "hold", "--scene", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "6 finite numbers" in capsys.readouterr().err
    assert fp3_main(["run", "--scripted", "--scene", str(bad), "--no-viewer"]) == 2
    assert "6 finite numbers" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "eye,target",
    [
        ((1.0, 0.65, 0.65), (0.4, 0.0, 0.15)),  # the default
        ((1.0, -0.65, 0.65), (0.4, 0.0, 0.15)),  # right side
        ((0.7, 0.9, 0.3), (0.5, 0.0, 0.2)),  # low, from the left
        ((0.3, 0.85, 0.6), (0.45, 0.0, 0.15)),  # on the left, beside the base
    ],
)
def test_start_pose_faces_the_board_to_the_camera(eye, target):
    gb = GripperBoard()
    T_cam = pose_from_cartesian_position(look_at_pose(eye, target))
    T = start_facing_camera(
        T_cam,
        board_centre_in_flange=gb.centre_in_flange,
        board_normal_in_flange=gb.normal_in_flange,
        K=K_720,
        board=BoardConfig(),
    )
    centre = T[:3, :3] @ gb.centre_in_flange + T[:3, 3]
    to_cam = (T_cam[:3, 3] - centre) / np.linalg.norm(T_cam[:3, 3] - centre)
    assert np.dot(T[:3, :3] @ gb.normal_in_flange, to_cam) > np.cos(np.deg2rad(1.0))  # square-on
    assert 0.3 <= np.linalg.norm(T_cam[:3, 3] - centre) <= detection_range(BoardConfig(), K_720)
    # in front of the camera, near its optical axis
    p = np.linalg.inv(T_cam) @ np.append(centre, 1.0)
    assert p[2] > 0 and np.hypot(p[0], p[1]) / p[2] < np.tan(np.deg2rad(25))


def test_start_above_board_points_any_wrist_mount_at_the_board():
    X0 = pose_from_cartesian_position((0.085, 0.0, 0.03, -0.2258, 0.0, 1.5708))  # the default mount
    turned = make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0, 0, 0]) @ X0
    tilted = X0 @ make_pose(Rotation.from_euler("x", 25, degrees=True).as_matrix(), [0, 0, 0])
    centre = np.array([0.5, 0.05, 0.0])
    for X in (X0, turned, tilted):
        T = start_above_board(X, board_centre=centre, K=K_720, board=BoardConfig())
        cam = T @ X
        look = cam[:3, 2]
        to_board = (centre - cam[:3, 3]) / np.linalg.norm(centre - cam[:3, 3])
        assert np.dot(look, to_board) > np.cos(np.deg2rad(1.0))
        assert np.linalg.norm(centre - cam[:3, 3]) == pytest.approx(0.45, abs=0.01)


def test_a_camera_beyond_the_boards_range_is_told_which_board_works():
    gb = GripperBoard()
    far = pose_from_cartesian_position(look_at_pose((1.9, 0.0, 0.9), (0.5, 0.0, 0.2)))
    with pytest.raises(BoardOutOfRangeError, match=r"detectable only to about 0.6\d m") as info:
        start_facing_camera(
            far,
            board_centre_in_flange=gb.centre_in_flange,
            board_normal_in_flange=gb.normal_in_flange,
            K=K_720,
            board=BoardConfig(),
        )
    msg = str(info.value)
    assert "fp3 calibrate board --board.squares-x" in msg
    sq = float(msg.split("--board.square-length ")[1].split()[0])
    distance = float(msg.split(" m from the nearest")[0].split()[-1])
    assert detection_range(BoardConfig(square_length=sq, marker_length=0.75 * sq), K_720) >= distance


def test_a_camera_too_far_for_any_printable_board_is_told_how_near_it_must_be():
    gb = GripperBoard()
    far = pose_from_cartesian_position(look_at_pose((2.6, 0.0, 1.0), (0.5, 0.0, 0.2)))
    with pytest.raises(BoardOutOfRangeError, match="fits an A3 sheet") as info:
        start_facing_camera(
            far,
            board_centre_in_flange=gb.centre_in_flange,
            board_normal_in_flange=gb.normal_in_flange,
            K=K_720,
            board=BoardConfig(),
        )
    assert "put the camera within about 1.45 m" in str(info.value)
    assert "fp3 calibrate board" not in str(info.value)  # no board to print would do


@pytest.mark.parametrize(
    "eye,target,up",
    [
        ((1.0, 0.65, 0.65), (2.0, 1.5, 0.65), (0.0, 0.0, 1.0)),  # level, facing away from the robot
        ((1.0, 0.65, 0.65), (1.0, 0.65, 2.0), (1.0, 0.0, 0.0)),  # at the ceiling
    ],
)
def test_a_camera_that_sees_no_place_for_the_board_is_told_to_turn(eye, target, up):
    gb = GripperBoard()
    T_cam = pose_from_cartesian_position(look_at_pose(eye, target, up))
    with pytest.raises(BoardOutOfViewError, match="does not see anywhere the arm can hold the board"):
        start_facing_camera(
            T_cam,
            board_centre_in_flange=gb.centre_in_flange,
            board_normal_in_flange=gb.normal_in_flange,
            K=K_720,
            board=BoardConfig(),
        )


def test_scale_from_depth_and_ruler():
    from calibration.detect import BoardDetection

    rng = np.random.default_rng(0)
    T = make_pose(Rotation.from_euler("x", 160, degrees=True).as_matrix(), [0.05, 0.02, 0.5])
    obj = np.stack(np.meshgrid(np.arange(13) * 0.02, np.arange(8) * 0.02), -1).reshape(-1, 2)
    obj = np.concatenate([obj, np.zeros((len(obj), 1))], 1)
    cam = obj @ T[:3, :3].T + T[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * 514.1 + [639.5, 359.5]
    det = BoardDetection(True, "", np.arange(len(obj), dtype=np.int32), uv, obj, T, 0.1)
    depth = np.full((720, 1280), np.nan, np.float32)
    for (u, v), z in zip(uv, cam[:, 2]):  # a board printed at 97 %: really 3 % nearer than PnP thinks
        depth[int(round(v)) - 2 : int(round(v)) + 3, int(round(u)) - 2 : int(round(u)) + 3] = (
            0.97 * z + rng.normal(0, 1e-4)
        )
    est = estimate_scale(corner_depth_ratios(det, depth))
    assert est.n_corners == len(obj) and est.scale == pytest.approx(0.97, abs=0.001)
    assert "97.0% of its declared size" in scale_refusal(est, declared_square_m=0.02)
    assert scale_refusal(estimate_scale(np.full(50, 1.005)), declared_square_m=0.02) == ""
    assert (
        scale_refusal(estimate_scale(np.full(5, 0.9)), declared_square_m=0.02) == ""
    )  # unmeasured: no refusal
    assert check_ruler(20.1, declared_square_m=0.02) == ""
    assert "19.4 mm but 20 mm are declared" in check_ruler(19.4, declared_square_m=0.02)


def test_lost_views_are_replaced_around_the_same_pivot(monkeypatch):
    """Every other target is unreachable: spares from the same generator make up the count."""
    import calibration.procedure as proc
    from calibration.detect import BoardDetection
    from robot.types import CameraFrame

    class Camera:
        role, serial = CameraRole.WRIST, "w"

        def read(self):
            return CameraFrame(
                "w",
                CameraRole.WRIST,
                np.zeros((4, 4, 3), np.uint8),
                np.zeros((4, 4), np.float32),
                np.eye(3),
                0,
            )

    class Robot:
        def state(self):
            class S:
                T_base_flange = np.eye(4)

            return S()

    class Env:
        cameras = [Camera()]
        robot = Robot()

    class Detector:
        def __init__(self, *a):
            pass

        def detect(self, *a):
            return BoardDetection(
                True, "", np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros((0, 3)), np.eye(4), 0.1
            )

    targets = [make_pose(np.eye(3), [0.5, 0, 0.4 + 0.001 * i]) for i in range(6)]
    spares = iter([make_pose(np.eye(3), [0.5, 0.1, 0.4 + 0.001 * i]) for i in range(20)])

    def reachable(env, target, config=None):  # planned views 0 and 3 and the first spare are not
        return (
            target is not targets[0]
            and target is not targets[3]
            and not (target[1, 3] > 0 and target[2, 3] < 0.4005)
        )

    monkeypatch.setattr(proc, "move_to", reachable)
    monkeypatch.setattr(proc, "BoardDetector", Detector)
    collected = proc.collect(Env(), CameraRole.WRIST, targets, spares=spares)
    assert sum(v.ok for v in collected.views) == 6
    assert sum(v.spare for v in collected.views) == 2 + 1  # two lost planned views, one lost spare
    assert "drawn to replace lost views" in collected.report()


# ---- the CLI at placements other than the default (1280x720: the DROID board needs it) --------------------

TOL_MM, TOL_DEG = 1.0, 0.1


def _yawed(deg: float, eye: tuple[float, float, float] = (1.0, 0.65, 0.65)) -> tuple[float, ...]:
    eye = np.array(eye)
    d = np.array([0.4, 0.0, 0.15]) - eye
    return look_at_pose(eye, eye + Rotation.from_euler("z", deg, degrees=True).as_matrix() @ d)


_X0 = pose_from_cartesian_position((0.085, 0.0, 0.03, -0.2258, 0.0, 1.5708))  # the default wrist mount
PLACEMENTS = {
    "third_person right side": (
        "third_person",
        "--third-person-pose",
        look_at_pose((1.0, -0.65, 0.65), (0.4, 0.0, 0.15)),
    ),
    "third_person yawed 30 deg": ("third_person", "--third-person-pose", _yawed(-30.0)),
    # the board turned some 150 deg from home: the arm is placed at the start, not driven there
    "third_person right side yawed 30 deg": (
        "third_person",
        "--third-person-pose",
        _yawed(-30.0, eye=(1.0, -0.65, 0.65)),
    ),
    # placed at the start, the arm's elbow moves on for seconds (the IK's pull towards home): it must settle
    "third_person beside the base, right": (
        "third_person",
        "--third-person-pose",
        look_at_pose((0.3, -0.85, 0.6), (0.45, 0.0, 0.15)),
    ),
    "third_person low at the back": (
        "third_person",
        "--third-person-pose",
        look_at_pose((1.25, 0.0, 0.35), (0.45, 0.0, 0.2)),
    ),
    "wrist turned 90 deg": (
        "wrist",
        "--wrist-mount",
        tuple(
            cartesian_position_from_pose(
                make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0, 0, 0]) @ _X0
            )
        ),
    ),
    "wrist tilted 25 deg": (
        "wrist",
        "--wrist-mount",
        tuple(
            cartesian_position_from_pose(
                _X0 @ make_pose(Rotation.from_euler("x", 25, degrees=True).as_matrix(), [0, 0, 0])
            )
        ),
    ),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PLACEMENTS))
def test_cli_calibrates_a_moved_camera(name, tmp_path, capsys):
    import re

    from calibration.store import CalibrationStore
    from fp3.cli import main as fp3_main

    camera, option, pose, *board = PLACEMENTS[name]
    path = tmp_path / "calibration.json"
    args = ["calibrate", "run", "--robot", "sim", "--camera", camera, "--views", "10", "--file", str(path)]
    rc = fp3_main(args + [option, *map(str, pose), *board])
    captured = capsys.readouterr()
    assert rc == 0, captured.out + captured.err
    mm, deg = map(
        float, re.search(r"twin ground truth: error ([\d.]+) mm, ([\d.]+) deg", captured.out).groups()
    )
    assert mm < TOL_MM and deg < TOL_DEG, captured.out
    entry = CalibrationStore.load(path).entry(CameraRole(camera))
    # the file says where the twin had the camera, so verify builds the same scene
    np.testing.assert_allclose(
        pose_from_cartesian_position(entry.twin_pose), pose_from_cartesian_position(pose), atol=1e-6
    )


@pytest.mark.slow
def test_cli_refuses_a_board_printed_at_97_percent(tmp_path, capsys):
    from fp3.cli import main as fp3_main

    path = tmp_path / "calibration.json"
    rc = fp3_main(
        [
            "calibrate",
            "run",
            "--robot",
            "sim",
            "--views",
            "10",
            "--twin-print-scale",
            "0.97",
            "--file",
            str(path),
        ]
    )
    captured = capsys.readouterr()
    assert rc == 1, captured.out
    assert "printed at 97.0% of its declared size" in captured.err and "19.40 mm squares" in captured.err
    # issue 26: the refusal said "re-run with more or better views", which no number of views fixes
    assert "more views cannot fix" in captured.err.lower() and "more or better views" not in captured.err
    assert not path.exists()


@pytest.mark.slow
def test_cli_verify_builds_the_files_placement_and_fails_a_5mm_wrist_error(tmp_path, capsys):
    from calibration.store import CalibrationEntry, CalibrationStore
    from fp3.cli import main as fp3_main

    tp = look_at_pose((1.0, -0.65, 0.65), (0.4, 0.0, 0.15))  # not the default: verify must build it
    wrong_wrist = _X0 @ make_pose(np.eye(3), [0.005, 0.0, 0.0])
    store = CalibrationStore(path=tmp_path / "calibration.json")
    import time

    for serial, role, T, twin_pose in [
        ("sim_third_person", CameraRole.THIRD_PERSON, pose_from_cartesian_position(tp), tp),
        ("sim_wrist", CameraRole.WRIST, wrong_wrist, tuple(cartesian_position_from_pose(_X0))),
    ]:
        store.put(
            CalibrationEntry(
                serial, role, T, "test", 10, 10, {}, K_720, (1280, 720), time.time(), 1.0, twin_pose=twin_pose
            )
        )
    store.save()
    rc = fp3_main(
        [
            "calibrate",
            "verify",
            "--robot",
            "sim",
            "--file",
            str(store.path),
            "--width",
            "640",
            "--height",
            "360",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "cameras at the calibration file's twin placement (third_person, wrist)" in out
    assert "third_person calibration vs twin ground truth: 0.00 mm, 0.000 deg" in out
    assert "wrist calibration vs twin ground truth: 5.00 mm" in out
    assert "third_person: PASS" in out and "wrist: FAIL" in out and "verify: FAIL (wrist)" in out
    assert "limits 2.5 mm / 0.25 deg" in out


@pytest.mark.slow
@pytest.mark.parametrize(
    "eye,target,distance,squares",
    [
        ((1.0, 0.95, 0.95), (0.4, 0.0, 0.15), "0.71", "9 x 6 squares of 30 mm"),
        ((1.5, 0.2, 0.75), (0.45, 0.0, 0.2), "0.75", "9 x 6 squares of 30 mm"),
        # beyond the target's 1.2 m: 6 x 4 squares of 45 mm (15 corners) were refused here, 7 x 5 calibrate
        ((1.9, 0.0, 0.9), (0.5, 0.0, 0.2), "1.16", "7 x 5 squares of 45 mm"),
    ],
    ids=["30 cm sideways and up", "1.2 m away", "1.56 m away"],
)
def test_cli_names_the_board_a_far_camera_needs_and_calibrates_with_it(
    eye, target, distance, squares, tmp_path, capsys
):
    """Beyond DROID's board's range the run says which board to print; with that board the run calibrates."""
    import re

    from calibration.store import CalibrationStore
    from fp3.cli import main as fp3_main

    pose = look_at_pose(eye, target)
    path = tmp_path / "calibration.json"
    args = ["calibrate", "run", "--robot", "sim", "--views", "10", "--file", str(path)]
    args += ["--third-person-pose", *map(str, pose)]
    rc = fp3_main(args)
    err = capsys.readouterr().err
    assert rc == 1 and not path.exists()
    assert f"the third_person camera is {distance}" in err and squares in err, err
    assert "is detectable only to about 0.60 m at 1280x720" in err
    board = re.search(r"`fp3 calibrate board (--board\.\S+ \S+(?: --board\.\S+ \S+)*) --out", err).group(1)
    rc = fp3_main(args + board.split())
    captured = capsys.readouterr()
    assert rc == 0, captured.out + captured.err
    mm, deg = map(
        float, re.search(r"twin ground truth: error ([\d.]+) mm, ([\d.]+) deg", captured.out).groups()
    )
    assert mm < TOL_MM and deg < TOL_DEG, captured.out
    entry = CalibrationStore.load(path).entry(CameraRole.THIRD_PERSON)
    np.testing.assert_allclose(
        pose_from_cartesian_position(entry.twin_pose), pose_from_cartesian_position(pose), atol=1e-6
    )


@pytest.mark.slow
def test_cli_refuses_a_camera_that_looks_away_from_the_workspace(tmp_path, capsys):
    from fp3.cli import main as fp3_main

    pose = look_at_pose((1.0, 0.65, 0.65), (2.0, 1.5, 0.65))  # level, facing away from the robot
    path = tmp_path / "calibration.json"
    args = ["calibrate", "run", "--robot", "sim", "--views", "10", "--file", str(path)]
    assert fp3_main(args + ["--third-person-pose", *map(str, pose)]) == 1
    err = capsys.readouterr().err
    assert "does not see anywhere the arm can hold the board" in err and "Turn the camera towards" in err
    assert not path.exists()
