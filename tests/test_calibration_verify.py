"""The verify figures: clouds through the true extrinsics sit on the gripper model; a wrong calibration shows."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.procedure import move_to
from calibration.verify import RobotModel, cloud_agreement, frame_cloud, verify_observation
from robot import CameraMount, CameraRole
from robot.geometry import make_pose


@pytest.fixture(scope="module")
def model():
    return RobotModel()


def _observe(twin, mounts):
    twin.reset()
    with twin.env(mounts=mounts) as env:
        move_to(env, make_pose(np.diag([1.0, -1.0, -1.0]), [0.5, 0.1, 0.35]))
        return env.observe()


def test_true_extrinsics_put_the_clouds_on_the_gripper_model(twin, model):
    report, clouds = verify_observation(_observe(twin, twin.true_mounts()), model)
    for role in CameraRole:
        g = report.gripper[role]
        assert g.n_points > 100, role
        assert g.median_mm < 1.5 and g.p90_mm < 3.0, (role, g)
    assert report.cross is not None and report.cross.n_overlap > 1000
    assert report.cross.median_mm < 6.0
    # the cloud's points really are in the base frame: the table top is z = 0
    table = clouds[CameraRole.THIRD_PERSON]
    table = table[(np.abs(table[:, 2]) < 0.01) & (table[:, 0] > 0.7)]
    assert len(table) > 100 and abs(float(np.median(table[:, 2]))) < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("role", list(CameraRole))
def test_a_1cm_error_shows_in_the_gripper_figure(twin, model, role):
    mounts = twin.true_mounts()
    good = verify_observation(_observe(twin, mounts), model)[0].gripper[role]
    wrong = dict(mounts)
    wrong[role] = CameraMount(
        role,
        mounts[role].T_parent_cam
        @ make_pose(Rotation.from_rotvec([0, 0, 0.002]).as_matrix(), [0.01, 0.0, 0.0]),
        "perturbed",
    )
    bad = verify_observation(_observe(twin, wrong), model)[0].gripper[role]
    assert bad.p90_mm > 2 * good.p90_mm and bad.p90_mm > 4.0, (good, bad)


def test_icp_finds_a_known_offset_between_two_clouds():
    rng = np.random.default_rng(0)
    # a box-like static scene with three non-parallel planes (ICP is well posed)
    a = rng.uniform(0, 0.3, (6000, 3))
    a[:2000, 0] = 0.0
    a[2000:4000, 1] = 0.0
    a[4000:, 2] = 0.0
    R = Rotation.from_rotvec([0.0, 0.0, np.deg2rad(0.5)]).as_matrix()
    b = a @ R.T + [0.004, -0.003, 0.002]
    c = cloud_agreement(a, b, max_distance=0.02)
    assert c.icp_translation_mm == pytest.approx(np.linalg.norm([4, 3, 2]), abs=1.5)
    assert c.icp_rotation_deg == pytest.approx(0.5, abs=0.15)


@pytest.mark.parametrize("variant", ["given normals", "estimated normals", "point to point"])
def test_open3d_icp_recovers_a_known_motion_in_each_variant(variant):
    """Noise-free points on three planes moved by a known T: each ICP variant gives T back (point-to-plane
    with the true normals to a micrometre; estimated normals and point-to-point to well under the verify
    thresholds)."""
    from calibration.verify import icp

    rng = np.random.default_rng(1)
    a = rng.uniform(0, 0.3, (6000, 3))
    normals = np.zeros_like(a)
    for k in range(3):
        a[2000 * k : 2000 * (k + 1), k] = 0.0
        normals[2000 * k : 2000 * (k + 1), k] = 1.0
    T_true = make_pose(Rotation.from_rotvec([0.004, -0.003, 0.008]).as_matrix(), [0.003, -0.002, 0.004])
    target = a @ T_true[:3, :3].T + T_true[:3, 3]
    kw = {
        "given normals": {"target_normals": normals @ T_true[:3, :3].T},
        "estimated normals": {},
        "point to point": {"point_to_plane": False},
    }[variant]
    T = icp(a, target, max_distance=0.02, iterations=60, **kw)
    dp = np.linalg.norm(T[:3, 3] - T_true[:3, 3])
    dr = np.rad2deg(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).magnitude())
    tol_mm, tol_deg = (0.001, 1e-4) if variant == "given normals" else (0.3, 0.05)
    assert 1000 * dp < tol_mm and dr < tol_deg, (variant, 1000 * dp, dr)


def test_robot_model_normals_are_unit_and_perpendicular_to_its_surface(model):
    """Each sampled point's normal is its face's: a point moved along it leaves the surface, one moved across
    it (in the face's plane) stays at about the sampling spacing from the other samples."""
    from scipy.spatial import cKDTree

    pts, nrm = model.surface(np.zeros(7))
    assert pts.shape == nrm.shape
    length = np.linalg.norm(nrm, axis=1)
    assert np.mean(np.abs(length - 1.0) < 1e-5) > 0.99  # only vertices of no face keep a zero normal
    tree = cKDTree(pts)
    sample = np.random.default_rng(0).choice(np.flatnonzero(np.abs(length - 1) < 1e-5), 2000, replace=False)
    n = nrm[sample]
    tangent = np.cross(n, [0.0, 0.0, 1.0])
    near_z = np.linalg.norm(tangent, axis=1) < 0.1  # a normal along z: take a tangent across x instead
    tangent[near_z] = np.cross(n[near_z], [1.0, 0.0, 0.0])
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    d_along = tree.query(pts[sample] + 0.004 * n)[0]
    d_across = tree.query(pts[sample] + 0.004 * tangent)[0]
    assert np.median(d_across) < 0.5 * np.median(d_along), (np.median(d_across), np.median(d_along))


def test_frame_cloud_backprojects_with_the_pinhole_model():
    from robot.types import CameraFrame

    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    depth = np.full((48, 64), 2.0, np.float32)
    depth[0, 0] = np.nan
    frame = CameraFrame("s", CameraRole.THIRD_PERSON, np.zeros((48, 64, 3), np.uint8), depth, K, 0)
    T = make_pose(np.eye(3), [1.0, 0.0, 0.0])
    cloud = frame_cloud(frame, T)
    assert cloud.shape == (48 * 64 - 1, 6) and cloud.dtype == np.float32
    # pixel (63, 47): x = (63 - 31.5) / 100 * 2, y = (47 - 23.5) / 100 * 2, z = 2, then +1 m in x
    np.testing.assert_allclose(cloud[-1, :3], [1.0 + 0.63, 0.47, 2.0], atol=1e-6)


def test_viewer_serves_the_fused_cloud_on_loopback():
    import socket
    import urllib.request

    from calibration.verify import show

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cloud = np.random.default_rng(0).random((100, 6)).astype(np.float32)
    server = show({CameraRole.WRIST: cloud}, np.zeros((10, 3)), port=port)
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200
    finally:
        server.stop()


# ---- the verdict: 5 mm or 0.5 deg on either camera fails, the truth passes -------------------------------


@pytest.fixture(scope="module")
def both_see_the_board():
    """One observation at 640x360 as `verify --robot sim` makes it: a board on the table that the third-person
    camera sees, the wrist camera above it. The frames do not depend on the extrinsics checked, so each
    perturbation below reuses them."""
    from calibration.board import BoardConfig
    from calibration.procedure import start_above_board
    from calibration.twin_board import TableBoard, TwinBoardConfig
    from fp3.commands.calibrate import _board_spot
    from robot.sim import Twin, TwinConfig

    with Twin(TwinConfig(width=640, height=360)) as bare:
        (x, y), board = _board_spot(bare, BoardConfig())[0]
    placement = TableBoard(config=TwinBoardConfig(board=board), centre=(x, y))
    with Twin(TwinConfig(width=640, height=360), edit_spec=placement.edit) as twin:
        mounts = twin.true_mounts()
        with twin.env() as env:
            wrist_K = twin.cameras[1].K
            move_to(
                env,
                start_above_board(
                    mounts[CameraRole.WRIST].T_parent_cam, board_centre=[x, y, 0.0], K=wrist_K, board=board
                ),
            )
            obs = env.observe()
    return obs, board


def _perturbed(obs, role, E):
    import dataclasses

    T = dict(obs.T_base_cam)
    T[role] = T[role] @ E  # an extrinsic error in the camera frame (T_parent_cam @ E)
    return dataclasses.replace(obs, T_base_cam=T)


def _rot(axis, deg):
    return make_pose(Rotation.from_rotvec(np.deg2rad(deg) * np.asarray(axis, float)).as_matrix(), [0, 0, 0])


@pytest.mark.slow
def test_verify_passes_the_truth_and_fails_5mm_or_half_a_degree_on_either_camera(both_see_the_board, model):
    obs, board = both_see_the_board
    report, _ = verify_observation(obs, model, board=board)
    assert report.board is not None and report.board.n >= 10, report.board_note
    verdicts = report.verdicts()
    assert all(v.passed for v in verdicts.values()), [v.line() for v in verdicts.values()]
    assert report.robot[CameraRole.THIRD_PERSON].translation_mm < 1.0
    # the board check's own reading of the truth (0.16 deg in a CI run): well inside
    # the 0.25 deg verdict threshold, which is what the 0.5 deg errors below must exceed
    assert report.board.translation_mm < 1.0 and report.board.rotation_deg < 0.2
    T_bf = obs.robot.T_base_flange
    R_wrist = (T_bf @ np.linalg.inv(T_bf) @ obs.T_base_cam[CameraRole.WRIST])[:3, :3]
    in_plane = R_wrist.T @ np.array([0.6, 0.8, 0.0])  # along the table: the clouds' ICP slides there
    cases = [
        (CameraRole.THIRD_PERSON, make_pose(np.eye(3), [0.0, 0.0, 0.005])),  # along its optical axis
        (CameraRole.THIRD_PERSON, _rot([0, 0, 1], 0.5)),  # about its optical axis
        (CameraRole.WRIST, make_pose(np.eye(3), 0.005 * in_plane)),
        (CameraRole.WRIST, _rot([0, 0, 1], 0.5)),  # a yaw over the table plane
    ]
    for role, E in cases:
        report, _ = verify_observation(_perturbed(obs, role, E), model, board=board)
        verdicts = report.verdicts()
        assert not verdicts[role].passed, verdicts[role].line()
        if role is CameraRole.WRIST:  # the third-person camera is not blamed for the wrist's error
            assert verdicts[CameraRole.THIRD_PERSON].passed
        # the figure that judges the camera grows with the error: it reads most of it
        fig = report.robot[role] if role is CameraRole.THIRD_PERSON else report.board
        assert fig.translation_mm > 3.0 or fig.rotation_deg > 0.35, verdicts[role].line()


def _plane_seen_from_above(rng, n=8000):
    """A table-like patch z = 0 under a camera 0.45 m above it, and the patch's normals."""
    p = np.column_stack([rng.uniform(0.3, 0.7, n), rng.uniform(-0.2, 0.2, n), np.zeros(n)])
    return p, np.tile([0.0, 0.0, 1.0], (n, 1)), np.array([0.5, 0.0, 0.45])


def test_a_plane_fixes_its_height_and_tilts_only():
    """Seen from above, a plane fixes the camera's height and its two tilts; a turn about the plane's normal
    and the two slides along it move no point off it (issue 26: ICP's figure there was no measurement). A
    corner of three planes fixes all six."""
    from calibration.verify import observable_motions

    rng = np.random.default_rng(0)
    p, n, c = _plane_seen_from_above(rng)
    seen = observable_motions(p, n)
    assert seen.observable.sum() == 3 and seen.information[:3].max() < 1e-12
    words = sorted(seen.unobserved())  # the two slides: any two axes across the plane's normal
    assert words[0] == "rotation about (0.00, 0.00, 1.00)" and len(words) == 3, words
    assert all(w.startswith("translation along (") and w.endswith(", 0.00)") for w in words[1:]), words
    # a yaw and a slide are projected out, a tilt and a lift kept, whatever their sizes
    yaw_slide = make_pose(Rotation.from_rotvec([0, 0, np.deg2rad(0.4)]).as_matrix(), [0.003, -0.002, 0.0])
    yaw_slide[:3, 3] += c - yaw_slide[:3, :3] @ c  # turned about the camera's centre: still a yaw and a slide
    kept = seen.project(yaw_slide)
    np.testing.assert_allclose(kept, np.eye(4), atol=1e-9)
    tilt_lift = make_pose(Rotation.from_rotvec([np.deg2rad(0.3), 0, 0]).as_matrix(), [0, 0, 0.002])
    tilt_lift[:3, 3] += c - tilt_lift[:3, :3] @ c  # the camera turned about its own centre, and lifted
    np.testing.assert_allclose(seen.project(tilt_lift, about=c), tilt_lift, atol=1e-9)
    # told about the plane's centre, the same motion is a tilt there plus a slide, which goes
    about_centre = seen.project(tilt_lift)
    np.testing.assert_allclose(about_centre[:3, :3], tilt_lift[:3, :3], atol=1e-9)
    assert abs(about_centre[1, 3] - tilt_lift[1, 3]) > 1e-3
    corner = rng.uniform(0, 0.3, (6000, 3))
    normals = np.zeros_like(corner)
    for k in range(3):
        corner[2000 * k : 2000 * (k + 1), k] = 0.0
        normals[2000 * k : 2000 * (k + 1), k] = 1.0
    assert observable_motions(corner, normals).observable.all()


@pytest.mark.slow
def test_the_clouds_figure_reads_the_true_wrist_calibration_as_true_at_720p(model):
    """At verify's own 1280x720, the whole-cloud ICP read 0.16 and 0.38 deg on the true calibrations at the
    first two board spots (issue 26: 0.18-0.23 deg against the 0.25 deg limit), all of it a turn about the
    optical axis of a wrist camera looking down at the table, which the table cannot fix. Only the directions
    the scene fixes are reported now, and the note names the rest."""
    from calibration.board import BoardConfig
    from calibration.procedure import start_above_board
    from calibration.twin_board import TableBoard, TwinBoardConfig
    from fp3.commands.calibrate import _board_spot
    from robot.sim import Twin, TwinConfig

    config = TwinConfig(width=1280, height=720)
    with Twin(config) as bare:
        spots = _board_spot(bare, BoardConfig())[:2]
    for (x, y), board in spots:
        placement = TableBoard(config=TwinBoardConfig(board=board), centre=(x, y))
        with Twin(config, edit_spec=placement.edit) as twin:
            mounts = twin.true_mounts()
            with twin.env() as env:
                target = start_above_board(
                    mounts[CameraRole.WRIST].T_parent_cam,
                    board_centre=[x, y, 0.0],
                    K=twin.cameras[1].K,
                    board=board,
                )
                move_to(env, target)
                obs = env.observe()
        report, _ = verify_observation(obs, model, stride=2, board=board)
        clouds = report.clouds
        assert clouds.rotation_deg < 0.05 and clouds.translation_mm < 0.5, ((x, y), clouds)
        assert "rotation about (0.00, 0.00, 1.00)" in clouds.note, clouds.note
        assert report.verdicts()[CameraRole.WRIST].passed


def test_verdicts_say_why_a_camera_is_not_verified():
    from calibration.verify import ExtrinsicCheck, GripperAgreement, VerifyReport

    g = GripperAgreement(100, 1.0, 2.0)
    good = ExtrinsicCheck("robot model", 5000, 0.2, 0.01)
    report = VerifyReport(
        {CameraRole.THIRD_PERSON: g, CameraRole.WRIST: g}, None, {CameraRole.THIRD_PERSON: good}
    )
    v = report.verdicts()
    assert v[CameraRole.THIRD_PERSON].passed and not v[CameraRole.WRIST].passed
    assert "not verified along the table plane" in v[CameraRole.WRIST].line()
    few = ExtrinsicCheck("robot model", 12, 0.2, 0.01)
    v = VerifyReport({CameraRole.THIRD_PERSON: g}, None, {CameraRole.THIRD_PERSON: few}).verdicts()
    assert (
        not v[CameraRole.THIRD_PERSON].passed
        and "12 of its cloud points lie on the robot" in v[CameraRole.THIRD_PERSON].line()
    )
    bad = ExtrinsicCheck("robot model", 5000, 3.0, 0.01)
    board = ExtrinsicCheck("board", 20, 0.1, 0.01)
    v = VerifyReport(
        {CameraRole.THIRD_PERSON: g, CameraRole.WRIST: g}, None, {CameraRole.THIRD_PERSON: bad}, board
    ).verdicts()
    assert (
        not v[CameraRole.THIRD_PERSON].passed
        and "limits 2.5 mm / 0.25 deg" in v[CameraRole.THIRD_PERSON].line()
    )
    assert not v[CameraRole.WRIST].passed and "which did not pass" in v[CameraRole.WRIST].line()
