"""Panda FK/IK on the twin's MJCF, checked against Franka's published DH parameters and MuJoCo's own kinematics."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot import panda
from robot.assets import panda_xml_path
from robot.kinematics import IKConfig, PandaKinematics, default_kinematics

# Franka's modified (Craig) DH parameters of the Panda, from the FCI documentation: (a, d, alpha) per joint,
# then the flange: d = 0.107 along joint 7's z.
_DH = [
    (0, 0.333, 0),
    (0, 0, -np.pi / 2),
    (0, 0.316, np.pi / 2),
    (0.0825, 0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0, 0, np.pi / 2),
    (0.088, 0, np.pi / 2),
]


def _craig(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array(
        [[ct, -st, 0, a], [st * ca, ct * ca, -sa, -d * sa], [st * sa, ct * sa, ca, d * ca], [0, 0, 0, 1]]
    )


def dh_flange(q: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for (a, d, alpha), theta in zip(_DH, q):
        T = T @ _craig(a, d, alpha, theta)
    return T @ _craig(0, 0.107, 0, 0)


def _random_q(rng: np.random.Generator, inset: float = 0.2) -> np.ndarray:
    lo, hi = panda.JOINT_LIMITS
    return rng.uniform(lo + inset, hi - inset)


@pytest.fixture(scope="module")
def kin() -> PandaKinematics:
    return default_kinematics()


def test_forward_matches_franka_dh_parameters(kin: PandaKinematics) -> None:
    rng = np.random.default_rng(1)
    for q in [panda.HOME_JOINT_POSITIONS, np.zeros(7), *[_random_q(rng, 0.0) for _ in range(20)]]:
        np.testing.assert_allclose(kin.forward(q), dh_flange(q), atol=1e-6)
    # At q = 0 the flange is at x = 0.088, z = 0.333 + 0.316 + 0.384 - 0.107, pointing down.
    T0 = kin.forward(np.zeros(7))
    np.testing.assert_allclose(T0[:3, 3], [0.088, 0.0, 0.926], atol=1e-9)
    np.testing.assert_allclose(T0[:3, 2], [0, 0, -1], atol=1e-9)


def test_forward_matches_mujoco_on_the_full_model(kin: PandaKinematics) -> None:
    """The meshes removed for speed do not change the kinematic tree: MuJoCo on the full MJCF agrees."""
    model = mujoco.MjModel.from_xml_path(str(panda_xml_path()))
    data = mujoco.MjData(model)
    link7 = model.body("link7").id
    qadr = [model.joint(f"joint{i}").qposadr[0] for i in range(1, 8)]
    rng = np.random.default_rng(2)
    for _ in range(10):
        q = _random_q(rng, 0.0)
        data.qpos[qadr] = q
        mujoco.mj_kinematics(model, data)
        T = np.eye(4)
        T[:3, :3] = data.xmat[link7].reshape(3, 3)
        T[:3, 3] = data.xpos[link7] + T[:3, 2] * panda.FLANGE_OFFSET
        np.testing.assert_allclose(kin.forward(q), T, atol=1e-7)


def test_jacobian_matches_finite_differences(kin: PandaKinematics) -> None:
    rng = np.random.default_rng(3)
    q = _random_q(rng)
    J = kin.jacobian(q)
    eps = 1e-6
    T0 = dh_flange(q)
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = eps
        T1 = dh_flange(q + dq)
        v = (T1[:3, 3] - T0[:3, 3]) / eps
        w = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec() / eps
        np.testing.assert_allclose(J[:3, i], v, atol=1e-5)
        np.testing.assert_allclose(J[3:, i], w, atol=1e-5)


def test_ik_reaches_targets_checked_by_independent_fk(kin: PandaKinematics) -> None:
    rng = np.random.default_rng(4)
    lo, hi = panda.JOINT_LIMITS
    margin = kin.config.joint_limit_margin
    n_ok = 0
    for _ in range(15):
        q_true = _random_q(rng, margin + 0.2)  # 0.2 rad of room inside the limits the IK keeps
        target = dh_flange(q_true)
        result = kin.inverse(target, q_true + rng.normal(0.0, 0.05, 7))
        T = dh_flange(result.q)
        dp = np.linalg.norm(T[:3, 3] - target[:3, 3])
        dr = np.linalg.norm(Rotation.from_matrix(T[:3, :3] @ target[:3, :3].T).as_rotvec())
        assert np.all(result.q >= lo + margin - 1e-12) and np.all(result.q <= hi - margin + 1e-12)
        # Every solve lands within 1 mm / 0.01 rad; most also meet the 0.1 mm tolerance within 50 iterations
        # (the misses end at 0.11-0.12 mm, where the null-space pull and the step balance).
        assert dp < 1e-3 and dr < 1e-2
        assert abs(dp - result.position_error) < 1e-6
        n_ok += result.converged
    assert n_ok >= 12


def test_ik_small_step_from_home_is_one_control_tick(kin: PandaKinematics) -> None:
    """A DROID-sized step (7.5 cm, 0.15 rad) from home converges in a few iterations."""
    q = panda.HOME_JOINT_POSITIONS
    target = kin.forward(q)
    target[:3, 3] += [0.05, -0.04, 0.04]
    target[:3, :3] = Rotation.from_rotvec([0.1, -0.05, 0.1]).as_matrix() @ target[:3, :3]
    result = kin.inverse(target, q)
    assert result.converged and result.iterations <= 10
    np.testing.assert_allclose(dh_flange(result.q)[:3, 3], target[:3, 3], atol=1e-4)


def test_ik_keeps_joint_limits_for_an_unreachable_target(kin: PandaKinematics) -> None:
    target = kin.forward(panda.HOME_JOINT_POSITIONS)
    target[:3, 3] = [1.5, 0.0, 0.5]  # beyond the Panda's reach (about 0.855 m)
    result = kin.inverse(target, panda.HOME_JOINT_POSITIONS)
    assert not result.converged
    lo, hi = panda.JOINT_LIMITS
    m = kin.config.joint_limit_margin
    # The bounds are the Polymetis server's limits (not the datasheet's) less the margin.
    np.testing.assert_allclose(kin.q_min, lo + m)
    np.testing.assert_allclose(kin.q_max, hi - m)
    assert np.all(result.q >= lo + m - 1e-12) and np.all(result.q <= hi - m + 1e-12)
    # The best effort still moved towards the target.
    start = np.linalg.norm(kin.forward(panda.HOME_JOINT_POSITIONS)[:3, 3] - target[:3, 3])
    assert result.position_error < start - 0.2


def test_nullspace_pulls_the_elbow_home_without_moving_the_flange(kin: PandaKinematics) -> None:
    home = panda.HOME_JOINT_POSITIONS
    target = kin.forward(home)
    # Another posture with the same flange pose: move along the Jacobian's null space, then re-solve the pose
    # with no null-space pull.
    _, _, vt = np.linalg.svd(kin.jacobian(home))
    no_pull = PandaKinematics(IKConfig(nullspace_gain=0.0, position_tolerance=1e-6, rotation_tolerance=1e-5))
    q = no_pull.inverse(target, home + 0.4 * vt[-1]).q
    assert np.linalg.norm(q - home) > 0.2
    assert np.linalg.norm(dh_flange(q)[:3, 3] - target[:3, 3]) < 1e-5
    start = np.linalg.norm(q - home)
    for _ in range(30):  # successive control ticks holding the same target
        result = kin.inverse(target, q)
        q = result.q
        T = dh_flange(q)
        assert np.linalg.norm(T[:3, 3] - target[:3, 3]) < 2e-4
    assert np.linalg.norm(q - home) < 0.5 * start


def test_bad_inputs_are_refused(kin: PandaKinematics) -> None:
    with pytest.raises(ValueError, match="7 finite"):
        kin.forward(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        kin.inverse(np.full((4, 4), np.nan), panda.HOME_JOINT_POSITIONS)


def test_numpy_chain_equals_pytorch_kinematics_on_the_mjcf(kin: PandaKinematics) -> None:
    """The FK/Jacobian the IK uses (numpy, from the parsed chain) against pytorch-kinematics itself."""
    rng = np.random.default_rng(11)
    for _ in range(10):
        q = _random_q(rng, 0.0)
        np.testing.assert_allclose(kin.forward(q), kin.forward_torch(q), atol=1e-12)


def test_rotation_error_is_the_rotation_vector_at_every_angle() -> None:
    from robot.kinematics import _rotation_error

    rng = np.random.default_rng(5)
    R0 = Rotation.random(random_state=1).as_matrix()
    for angle in (0.0, 1e-8, 1e-4, 0.3, 2.0, np.pi - 1e-4, np.pi - 0.01):
        axis = rng.normal(size=3)
        rotvec = axis / np.linalg.norm(axis) * angle
        R = Rotation.from_rotvec(rotvec).as_matrix() @ R0
        np.testing.assert_allclose(_rotation_error(R, R0), rotvec, atol=1e-9)


def test_the_z_axis_chain_solves_as_the_general_rotation_did() -> None:
    """The written-out rotation about each joint's z (the Panda's MJCF) against the general Rodrigues rotation
    the chain used before: FK, Jacobian and the IK's solutions, iterations and errors at random targets."""
    fast = PandaKinematics()
    general = PandaKinematics()
    assert fast._z_axes
    general._z_axes = False
    rng = np.random.default_rng(5)
    for _ in range(150):
        q = _random_q(rng, 0.0)
        T_fast, J_fast = fast._fk_jacobian(q)
        T_gen, J_gen = general._fk_jacobian(q)
        np.testing.assert_allclose(T_fast, T_gen, rtol=0, atol=1e-14)
        np.testing.assert_allclose(J_fast, J_gen, rtol=0, atol=1e-14)
        # A target a tick away (a policy's step) and one far away (many iterations, limits, the best-so-far).
        near = fast.forward(q + rng.normal(0.0, 0.02, 7))
        far = fast.forward(_random_q(rng))
        for target in (near, far):
            a, b = fast.inverse(target, q), general.inverse(target, q)
            assert (a.iterations, a.converged) == (b.iterations, b.converged)
            # Converged: the same joints to 1e-13 here. A solve that runs all 50 iterations against the joint
            # limits without converging amplifies the last-digit differences (7.7e-7 rad at most here, the
            # float32 the joints are sent in).
            np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9 if a.converged else 1e-5)
            assert abs(a.position_error - b.position_error) < (1e-9 if a.converged else 1e-6)
