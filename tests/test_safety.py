"""The safety layer clips and refuses as specified, and reports every intervention."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robot import Action, ConfigError, RobotState, SafetyConfig, SafetyLayer, panda
from robot.geometry import make_pose, rotation_angle
from robot.kinematics import IKConfig
from robot.panda import HOME_JOINT_POSITIONS, JOINT_LIMITS

R_DOWN = np.diag([1.0, -1.0, -1.0])


def state_at(p=(0.5, 0.0, 0.4), R=R_DOWN, gripper=0.0) -> RobotState:
    return RobotState(
        joint_positions=HOME_JOINT_POSITIONS.copy(),
        joint_velocities=np.zeros(7),
        T_base_flange=make_pose(R, p),
        gripper_position=gripper,
        timestamp_ns=0,
    )


def test_small_move_passes_unchanged():
    layer = SafetyLayer()
    target = make_pose(R_DOWN, [0.52, 0.01, 0.39])
    report = layer.filter(Action(target, 0.5), state_at())
    assert report.ok
    np.testing.assert_allclose(report.action.T_base_flange, target, atol=1e-12)
    assert report.action.gripper_position == 0.5


def test_translation_is_bounded_per_tick_along_the_same_direction():
    layer = SafetyLayer()
    state = state_at()
    target = make_pose(R_DOWN, [0.7, 0.2, 0.4])  # 28 cm away
    report = layer.filter(Action(target, 0.0), state)
    assert report.clipped == ("translation",)
    step = report.action.T_base_flange[:3, 3] - state.T_base_flange[:3, 3]
    assert np.linalg.norm(step) == pytest.approx(0.075)
    direction = (target[:3, 3] - state.T_base_flange[:3, 3]) / np.linalg.norm(
        target[:3, 3] - state.T_base_flange[:3, 3]
    )
    np.testing.assert_allclose(step / np.linalg.norm(step), direction, atol=1e-12)


def test_rotation_is_bounded_per_tick():
    layer = SafetyLayer()
    state = state_at()
    R_target = Rotation.from_euler("z", 0.6).as_matrix() @ R_DOWN
    report = layer.filter(Action(make_pose(R_target, [0.5, 0.0, 0.4]), 0.0), state)
    assert report.clipped == ("rotation",)
    R_sent = report.action.T_base_flange[:3, :3]
    assert rotation_angle(R_sent @ R_DOWN.T) == pytest.approx(0.15, abs=1e-9)
    # the clipped rotation is part of the way along the same axis
    assert rotation_angle(R_target @ R_sent.T) == pytest.approx(0.45, abs=1e-9)


def test_workspace_box_clips_the_target():
    cfg = SafetyConfig(max_translation_per_tick=10.0)
    layer = SafetyLayer(cfg)
    report = layer.filter(Action(make_pose(R_DOWN, [0.5, 0.0, -0.2]), 0.0), state_at())
    assert "workspace" in report.clipped
    assert report.action.T_base_flange[2, 3] == pytest.approx(cfg.workspace_min[2])


def test_gripper_is_clipped_to_unit_interval():
    report = SafetyLayer().filter(Action(make_pose(R_DOWN, [0.5, 0.0, 0.4]), 1.7), state_at())
    assert report.clipped == ("gripper",)
    assert report.action.gripper_position == 1.0


@pytest.mark.parametrize(
    "action, reason",
    [
        (Action(np.full((4, 4), np.nan), 0.0), "NaN"),
        (Action(make_pose(R_DOWN, [np.inf, 0, 0.4]), 0.0), "NaN or inf"),
        (Action(make_pose(R_DOWN, [0.5, 0, 0.4]), float("nan")), "gripper"),
        (Action(make_pose(2 * R_DOWN, [0.5, 0, 0.4]), 0.0), "rotation"),
        (Action(np.eye(3), 0.0), "shape"),
        ("go left", "not an Action"),
    ],
)
def test_malformed_targets_are_refused_and_the_pose_held(action, reason):
    layer = SafetyLayer()
    state = state_at(gripper=0.3)
    report = layer.filter(action, state)
    assert report.refused is not None and reason in report.refused
    np.testing.assert_array_equal(report.action.T_base_flange, state.T_base_flange)
    assert report.action.gripper_position == 0.3
    assert layer.n_refused == 1
    assert np.all(np.isfinite(report.action.T_base_flange))


def test_latched_stop_refuses_until_released():
    layer = SafetyLayer()
    state = state_at()
    good = Action(make_pose(R_DOWN, [0.51, 0.0, 0.4]), 0.0)
    layer.latch_stop("operator pressed stop")
    for _ in range(3):
        report = layer.filter(good, state)
        assert report.refused is not None and "operator pressed stop" in report.refused
        np.testing.assert_array_equal(report.action.T_base_flange, state.T_base_flange)
    layer.release_stop()
    assert layer.filter(good, state).ok


def test_joint_targets_are_kept_inside_the_limits_less_the_margin():
    layer = SafetyLayer(SafetyConfig(joint_limit_margin=0.3))
    lower, upper = JOINT_LIMITS
    q = upper + 0.5
    q_safe, clamped = layer.clamp_joint_targets(q)
    assert clamped
    np.testing.assert_allclose(q_safe, upper - 0.3)
    q_safe, _ = layer.clamp_joint_targets(lower - 0.5)
    np.testing.assert_allclose(q_safe, lower + 0.3)
    q_inside = (lower + upper) / 2
    q_same, clamped = layer.clamp_joint_targets(q_inside)
    assert not clamped
    np.testing.assert_array_equal(q_same, q_inside)
    with pytest.raises(ValueError):
        layer.clamp_joint_targets(np.full(7, np.nan))


def test_joint_limits_are_the_polymetis_hardware_files():
    """fairo polymetis/conf/robot_client/franka_hardware.yaml, limits.joint_pos_lower / joint_pos_upper (DROID's
    config/panda/franka_hardware.yaml has the same numbers); its safety_controller.margins.joint_pos is 0.2."""
    lower, upper = JOINT_LIMITS
    assert lower.tolist() == [-2.80, -1.66, -2.80, -2.97, -2.80, 0.08, -2.80]
    assert upper.tolist() == [2.80, 1.66, 2.80, -0.17, 2.80, 3.65, 2.80]
    assert panda.POLYMETIS_PUSHBACK_MARGIN == 0.2
    # Tighter than "datasheet less 0.1 rad" on joints 2, 4 and 6, by up to 2.8 mrad.
    d_lo, d_hi = panda.DATASHEET_JOINT_LIMITS
    tighter = np.maximum(lower - (d_lo + 0.1), (d_hi - 0.1) - upper)
    assert np.flatnonzero(tighter > 0).tolist() == [1, 3, 5]
    assert tighter.max() == pytest.approx(0.0028, abs=1e-9)


def test_default_joint_targets_stay_out_of_polymetis_pushback_zone():
    layer = SafetyLayer()
    lower, upper = JOINT_LIMITS
    q_hi, _ = layer.clamp_joint_targets(upper + 1.0)
    q_lo, _ = layer.clamp_joint_targets(lower - 1.0)
    assert np.all(q_hi < upper - panda.POLYMETIS_PUSHBACK_MARGIN) and np.all(
        q_lo > lower + panda.POLYMETIS_PUSHBACK_MARGIN
    )
    np.testing.assert_allclose(q_hi, upper - panda.JOINT_LIMIT_MARGIN)
    # The IK keeps the same limits by default.
    assert IKConfig().joint_limit_margin == SafetyConfig().joint_limit_margin == panda.JOINT_LIMIT_MARGIN


@pytest.mark.parametrize("margin", [0.1, 0.19, 0.5])
def test_a_margin_inside_the_pushback_zone_is_refused(margin):
    with pytest.raises(ConfigError, match="pushes back"):
        SafetyConfig(joint_limit_margin=margin)
    with pytest.raises(ConfigError, match="pushes back"):
        IKConfig(joint_limit_margin=margin)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(workspace_min=(1.0, 0.0, 0.0), workspace_max=(0.5, 1.0, 1.0)),
        dict(max_translation_per_tick=0.0),
        dict(max_rotation_per_tick=float("nan")),
        dict(joint_limit_margin=-0.1),
    ],
)
def test_bad_safety_configs_are_rejected(kwargs):
    with pytest.raises(ConfigError):
        SafetyConfig(**kwargs)


def test_repeated_clips_are_logged_once_per_second_and_all_counted(caplog):
    import logging

    layer = SafetyLayer()
    far = Action(make_pose(R_DOWN, [0.8, 0.3, 0.4]), 0.0)
    with caplog.at_level(logging.INFO, logger="robot.safety"):
        reports = [layer.filter(far, state_at()) for _ in range(50)]
    assert all(r.clipped == ("translation",) for r in reports)
    assert layer.n_clipped == 50
    assert len([r for r in caplog.records if "clipped" in r.getMessage()]) == 1


# The limits of the Polymetis server (issue 26) ----------------------------------------------------------


def test_polymetis_presets_are_the_servers_franka_hardware_files():
    """fairo polymetis/conf/robot_client/franka_hardware.yaml at 0a01a7fa: limits.cartesian_pos_lower/upper,
    limits.joint_vel, safety_controller.margins.cartesian_pos / joint_vel; DROID's config/panda/ file widens only
    the box (franka_panda_client.cpp's checkStateLimits checks O_T_EE against it)."""
    from robot.safety import DEFAULT_POLYMETIS_PRESET, DROID_LIMITS, FAIRO_LIMITS, POLYMETIS_PRESETS

    assert FAIRO_LIMITS.cartesian_pos_lower == (0.1, -0.4, -0.05)
    assert FAIRO_LIMITS.cartesian_pos_upper == (1.0, 0.4, 1.0)
    assert DROID_LIMITS.cartesian_pos_lower == (-1.0, -1.0, -1.0) and DROID_LIMITS.cartesian_pos_upper == (
        1,
        1,
        1,
    )
    for limits in (FAIRO_LIMITS, DROID_LIMITS):
        assert limits.joint_vel == (2.075, 2.075, 2.075, 2.075, 2.51, 2.51, 2.51)
        assert limits.cartesian_pos_margin == 0.05 and limits.joint_vel_margin == 0.5
        np.testing.assert_allclose(limits.pushback_joint_vel, [1.575] * 4 + [2.01] * 3)
    assert POLYMETIS_PRESETS == {"fairo": FAIRO_LIMITS, "droid": DROID_LIMITS}
    assert DEFAULT_POLYMETIS_PRESET == "fairo"


def test_the_workspace_is_narrowed_to_the_servers_pushback_box():
    from robot.safety import DROID_LIMITS, FAIRO_LIMITS

    narrowed = SafetyConfig().within_polymetis(FAIRO_LIMITS)
    assert narrowed.workspace_min == (0.15, -0.35, 0.12) and narrowed.workspace_max == (0.85, 0.35, 0.95)
    assert narrowed.polymetis is FAIRO_LIMITS
    assert SafetyConfig().within_polymetis(DROID_LIMITS).workspace_max == SafetyConfig().workspace_max
    # A target at y = 0.5 (inside our workspace) is clipped to the push-back box of fairo's file.
    report = SafetyLayer(narrowed).filter(
        Action(make_pose(R_DOWN, [0.5, 0.5, 0.4]), 0.0), state_at(p=(0.5, 0.33, 0.4))
    )
    assert report.clipped == ("workspace",) and report.action.T_base_flange[1, 3] == pytest.approx(0.35)
    # A layer given the limits without the narrowing still keeps to the box.
    report = SafetyLayer(SafetyConfig(polymetis=FAIRO_LIMITS)).filter(
        Action(make_pose(R_DOWN, [0.5, -0.5, 0.4]), 0.0), state_at(p=(0.5, -0.33, 0.4))
    )
    assert report.action.T_base_flange[1, 3] == pytest.approx(-0.35)
    with pytest.raises(ConfigError, match="outside the Polymetis server's Cartesian box"):
        SafetyConfig(workspace_min=(0.15, 0.4, 0.12)).within_polymetis(FAIRO_LIMITS)


def test_joint_step_bounds_follow_the_servers_velocity_limits():
    from robot.safety import FAIRO_LIMITS

    assert np.all(np.isinf(SafetyLayer().joint_step_bounds()))  # the twin: no server
    bounds = SafetyLayer(SafetyConfig(polymetis=FAIRO_LIMITS)).joint_step_bounds()
    np.testing.assert_allclose(bounds, [0.105] * 4 + [0.134] * 3)  # at 15 Hz; DROID's 0.2 rad is 3 rad/s
    bounds = SafetyLayer(SafetyConfig(polymetis=FAIRO_LIMITS, control_hz=30.0)).joint_step_bounds()
    np.testing.assert_allclose(bounds[0], 1.575 / 30)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(cartesian_pos_lower=(0.0, 0.0), cartesian_pos_upper=(1.0, 1.0, 1.0)),
        dict(cartesian_pos_lower=(0.0, 0.0, 0.0), cartesian_pos_upper=(0.08, 1.0, 1.0)),  # empty less margins
        dict(cartesian_pos_lower=(0, 0, 0), cartesian_pos_upper=(1, 1, 1), joint_vel=(2.0,) * 6),
        dict(cartesian_pos_lower=(0, 0, 0), cartesian_pos_upper=(1, 1, 1), joint_vel_margin=3.0),
    ],
)
def test_bad_polymetis_limits_are_rejected(kwargs):
    from robot.safety import PolymetisLimits

    with pytest.raises(ConfigError, match="safety.polymetis"):
        PolymetisLimits(**kwargs)
