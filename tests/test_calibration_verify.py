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
