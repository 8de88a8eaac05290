"""Browser teleop's agent side: gizmo goal, gripper slider, episode buttons, thread safety."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from robot.errors import ConfigError
from robot.geometry import make_pose, pose_error
from robot.types import Observation, RobotState
from teleop.browser import BrowserTeleop


def obs_at(T, g=0.0):
    return Observation(
        robot=RobotState(np.zeros(7), np.zeros(7), T.copy(), g, 0), frames={}, T_base_cam={}, timestamp_ns=0
    )


HOME = make_pose(R.from_euler("xyz", [np.pi, 0, 0]).as_matrix(), [0.5, 0.0, 0.4])


def test_holds_until_the_gizmo_moves():
    bt = BrowserTeleop()
    a = bt.act(obs_at(HOME))
    assert np.array_equal(a.T_base_flange, HOME) and not bt.movement_enabled
    assert np.array_equal(bt.gizmo_pose(), HOME)  # the viewer puts the gizmo on the flange
    assert bt.status_message == "drag the gizmo to move"


def test_moves_to_the_gizmo_within_droids_per_tick_limits():
    bt = BrowserTeleop()
    goal = make_pose(R.from_euler("xyz", [0.4, 0.3, -0.5]).as_matrix() @ HOME[:3, :3], [0.65, -0.2, 0.25])
    bt.set_target(goal)
    T = HOME.copy()
    for k in range(60):
        a = bt.act(obs_at(T))
        dp, dr = pose_error(a.T_base_flange, T)
        assert dp <= 0.075 + 1e-9 and dr <= 0.15 * np.sqrt(3) + 1e-9
        if k == 0:
            # far away: the full 7.5 cm step straight toward the goal (DROID's gain 5 saturates beyond 20 cm)
            assert dp == pytest.approx(0.075)
            direction = (goal[:3, 3] - HOME[:3, 3]) / np.linalg.norm(goal[:3, 3] - HOME[:3, 3])
            assert np.allclose((a.T_base_flange[:3, 3] - T[:3, 3]) / dp, direction)
        T = a.T_base_flange  # a perfect robot
    dp, dr = pose_error(T, goal)
    assert dp < 1e-4 and dr < 1e-3
    assert bt.movement_enabled


def test_clutch_off_holds_and_gripper_slider_is_rate_limited():
    bt = BrowserTeleop()
    bt.set_target(make_pose(HOME[:3, :3], [0.6, 0.1, 0.3]))
    T = bt.act(obs_at(HOME)).T_base_flange
    bt.set_enabled(False)
    held = [bt.act(obs_at(T)).T_base_flange for _ in range(3)]
    assert all(np.array_equal(h, T) for h in held) and not bt.movement_enabled
    bt.set_gripper(1.0)
    g = [bt.act(obs_at(T)).gripper_position for _ in range(6)]
    # DROID's gripper P-step: 0.25 * clip(3 * error, -1, 1) per tick, by hand
    assert g == pytest.approx([0.25, 0.5, 0.75, 0.9375, 0.984375, 0.99609375])
    bt.set_gripper(7.0)  # the slider cannot command past closed
    for _ in range(20):
        last = bt.act(obs_at(T)).gripper_position
    assert last == pytest.approx(1.0) and last <= 1.0


def test_episode_buttons_and_reset():
    bt = BrowserTeleop()
    assert bt.episode_end() is None
    bt.end_episode(True)
    bt.end_episode(False)  # the first press wins
    assert bt.episode_end() is True and not bt.discard_requested
    rev = bt.revision
    bt.reset()
    assert bt.episode_end() is None and bt.revision == rev + 1 and bt.gizmo_pose() is None
    bt.discard()
    assert bt.episode_end() is False and bt.discard_requested


def test_malformed_targets_are_refused():
    bt = BrowserTeleop()
    with pytest.raises(ConfigError):
        bt.set_target(np.full((4, 4), np.nan))
    bad = HOME.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(ConfigError):
        bt.set_target(bad)
    with pytest.raises(ConfigError):
        bt.set_gripper(float("nan"))


def test_viewer_threads_and_the_loop_can_share_it():
    bt = BrowserTeleop()
    stop = threading.Event()
    errors = []

    def drag():
        rng = np.random.default_rng(0)
        while not stop.is_set():
            try:
                bt.set_target(make_pose(HOME[:3, :3], HOME[:3, 3] + rng.uniform(-0.1, 0.1, 3)))
                bt.set_gripper(rng.uniform())
            except Exception as e:  # noqa: BLE001
                errors.append(e)

    th = threading.Thread(target=drag)
    th.start()
    try:
        T = HOME.copy()
        for _ in range(300):
            a = bt.act(obs_at(T))
            assert np.all(np.isfinite(a.T_base_flange)) and 0 <= a.gripper_position <= 1
            T = a.T_base_flange
    finally:
        stop.set()
        th.join()
    assert not errors


def test_reanchor_step_info_and_the_operators_label():
    bt = BrowserTeleop()
    goal = make_pose(HOME[:3, :3], [0.6, 0.1, 0.3])
    bt.set_target(goal)
    a = bt.act(obs_at(HOME))
    info = bt.step_info()
    assert np.array_equal(info["target_T_base_flange"], goal) and info["target_gripper_position"] is None
    assert bt.gripper_target() == 0.0  # no slider yet: the commanded (measured) gripper
    T = a.T_base_flange
    rev = bt.revision
    bt.reanchor()  # "gizmo to gripper": no goal, the gizmo goes back on the flange of the last tick
    assert bt.revision == rev + 1 and np.array_equal(bt.gizmo_pose(), HOME)
    held = bt.act(obs_at(T))
    assert np.array_equal(held.T_base_flange, T) and not bt.movement_enabled
    assert bt.step_info()["target_T_base_flange"] is None
    bt.set_gripper(0.6)
    assert bt.gripper_target() == pytest.approx(0.6)
    bt.set_enabled(False)
    assert bt.enabled is False
    bt.set_target(goal)
    bt.act(obs_at(T))
    assert bt.step_info()["target_T_base_flange"] is None  # clutch off: no goal steered toward
    assert not bt.labelled_by_operator
    bt.end_episode(True)
    assert bt.labelled_by_operator
    bt.reset()
    assert not bt.labelled_by_operator
