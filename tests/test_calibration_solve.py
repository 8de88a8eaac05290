"""The hand-eye solve on synthetic projections: known transforms are recovered, bad pose sets and bad views are
detected and refused with a reason."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.board import BoardConfig, corner_points
from calibration.errors import CalibrationRejectedError, DegeneratePosesError, NotEnoughViewsError
from calibration.procedure import PoseSetConfig, pose_set
from calibration.solve import METHODS, Pair, Setup, SolveConfig, solve_hand_eye
from calibration.store import entry_from_result
from robot.geometry import invert_pose, make_pose, pose_error

K = np.array([[915.0, 0.0, 639.5], [0.0, 915.0, 359.5], [0.0, 0.0, 1.0]])
SIZE = (1280, 720)
R_DOWN = np.diag([1.0, -1.0, -1.0])
OBJ = corner_points(BoardConfig())


def _look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera pose (z forward, x right, y down) at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return make_pose(np.column_stack([x, np.cross(z, x), z]), eye)


# Ground truth, built independently of the code under test.
CASES = {
    # camera in front-left of the table; board 8 cm beside the flange axis, facing the camera
    Setup.EYE_TO_HAND: dict(
        X=_look_at([1.0, 0.65, 0.65], [0.55, 0.25, 0.45]),
        Y=make_pose(Rotation.from_euler("xyz", [2.0, 0.3, 0.8]).as_matrix(), [0.06, -0.1, 0.02]),
        start=make_pose(R_DOWN, [0.6, 0.28, 0.5]),
    ),
    # camera 8.5 cm off the flange axis looking along it; board flat on the table below
    Setup.EYE_IN_HAND: dict(
        X=_look_at([0.085, 0.0, 0.03], [0.0, 0.0, 0.4], up=(1.0, 0.0, 0.0)),
        Y=make_pose(np.array([[0.0, -1, 0], [-1, 0, 0], [0, 0, -1]]), [0.59, 0.14, 0.0]),
        start=make_pose(R_DOWN, [0.5, 0.0, 0.42]),
    ),
}


def _pairs(setup: Setup, flange_poses, *, noise_px: float = 0.0, seed: int = 0) -> list[Pair]:
    """Project the board through the true chain, add pixel noise, and estimate each board pose by PnP."""
    rng = np.random.default_rng(seed)
    X, Y = CASES[setup]["X"], CASES[setup]["Y"]
    pairs = []
    for F in flange_poses:
        G = F if setup is Setup.EYE_TO_HAND else invert_pose(F)
        T = invert_pose(X) @ G @ Y
        p = OBJ @ T[:3, :3].T + T[:3, 3]
        assert np.all(p[:, 2] > 0.1), "the board must be in front of the camera"
        uv = p @ K.T
        uv = (
            uv[:, :2] / uv[:, 2:3] + rng.normal(scale=noise_px, size=(len(p), 2))
            if noise_px
            else uv[:, :2] / uv[:, 2:3]
        )
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < SIZE[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < SIZE[1])
        if inside.sum() < 20:
            continue
        ok, rvec, tvec = cv2.solvePnP(OBJ[inside], uv[inside], K, None, flags=cv2.SOLVEPNP_IPPE)
        rvec, tvec = cv2.solvePnPRefineLM(OBJ[inside], uv[inside], K, None, rvec, tvec)
        pairs.append(Pair(F, make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel()), OBJ[inside], uv[inside]))
    return pairs


def _flange_poses(setup: Setup, n: int = 20, seed: int = 0):
    return pose_set(CASES[setup]["start"], setup=setup, config=PoseSetConfig(n_views=n, seed=seed))


@pytest.mark.parametrize("setup", list(Setup))
@pytest.mark.parametrize("method", METHODS)
def test_every_method_recovers_the_transform_from_exact_views(setup, method):
    pairs = _pairs(setup, _flange_poses(setup, 12))
    assert len(pairs) >= 10
    result = solve_hand_eye(pairs, setup=setup, K=K, config=SolveConfig(method=method, refine=False))
    dp, dr = pose_error(result.X, CASES[setup]["X"])
    assert dp < 1e-4 and np.rad2deg(dr) < 1e-3, f"{method}: {dp * 1000:.3f} mm {np.rad2deg(dr):.4f} deg"
    dp, dr = pose_error(result.Y, CASES[setup]["Y"])
    assert dp < 1e-4 and np.rad2deg(dr) < 1e-3
    assert result.accepted


@pytest.mark.parametrize("setup", list(Setup))
def test_noisy_views_auto_method_with_refinement(setup):
    pairs = _pairs(setup, _flange_poses(setup, 20), noise_px=0.5, seed=1)
    result = solve_hand_eye(pairs, setup=setup, K=K)
    dp, dr = pose_error(result.X, CASES[setup]["X"])
    assert dp < 1.5e-3 and np.rad2deg(dr) < 0.1
    assert result.accepted, result.report()
    assert result.method.endswith("+refine") and set(result.methods) == set(METHODS)
    assert len(result.validation) == 6 and len(result.train) == 14  # DROID's 70/30
    t_mm, r_deg, px = result.validation_residuals.rms()
    assert 0 < t_mm < 5 and 0 < r_deg < 0.5 and 0.3 < px < 1.0  # ~ the injected 0.5 px per axis
    assert not result.outliers


def test_rotations_about_one_axis_only_are_degenerate():
    start = CASES[Setup.EYE_IN_HAND]["start"]
    poses = [
        start @ make_pose(Rotation.from_euler("z", a).as_matrix(), [0.01 * i, 0, 0])
        for i, a in enumerate(np.linspace(-0.4, 0.4, 12))
    ]
    with pytest.raises(DegeneratePosesError, match="one axis"):
        solve_hand_eye(_pairs(Setup.EYE_IN_HAND, poses), setup=Setup.EYE_IN_HAND, K=K)


def test_pure_translations_are_degenerate():
    start = CASES[Setup.EYE_TO_HAND]["start"]
    poses = [
        start @ make_pose(np.eye(3), np.random.default_rng(i).uniform(-0.05, 0.05, 3)) for i in range(12)
    ]
    with pytest.raises(DegeneratePosesError, match="barely rotates"):
        solve_hand_eye(_pairs(Setup.EYE_TO_HAND, poses), setup=Setup.EYE_TO_HAND, K=K)


def test_too_few_views():
    pairs = _pairs(Setup.EYE_TO_HAND, _flange_poses(Setup.EYE_TO_HAND, 6))
    with pytest.raises(NotEnoughViewsError, match="required"):
        solve_hand_eye(pairs, setup=Setup.EYE_TO_HAND, K=K)


def test_one_corrupted_view_is_rejected_as_an_outlier_and_the_result_stays_accurate():
    setup = Setup.EYE_TO_HAND
    pairs = _pairs(setup, _flange_poses(setup, 20), noise_px=0.3, seed=2)
    bad = 3
    # the flange pose of another instant (as with a stale frame): 5 cm and 10 deg off
    moved = pairs[bad].T_base_flange @ make_pose(Rotation.from_euler("x", 0.17).as_matrix(), [0.05, 0, 0])
    pairs[bad] = Pair(moved, pairs[bad].T_cam_board, pairs[bad].object_points, pairs[bad].image_points)
    result = solve_hand_eye(pairs, setup=setup, K=K)
    assert [i for i, _ in result.outliers] == [bad]
    assert "outlier" in result.outliers[0][1]
    assert result.accepted, result.report()
    dp, dr = pose_error(result.X, CASES[setup]["X"])
    assert dp < 1.5e-3 and np.rad2deg(dr) < 0.1


def test_many_corrupted_views_are_refused_with_a_reason_and_not_saved():
    setup = Setup.EYE_IN_HAND
    pairs = _pairs(setup, _flange_poses(setup, 20), noise_px=0.3, seed=3)
    rng = np.random.default_rng(0)
    # half the views paired with the wrong flange pose
    idx = rng.choice(len(pairs), len(pairs) // 2, replace=False)
    flanges = [pairs[i].T_base_flange for i in np.roll(idx, 1)]
    for i, F in zip(idx, flanges):
        pairs[i] = Pair(F, pairs[i].T_cam_board, pairs[i].object_points, pairs[i].image_points)
    result = solve_hand_eye(pairs, setup=setup, K=K)
    assert not result.accepted
    assert any("outliers" in r or "RMS" in r for r in result.refusals), result.refusals
    assert "REFUSED" in result.report()
    with pytest.raises(CalibrationRejectedError, match="not saved"):
        entry_from_result(result, serial="123", K=K, image_size=SIZE, duration_s=1.0)
    forced = entry_from_result(result, serial="123", K=K, image_size=SIZE, duration_s=1.0, force=True)
    assert forced.forced and forced.refusals == result.refusals


def test_a_scale_refusal_does_not_ask_for_more_views():
    """The board's printed size is a fault of the print: issue 26, its refusal ended "re-run with more or
    better views", which no number of views fixes. The solve's own refusals still say so."""
    import dataclasses

    from calibration.scale import estimate_scale, scale_refusal

    setup = Setup.EYE_IN_HAND
    good = solve_hand_eye(_pairs(setup, _flange_poses(setup, 16), noise_px=0.2, seed=5), setup=setup, K=K)
    assert good.accepted
    size = scale_refusal(estimate_scale(np.full(50, 0.97)), declared_square_m=0.02)
    assert size.startswith("the board is printed at 97.0%")
    messages = {}
    for name, refusals in {
        "size": (size,),
        "views": ("held-out translation RMS 6.0 mm > 5.0 mm",),
        "both": ("held-out translation RMS 6.0 mm > 5.0 mm", size),
    }.items():
        with pytest.raises(CalibrationRejectedError) as info:
            entry_from_result(
                dataclasses.replace(good, refusals=refusals), serial="1", K=K, image_size=SIZE, duration_s=1.0
            )
        messages[name] = str(info.value)
    assert "more or better views" not in messages["size"] and "More views cannot fix this" in messages["size"]
    assert "Reprint it at 100 %" in messages["size"] and "--force" in messages["size"]
    assert "re-run with more or better views" in messages["views"]
    assert "more views cannot fix it" in messages["both"] and "Reprint it" in messages["both"]
    assert "more or better views" not in messages["both"]


def test_thresholds_refuse_an_inaccurate_calibration():
    setup = Setup.EYE_TO_HAND
    pairs = _pairs(setup, _flange_poses(setup, 16), noise_px=3.0, seed=4)
    strict = SolveConfig(max_translation_mm=0.5, max_rotation_deg=0.05)
    result = solve_hand_eye(pairs, setup=setup, K=K, config=strict)
    assert not result.accepted
    assert any("held-out translation RMS" in r for r in result.refusals)
