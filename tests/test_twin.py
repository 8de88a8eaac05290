"""The MuJoCo twin: Cartesian control reaches targets, cameras agree with the scene's true geometry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from robot import Action, CameraRole
from robot.geometry import make_pose, pose_error
from robot.sim import CAMERA_NAMES, Twin, TwinConfig

R_DOWN = np.diag([1.0, -1.0, -1.0])

REACHABLE_TARGETS = [
    make_pose(R_DOWN, [0.45, 0.15, 0.30]),
    make_pose(Rotation.from_euler("z", 0.5).as_matrix() @ R_DOWN, [0.60, -0.20, 0.25]),
    make_pose(Rotation.from_euler("xy", [0.3, -0.2]).as_matrix() @ R_DOWN, [0.40, 0.0, 0.45]),
    make_pose(Rotation.from_euler("y", 0.4).as_matrix() @ R_DOWN, [0.55, 0.25, 0.20]),
]


@pytest.mark.parametrize("target_index", range(len(REACHABLE_TARGETS)))
def test_cartesian_control_reaches_target_within_2mm_1deg_in_2s(twin, target_index):
    target = REACHABLE_TARGETS[target_index]
    twin.reset()
    with twin.env(roles=()) as env:
        t0 = env.robot.state().timestamp_ns
        reached_at = None
        for _ in range(int(2.0 * 15)):
            env.step(Action(target, 0.0))
            state = env.robot.state()
            dp, dr = pose_error(state.T_base_flange, target)
            if dp < 0.002 and dr < np.deg2rad(1.0):
                reached_at = state.timestamp_ns
                break
    assert reached_at is not None, f"not reached after 2 s: {dp * 1000:.1f} mm, {np.rad2deg(dr):.2f} deg"
    assert (reached_at - t0) / 1e9 <= 2.0
    # the target stays held once reached
    with twin.env(roles=()) as env:
        for _ in range(15):
            env.step(Action(target, 0.0))
        dp, dr = pose_error(env.robot.state().T_base_flange, target)
    assert dp < 0.002 and dr < np.deg2rad(1.0)


def test_twin_servos_and_ik_use_the_real_servers_joint_limits(twin):
    """The twin's position servos clip where the Polymetis server does, and its IK keeps the safety margin."""
    from robot import panda

    lower, upper = panda.JOINT_LIMITS
    ranges = twin.model.actuator_ctrlrange[twin.world.arm_act]
    np.testing.assert_allclose(ranges[:, 0], lower)
    np.testing.assert_allclose(ranges[:, 1], upper)
    np.testing.assert_allclose(twin.robot.ik.q_max, upper - panda.JOINT_LIMIT_MARGIN)
    np.testing.assert_allclose(twin.robot.ik.q_min, lower + panda.JOINT_LIMIT_MARGIN)


def test_twin_ik_solutions_put_mujocos_flange_on_the_target(twin):
    """The IK (pytorch-kinematics on the MJCF) checked against MuJoCo's own forward kinematics."""
    import mujoco

    rng = np.random.default_rng(0)
    for _ in range(5):
        twin.reset()
        q_random = np.clip(
            rng.uniform(-0.5, 0.5, 7) + twin.world.q_arm, twin.robot.ik.q_min, twin.robot.ik.q_max
        )
        twin.reset(q_random)
        T_target = twin.world.T_base_flange()  # MuJoCo's flange pose at q_random
        twin.reset()
        result = twin.robot.ik.inverse(T_target, twin.world.q_arm)
        assert result.converged
        twin.world.data.qpos[twin.world.arm_qadr] = result.q
        mujoco.mj_kinematics(twin.model, twin.world.data)
        dp, dr = pose_error(twin.world.T_base_flange(), T_target)
        assert dp < 2e-4 and dr < 2e-3


def _backproject(depth: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """An independent pinhole back-projection (OpenCV convention) of the masked pixels to the base frame."""
    v, u = np.nonzero(mask & np.isfinite(depth))
    z = depth[v, u].astype(np.float64)
    p_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    return p_cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]


def _look_at_ball_pose(twin: Twin) -> None:
    """Move the arm so the wrist camera sees the ball near the image centre and the table around it."""
    ball = twin.data.body("ball").xpos.copy()
    target = make_pose(R_DOWN, [ball[0] - 0.12, ball[1] + 0.04, 0.38])
    result = twin.robot.ik.inverse(target, twin.world.q_arm)
    twin.reset(result.q)


