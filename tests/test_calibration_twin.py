"""The twin proof: the whole procedure on the MuJoCo twin, with the board rendered on the gripper or the table,
recovers the true camera poses at 1280x720; corrupted views are refused; the verify command agrees."""

from __future__ import annotations

import re

import numpy as np
import pytest

from calibration.errors import CalibrationRejectedError
from calibration.procedure import PoseSetConfig, calibrate
from calibration.solve import Pair, Setup, solve_hand_eye
from calibration.store import CalibrationStore, entry_from_result
from calibration.twin_board import GripperBoard
from fp3.cli import main as fp3_main
from robot import CameraRole
from robot.geometry import make_pose, pose_error
from robot.sim import Twin, TwinConfig

pytestmark = pytest.mark.slow

TOL_MM, TOL_DEG = 5.0, 0.5  # the bar at 1280x720
R_DOWN = np.diag([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def third_person(tmp_path_factory):
    """Eye-to-hand through the API: the board on the gripper, 14 views at 1280x720."""
    board = GripperBoard()
    with Twin(TwinConfig(width=1280, height=720), edit_spec=board.edit) as twin:
        with twin.env(roles=(CameraRole.THIRD_PERSON,)) as env:
            collected, result = calibrate(
                env,
                CameraRole.THIRD_PERSON,
                make_pose(R_DOWN, [0.6, 0.28, 0.5]),
                poses=PoseSetConfig(n_views=14, seed=1),
            )
        truth = twin.true_T_base_cam(CameraRole.THIRD_PERSON)
    path = tmp_path_factory.mktemp("calib") / "calibration.json"
    store = CalibrationStore.load_or_empty(path)
    store.put(
        entry_from_result(
            result,
            serial=collected.serial,
            K=collected.K,
            image_size=collected.image_size,
            duration_s=collected.seconds,
        )
    )
    store.save()
    return collected, result, truth, board, path


def test_eye_to_hand_recovers_the_third_person_camera(third_person):
    collected, result, truth, board, _ = third_person
    assert len(collected.pairs()) >= 12, collected.report()
    assert result.accepted, result.report()
    dp, dr = pose_error(result.X, truth)
    assert dp * 1000 < TOL_MM and np.rad2deg(dr) < TOL_DEG, result.report()
    # the board's pose on the gripper, the by-product, is right too
    dp, dr = pose_error(result.Y, board.T_flange_board)
    assert dp * 1000 < TOL_MM and np.rad2deg(dr) < TOL_DEG
    # the procedure stayed inside the safety box
    for v in collected.views:
        if v.T_base_flange is not None:
            assert np.all(v.T_base_flange[:3, 3] > [0.15, -0.65, 0.12]) and np.all(
                v.T_base_flange[:3, 3] < [0.85, 0.65, 0.95]
            )


def test_latency_corrupted_views_are_refused_with_a_reason(third_person):
    collected, *_ = third_person
    pairs = collected.pairs()
    # every board detection paired with the flange pose of the view before (a frame one stop late)
    late = [
        Pair(pairs[i - 1].T_base_flange, p.T_cam_board, p.object_points, p.image_points)
        for i, p in enumerate(pairs)
        if i > 0
    ]
    result = solve_hand_eye(late, setup=Setup.EYE_TO_HAND, K=collected.K)
    assert not result.accepted and result.refusals
    with pytest.raises(CalibrationRejectedError, match="not saved: .*(outliers|RMS)"):
        entry_from_result(
            result, serial=collected.serial, K=collected.K, image_size=collected.image_size, duration_s=1.0
        )


def test_cli_calibrates_the_wrist_camera_and_verify_agrees(third_person, twin, capsys):
    *_, path = third_person
    rc = fp3_main(
        ["calibrate", "run", "--robot", "sim", "--camera", "wrist", "--views", "12", "--file", str(path)]
    )
    captured = capsys.readouterr()
    out = captured.out
    assert rc == 0, out
    assert "ACCEPTED" in out and "saved the wrist calibration" in out
    # the status line's summary (stderr is not a terminal here, so only the summary is printed)
    views = re.search(r"\[calibrate\] (\d+) usable views of (\d+) tried", captured.err)
    assert views and 10 <= int(views.group(1)) <= 12 <= int(views.group(2)), captured.err
    store = CalibrationStore.load(path)
    twin.reset()
    dp, dr = pose_error(store.entry(CameraRole.WRIST).T_parent_cam, twin.true_T_flange_cam())
    assert dp * 1000 < TOL_MM and np.rad2deg(dr) < TOL_DEG
    # both cameras are in the one site file
    assert {e.role for e in store.entries.values()} == {CameraRole.THIRD_PERSON, CameraRole.WRIST}

    rc = fp3_main(
        ["calibrate", "verify", "--robot", "sim", "--file", str(path), "--width", "640", "--height", "360"]
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    for role in ("third_person", "wrist"):
        mm = float(re.search(rf"{role} calibration vs twin ground truth: ([\d.]+) mm", out).group(1))
        assert mm < TOL_MM
        median = float(
            re.search(rf"{role} cloud vs gripper model: +\d+ points, median +([\d.]+) mm", out).group(1)
        )
        assert median < 2.0, out  # exact depth in the twin: only the model's sampling and pixel size remain


def test_at_320x180_the_droid_board_is_too_small_to_detect_and_the_run_says_so():
    """What the twin reaches at FP3's 320x180: no views (squares of ~5 px); calibrate at 1280x720 instead."""
    from calibration.errors import NotEnoughViewsError

    with Twin(TwinConfig(width=320, height=180), edit_spec=GripperBoard().edit) as twin:
        with twin.env(roles=(CameraRole.THIRD_PERSON,)) as env:
            # not even the start view, where the board fills most of the frame a 1280x720 camera would see
            with pytest.raises(NotEnoughViewsError, match=r"board is not usable .* no ChArUco corners"):
                calibrate(
                    env,
                    CameraRole.THIRD_PERSON,
                    make_pose(R_DOWN, [0.6, 0.28, 0.5]),
                    poses=PoseSetConfig(n_views=10),
                )