@pytest.mark.parametrize("role", [CameraRole.THIRD_PERSON, CameraRole.WRIST])
def test_known_points_backproject_to_within_5mm(role):
    """Pixels that see the ball lie on the ball's true sphere; pixels that see the table lie on z = 0.

    The mask comes from segmentation (which knows nothing of K or the pose), the geometry from the
    simulator's true state; a wrong K or a wrong camera pose moves the points off both surfaces.
    """
    with Twin(TwinConfig()) as twin:
        _look_at_ball_pose(twin)
        with twin.env() as env:
            obs = env.observe()
        frame = obs.frames[role]
        T = obs.T_base_cam[role]
        np.testing.assert_allclose(T, twin.true_T_base_cam(role), atol=1e-9)
        seg = twin.world.render_segmentation(CAMERA_NAMES[role], frame.width, frame.height)
        ball_geom = twin.model.geom("ball").id
        table_geom = twin.model.geom("table").id
        center = twin.data.body("ball").xpos.copy()
        radius = twin.config.ball_radius

        def sphere_residual(K, T_base_cam):
            pts = _backproject(frame.depth, K, T_base_cam, seg == ball_geom)
            return np.abs(np.linalg.norm(pts - center, axis=1) - radius), len(pts)

        def fitted_center_error(K, T_base_cam):
            """Distance from the true centre of the sphere of known radius fitted to the ball's points."""
            pts = _backproject(frame.depth, K, T_base_cam, seg == ball_geom)
            start = pts.mean(axis=0) + radius * (pts.mean(axis=0) - T_base_cam[:3, 3]) / np.linalg.norm(
                pts.mean(axis=0) - T_base_cam[:3, 3]
            )
            fit = least_squares(lambda c: np.linalg.norm(pts - c, axis=1) - radius, start)
            return float(np.linalg.norm(fit.x - center))

        def table_residual(K, T_base_cam):
            return np.abs(_backproject(frame.depth, K, T_base_cam, seg == table_geom)[:, 2])

        def worst_p95(K, T_base_cam):
            return max(fitted_center_error(K, T_base_cam), np.percentile(table_residual(K, T_base_cam), 95))

        res, n_ball = sphere_residual(frame.K, T)
        assert n_ball >= 15, f"the {role.value} camera sees only {n_ball} ball pixels"
        assert np.percentile(res, 95) < 0.005
        assert fitted_center_error(frame.K, T) < 0.005
        table_res = table_residual(frame.K, T)
        assert len(table_res) > 1000 and np.percentile(table_res, 95) < 0.005

        # The same check fails with a slightly wrong K or pose, so it would catch such a mistake.
        for focal_scale in (1.1, 0.9, frame.width / frame.height):  # the last: fovy taken as fovx
            K_bad = frame.K.copy()
            K_bad[0, 0] *= focal_scale
            K_bad[1, 1] *= focal_scale
            assert worst_p95(K_bad, T) > 0.005
        K_shifted = frame.K.copy()
        K_shifted[0, 2] += 3.0
        assert worst_p95(K_shifted, T) > 0.005
        T_bad = T.copy()
        T_bad[:3, :3] = Rotation.from_euler("x", 2.0, degrees=True).as_matrix() @ T[:3, :3]
        assert worst_p95(frame.K, T_bad) > 0.005
        T_moved = T.copy()
        T_moved[:3, 3] += [0.0, 0.01, 0.0]
        assert worst_p95(frame.K, T_moved) > 0.005
        T_flipped = T @ np.diag([1.0, -1.0, -1.0, 1.0])  # MuJoCo's camera axes instead of OpenCV's
        assert worst_p95(frame.K, T_flipped) > 0.005


def test_observation_shapes_dtypes_and_timestamps(twin):
    twin.reset()
    with twin.env() as env:
        obs0 = env.observe()
        env.step(Action.hold(obs0.robot))
        obs1 = env.observe()
    assert set(obs0.frames) == {CameraRole.THIRD_PERSON, CameraRole.WRIST}
    for frame in obs0.frames.values():
        assert frame.rgb.shape == (180, 320, 3) and frame.rgb.dtype == np.uint8
        assert frame.depth.shape == (180, 320) and frame.depth.dtype == np.float32
        assert frame.K.shape == (3, 3)
        finite = frame.depth[np.isfinite(frame.depth)]
        assert finite.size > 0.5 * frame.depth.size and finite.min() > 0
    assert obs0.robot.joint_positions.shape == (7,) and obs0.robot.T_base_flange.shape == (4, 4)
    assert 0.0 <= obs0.robot.gripper_position <= 1.0
    # sim time advances by exactly one control period per step, for the robot and the cameras
    period_ns = 1e9 / 15
    assert obs1.robot.timestamp_ns - obs0.robot.timestamp_ns == pytest.approx(period_ns, abs=3e6)
    for role in obs1.frames:
        assert obs1.frames[role].timestamp_ns == obs1.robot.timestamp_ns
    # the wrist camera moves with the flange, the third-person camera does not
    np.testing.assert_allclose(
        obs1.T_base_cam[CameraRole.WRIST], obs1.robot.T_base_flange @ twin.true_T_flange_cam(), atol=1e-9
    )


def test_gripper_closes_and_opens(twin):
    twin.reset()
    with twin.env(roles=()) as env:
        hold = env.robot.state().T_base_flange
        for _ in range(15):
            env.step(Action(hold, 1.0))
        closed = env.robot.state().gripper_position
        for _ in range(15):
            env.step(Action(hold, 0.0))
        opened = env.robot.state().gripper_position
    assert closed > 0.9 and opened < 0.05


def test_home_returns_to_droid_reset_pose(twin):
    from robot.panda import HOME_JOINT_POSITIONS

    twin.reset(HOME_JOINT_POSITIONS + 0.3)
    with twin.env(roles=()) as env:
        env.reset()
        np.testing.assert_allclose(env.robot.state().joint_positions, HOME_JOINT_POSITIONS, atol=5e-3)


def test_depth_noise_adds_holes_and_keeps_most_pixels():
    from robot.sim import DepthNoiseConfig

    with Twin(TwinConfig(depth_noise=DepthNoiseConfig(), seed=3)) as noisy, Twin() as clean:
        with noisy.env() as env_n, clean.env() as env_c:
            dn = env_n.observe().frames[CameraRole.THIRD_PERSON].depth
            dc = env_c.observe().frames[CameraRole.THIRD_PERSON].depth
    both = np.isfinite(dn) & np.isfinite(dc)
    assert np.isnan(dn).sum() > np.isnan(dc).sum()
    assert both.sum() > 0.5 * np.isfinite(dc).sum()
    assert np.median(np.abs(dn[both] - dc[both])) < 0.02


def test_simplified_visual_meshes_keep_dynamics_and_shape():
    import mujoco

    from robot.sim.scene import SceneConfig, build_spec

    full = build_spec(SceneConfig(visual_mesh_cell=None)).compile()
    light = build_spec(SceneConfig(visual_mesh_cell=0.004)).compile()
    assert light.mesh_facenum.sum() < 0.5 * full.mesh_facenum.sum()
    np.testing.assert_allclose(light.body_mass, full.body_mass)
    np.testing.assert_allclose(light.body_inertia, full.body_inertia)
    d_full, d_light = mujoco.MjData(full), mujoco.MjData(light)
    for m, d in ((full, d_full), (light, d_light)):
        mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d_light.qM, d_full.qM)

    def world_bounds(m, d, g):
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid] : m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        w = v @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        return np.concatenate([w.min(0), w.max(0)])

    for g in range(full.ngeom):
        if full.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and full.geom_group[g] == 2:
            np.testing.assert_allclose(
                world_bounds(light, d_light, g), world_bounds(full, d_full, g), atol=0.004
            )


@pytest.mark.slow
def test_torch_compile_stack_imports_after_a_render():
    """Regression: triton segfaulted on import after Mesa's llvmpipe had loaded the system LLVM."""
    import subprocess
    import sys

    code = (
        "from robot.sim import Twin\n"
        "t = Twin(); t.world.render('wrist', 64, 36)\n"
        "import torch._dynamo, torchvision.ops\n"
        "t.close(); print('imported')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "imported" in proc.stdout, proc.stderr[-2000:]
