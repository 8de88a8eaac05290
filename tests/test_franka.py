"""The Polymetis Franka driver against the fake ``polymetis`` (tests/fakes/polymetis.py)."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from fakes.fixtures import fake_polymetis, fake_zed, loopback_only, no_sdks  # noqa: F401 - fixtures
from scipy.spatial.transform import Rotation
from test_kinematics import dh_flange

from robot import Action, MissingDependencyError, RobotFaultError, panda
from robot.errors import ConfigError
from robot.franka import FrankaConfig, FrankaRobot, gripper_position_from_width, gripper_width_from_position
from robot.kinematics import default_kinematics
from robot.safety import SafetyConfig

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def servers(fake_polymetis):  # noqa: ANN001, F811
    robot = fake_polymetis.register(fake_polymetis.FakeRobotServer(host="127.0.0.1", port=50051))
    gripper = fake_polymetis.register(fake_polymetis.FakeGripperServer(host="127.0.0.1", port=50052))
    return robot, gripper


def _robot(**overrides) -> FrankaRobot:  # noqa: ANN003
    """The driver with its command I/O on the calling thread (each command has reached the fake server when
    ``command()`` returns); the sender thread, the default, has its own tests below."""
    overrides.setdefault("send_in_thread", False)
    return FrankaRobot(FrankaConfig(host="127.0.0.1", **overrides), kinematics=default_kinematics())


def _moves(server) -> list[tuple[str, object]]:  # noqa: ANN001
    return [c for c in server.commands if c[0] != "start_joint_impedance"]


# Unit conversions ----------------------------------------------------------------------------------


def test_gripper_width_conversion_by_hand() -> None:
    assert gripper_position_from_width(0.085, 0.085) == 0.0  # open
    assert gripper_position_from_width(0.0, 0.085) == 1.0  # closed
    assert gripper_position_from_width(0.0625, 0.085) == pytest.approx(1 - 0.0625 / 0.085)
    assert gripper_position_from_width(0.09, 0.085) == 0.0  # clipped
    assert gripper_width_from_position(0.25, 0.085) == pytest.approx(0.06375)
    assert gripper_width_from_position(1.5, 0.085) == 0.0
    with pytest.raises(ValueError):
        gripper_position_from_width(0.01, 0.0)


# Connecting, state, commands -------------------------------------------------------------------------


def test_connect_starts_one_joint_impedance_controller_with_the_configured_gains(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    kq = (60.0, 50.0, 60.0, 40.0, 30.0, 20.0, 10.0)
    with _robot(Kq=kq, adaptive_impedance=False) as robot:
        for _ in range(3):
            robot.command(Action.hold(robot.state()))
    starts = [c for c in robot_server.commands if c[0] == "start_joint_impedance"]
    assert len(starts) == 1
    gains = starts[0][1]
    assert isinstance(gains["Kq"], torch.Tensor) and gains["Kq"].tolist() == list(kq)
    assert gains["Kqd"].tolist() == [4, 6, 5, 5, 3, 2, 1] and gains["adaptive"] is False
    # Disconnecting hands the arm back to the server's default (holding) controller.
    assert robot_server.commands[-1][0] == "terminate_current_policy"


def test_state_has_fk_flange_and_gripper_from_server_width(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    q = np.array([0.1, -0.5, 0.2, -2.2, 0.1, 1.9, 0.3])
    robot_server.q = q.copy()
    gripper_server.width = 0.085 * 0.25
    with _robot() as robot:
        state = robot.state()
    np.testing.assert_allclose(state.joint_positions, q)
    np.testing.assert_allclose(state.T_base_flange, dh_flange(q), atol=1e-6)
    assert state.gripper_position == pytest.approx(0.75)
    assert robot.max_width == 0.085


def test_cartesian_target_becomes_joint_targets_that_reach_it(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    with _robot() as robot:
        state = robot.state()
        target = state.T_base_flange.copy()
        # small enough for one tick under the server's joint velocity limits (0.105 rad per tick on joints 1-4)
        target[:3, 3] += [0.02, 0.015, -0.015]
        target[:3, :3] = Rotation.from_rotvec([0.0, 0.04, -0.025]).as_matrix() @ target[:3, :3]
        report = robot.command(Action(T_base_flange=target, gripper_position=0.0))
        assert report.ok
    sent = [c[1] for c in robot_server.commands if c[0] == "update_desired_joint_positions"]
    assert len(sent) == 1
    T = dh_flange(sent[0])  # Franka's DH parameters: independent of the driver's model
    assert np.linalg.norm(T[:3, 3] - target[:3, 3]) < 1e-3  # float32 on the wire
    assert np.linalg.norm(Rotation.from_matrix(T[:3, :3] @ target[:3, :3].T).as_rotvec()) < 1e-3


def test_safety_filters_before_anything_is_sent(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    safety = SafetyConfig()
    with FrankaRobot(
        FrankaConfig(host="127.0.0.1", send_in_thread=False), safety=safety, kinematics=default_kinematics()
    ) as robot:
        state = robot.state()
        p0 = state.T_base_flange[:3, 3].copy()
        far = state.T_base_flange.copy()
        far[:3, 3] = [2.0, 1.0, -0.5]  # far outside the workspace and the per-tick bound
        report = robot.command(Action(T_base_flange=far, gripper_position=0.0))
        assert "translation" in report.clipped
        nan = state.T_base_flange.copy()
        nan[0, 3] = np.nan
        refused = robot.command(Action(T_base_flange=nan, gripper_position=0.0))
        assert refused.refused is not None
    sent = [c[1] for c in robot_server.commands if c[0] == "update_desired_joint_positions"]
    assert len(sent) == 2
    p1 = dh_flange(sent[0])[:3, 3]
    assert np.linalg.norm(p1 - p0) <= safety.max_translation_per_tick + 1e-3
    assert np.all(p1 >= np.array(safety.workspace_min) - 1e-3) and np.all(
        p1 <= np.array(safety.workspace_max) + 1e-3
    )
    # The refused NaN target became "hold": the joints sent are the ones measured then.
    np.testing.assert_allclose(sent[1], sent[0], atol=1e-3)
    lo, hi = panda.JOINT_LIMITS
    for q in sent:
        assert np.all(q >= lo + safety.joint_limit_margin - 1e-6) and np.all(
            q <= hi - safety.joint_limit_margin + 1e-6
        )


def test_joint_targets_are_bounded_per_tick(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    with _robot(max_joint_delta_per_tick=0.01) as robot:
        state = robot.state()
        target = state.T_base_flange.copy()
        target[2, 3] += 0.07
        robot.command(Action(T_base_flange=target, gripper_position=0.0))
    sent = [c[1] for c in robot_server.commands if c[0] == "update_desired_joint_positions"][0]
    assert np.max(np.abs(sent - state.joint_positions)) <= 0.01 + 1e-6


def test_a_bounded_joint_step_keeps_the_direction_of_the_ik_step(servers) -> None:  # noqa: ANN001
    """DROID scales the whole joint step (RobotIKSolver.joint_velocity_to_delta); clipping each joint alone
    would bend the step towards the joints that happen to be small."""
    with _robot(max_joint_delta_per_tick=0.05) as robot:
        state = robot.state()
        target = state.T_base_flange.copy()
        target[:3, 3] += [0.06, -0.03, 0.05]
        q = robot.joint_targets(target, state)
        ik_step = robot.last_ik.q - state.joint_positions
    step = q - state.joint_positions
    assert np.max(np.abs(ik_step)) > 0.1  # the IK step is well over the bound ...
    assert np.max(np.abs(step)) == pytest.approx(0.05)  # ... so the largest joint moves exactly the bound
    np.testing.assert_allclose(step, ik_step * (0.05 / np.max(np.abs(ik_step))), atol=1e-12)
    small = np.abs(ik_step) < 0.05
    assert small.any()  # a joint under the bound on its own is scaled too (a per-joint clip would keep it)
    assert np.all(np.abs(step[small]) < np.abs(ik_step[small]))


def test_gripper_commands_map_to_width_and_repeats_are_not_resent(servers) -> None:  # noqa: ANN001
    _, gripper_server = servers
    with _robot(gripper_speed=0.07, gripper_force=0.2) as robot:
        for g in (0.0, 0.0, 0.004, 0.6, 0.6, 0.6, 1.0):
            robot.command(Action(T_base_flange=robot.state().T_base_flange, gripper_position=g))
        assert robot.state().gripper_position == pytest.approx(1.0)
    gotos = [c[1] for c in gripper_server.commands if c[0] == "goto"]
    assert [round(g["width"], 6) for g in gotos] == [0.085, round(0.085 * 0.4, 6), 0.0]
    assert all(g["speed"] == 0.07 and g["force"] == 0.2 and g["grasp"] is False for g in gotos)


def test_home_opens_gripper_moves_to_droid_reset_pose_and_restarts_the_controller(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot_server.q = np.array([0.3, 0.0, 0.0, -2.0, 0.0, 2.2, 0.5])
    gripper_server.width = 0.0
    with _robot() as robot:
        robot.home()
        state = robot.state()
    np.testing.assert_allclose(state.joint_positions, panda.HOME_JOINT_POSITIONS, atol=1e-6)
    assert state.gripper_position == 0.0
    names = [c[0] for c in robot_server.commands]
    i = names.index("move_to_joint_positions")
    assert names[i - 1] == "terminate_current_policy" and names[i + 1] == "start_joint_impedance"
    goal, time_to_go = robot_server.commands[i][1]
    np.testing.assert_allclose(goal, panda.HOME_JOINT_POSITIONS, atol=1e-6)
    # The largest joint move is joint 2's pi/5 rad, at 2.175/8 rad/s.
    assert time_to_go == pytest.approx(np.pi / 5 / (2.175 / 8), rel=1e-5)
    assert gripper_server.commands[0][0] == "goto" and gripper_server.commands[0][1]["width"] == 0.085


def test_read_only_starts_no_controller_and_refuses_commands(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    robot = FrankaRobot(
        FrankaConfig(host="127.0.0.1", send_in_thread=False), read_only=True, kinematics=default_kinematics()
    )
    with robot:
        state = robot.state()
        with pytest.raises(RobotFaultError, match="read-only"):
            robot.command(Action.hold(state))
        with pytest.raises(RobotFaultError, match="read-only"):
            robot.home()
    assert robot_server.commands == []


# Faults ---------------------------------------------------------------------------------------------


def test_refused_connection_names_host_port_and_what_to_check(fake_polymetis) -> None:  # noqa: ANN001, F811
    robot = _robot(port=50071)
    with pytest.raises(RobotFaultError) as info:
        robot.connect()
    message = str(info.value)
    assert "127.0.0.1:50071" in message and "launch_robot.py" in message and "Connection refused" in message
    assert not robot.is_connected


def test_absent_gripper_server_is_a_clear_error_and_nothing_is_sent(fake_polymetis) -> None:  # noqa: ANN001, F811
    robot_server = fake_polymetis.register(fake_polymetis.FakeRobotServer())
    robot = _robot()
    with pytest.raises(RobotFaultError) as info:
        robot.connect()
    assert "127.0.0.1:50052" in str(info.value) and "launch_gripper.py" in str(info.value)
    assert robot_server.commands == []


def test_gripper_server_with_a_gripper_of_no_stroke_is_refused(fake_polymetis) -> None:  # noqa: ANN001, F811
    fake_polymetis.register(fake_polymetis.FakeRobotServer())
    fake_polymetis.register(fake_polymetis.FakeGripperServer(max_width=0.0))
    with pytest.raises(RobotFaultError, match="max_width 0.0 m"):
        _robot().connect()


def test_version_mismatch_is_refused(fake_polymetis) -> None:  # noqa: ANN001, F811
    fake_polymetis.register(fake_polymetis.FakeRobotServer(version="0.1.0"))
    fake_polymetis.register(fake_polymetis.FakeGripperServer())
    with pytest.raises(RobotFaultError, match="polymetis version"):
        _robot().connect()


def _tighten_rpc_timeout(robot: FrankaRobot, seconds: float) -> None:
    """From now on a call unanswered after ``seconds`` is a fault. For the call a test hangs: the calls before
    it (connecting, a first state) keep the default timeout, which a loaded machine cannot run out on a fake
    server that answers at once, where a short one can (one answer 0.3 s late fails ``connect``)."""
    robot.config = dataclasses.replace(robot.config, rpc_timeout_s=seconds)


def _run_until_fault(robot: FrankaRobot, ticks: int = 20) -> RobotFaultError:
    for _ in range(ticks):
        try:
            state = robot.state()
            target = state.T_base_flange.copy()
            target[1, 3] += 0.01
            robot.command(Action(T_base_flange=target, gripper_position=0.0))
        except RobotFaultError as exc:
            return exc
    raise AssertionError("no fault")


def _assert_dead_and_silent(robot: FrankaRobot, *servers) -> None:  # noqa: ANN002
    """After a fault nothing reaches any server: not commands, not even state reads."""
    before = [(len(s.calls), len(s.commands)) for s in servers]
    for call in (
        robot.state,
        lambda: robot.command(Action(T_base_flange=np.eye(4), gripper_position=0.0)),
        robot.home,
    ):
        with pytest.raises(RobotFaultError, match="sends nothing|stop is latched"):
            call()
    robot.stop("operator")
    robot.disconnect()
    assert [(len(s.calls), len(s.commands)) for s in servers] == before
    assert robot.safety.stopped


def test_killing_the_robot_server_mid_episode(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = _robot()
    robot.connect()
    for _ in range(5):
        robot.command(Action(T_base_flange=robot.state().T_base_flange, gripper_position=0.0))
    sent_before = len(_moves(robot_server))
    robot_server.kill()
    error = _run_until_fault(robot)
    message = str(error)
    assert "127.0.0.1:50051" in message and "stopped sending" in message and "Desk" in message
    assert len(_moves(robot_server)) == sent_before
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_controller_that_died_is_reported_and_nothing_more_is_sent(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = _robot()
    robot.connect()
    robot.command(Action(T_base_flange=robot.state().T_base_flange, gripper_position=0.0))
    sent_before = len(_moves(robot_server))
    robot_server.stop_controller()  # a reflex: the server answers but the policy is gone
    error = _run_until_fault(robot)
    assert "no longer running" in str(error) and "127.0.0.1:50051" in str(error)
    assert len(_moves(robot_server)) == sent_before
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_controller_death_is_caught_even_without_the_per_tick_check(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = _robot(check_controller_every_tick=False)
    robot.connect()
    robot_server.stop_controller()
    error = _run_until_fault(robot)  # the server rejects the update
    assert "127.0.0.1:50051" in str(error) and "no controller running" in str(error)
    assert "no longer running" in str(error) and "lost" not in str(error)
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_server_raising_mid_run(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = _robot()
    robot.connect()
    robot_server.fail_after(7)
    _run_until_fault(robot)
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_a_server_that_stops_answering_is_a_fault_not_a_hang(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = _robot()
    robot.connect()
    _tighten_rpc_timeout(robot, 0.2)
    robot_server.hang()
    t = time.monotonic()
    error = _run_until_fault(robot)
    assert time.monotonic() - t < 2.0
    assert "127.0.0.1:50051" in str(error) and "no answer within 0.2 s" in str(error)
    robot_server.unhang()
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_gripper_server_dying_mid_run(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = _robot()
    robot.connect()
    gripper_server.kill()
    error = _run_until_fault(robot)
    assert "127.0.0.1:50052" in str(error) and "launch_gripper.py" in str(error)
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_reconnecting_after_a_fault_works_again(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    robot = _robot()
    robot.connect()
    robot_server.stop_controller()
    _run_until_fault(robot)
    robot.disconnect()
    robot.release_stop()
    robot.connect()
    robot.command(Action(T_base_flange=robot.state().T_base_flange, gripper_position=0.0))
    assert robot.fault is None and robot_server.policy is not None
    robot.disconnect()


def test_units_and_defaults_as_the_sdks_have_them(fake_polymetis) -> None:  # noqa: ANN001, F811
    """Robotiq force is percent of its register range (robotiq_2f_gripper.py: int(255 * force / 100)); the
    homing default is RobotInterface's time_to_go_default (1 s); update errors are bare RpcErrors."""
    assert FrankaConfig(host="127.0.0.1").gripper_force == 0.1
    assert int(255.0 / 100.0 * 0.1) == 0  # DROID's 0.1: register 0, the minimum force
    with pytest.raises(ConfigError, match="percent"):
        FrankaConfig(host="127.0.0.1", gripper_force=150.0)
    assert FrankaConfig(host="127.0.0.1").home_min_time_s == 1.0
    fake_polymetis.register(fake_polymetis.FakeRobotServer())
    client = fake_polymetis.RobotInterface(ip_address="127.0.0.1")
    assert client.time_to_go_default == 1.0
    with pytest.raises(fake_polymetis.RpcError) as info:
        client.update_desired_joint_positions(torch.zeros(7))  # no controller running
    assert not hasattr(info.value, "details") and "no controller running" in str(info.value)


def test_a_parameter_that_torchscript_cannot_script_fails_as_on_the_robot(fake_polymetis) -> None:  # noqa: ANN001, F811
    fake_polymetis.register(fake_polymetis.FakeRobotServer())
    client = fake_polymetis.RobotInterface(ip_address="127.0.0.1")
    client.start_joint_impedance()
    with pytest.raises(Exception) as info:  # torch.jit.script's own error: a list is not a Dict[str, Tensor]
        client.update_desired_joint_positions([0.0] * 7)  # type: ignore[arg-type]
    assert not isinstance(info.value, fake_polymetis.RpcError)
    client.update_desired_joint_positions(torch.zeros(7))
    assert fake_polymetis._SERVERS[("127.0.0.1", 50051)].loaded_blobs == 1


# Liveness on a shared fake clock: a dead Robotiq client, reflexes ----------------------------------------

TICK_S = 1 / 15


@pytest.fixture
def clocked(fake_polymetis):  # noqa: ANN001, ANN201, F811
    """Servers and driver on one FakeClock: time moves only when the test moves it."""
    from fakes.clock import FakeClock

    clock = FakeClock()
    robot_server = fake_polymetis.register(fake_polymetis.FakeRobotServer(clock=clock))
    gripper_server = fake_polymetis.register(fake_polymetis.FakeGripperServer(clock=clock))

    def make(**overrides) -> FrankaRobot:  # noqa: ANN003
        overrides.setdefault("send_in_thread", False)
        return FrankaRobot(
            FrankaConfig(host="127.0.0.1", **overrides),
            kinematics=default_kinematics(),
            clock=clock,
            sleep=clock.sleep,
        )

    return clock, robot_server, gripper_server, make


def _tick(robot: FrankaRobot, clock, gripper: float = 0.0) -> None:  # noqa: ANN001
    clock.advance(TICK_S)
    target = robot.state().T_base_flange.copy()
    target[1, 3] += 0.002
    robot.command(Action(T_base_flange=target, gripper_position=gripper))


def _ticks_until_fault(
    robot: FrankaRobot, clock, n: int, gripper: float = 0.0
) -> tuple[int, RobotFaultError]:  # noqa: ANN001
    for i in range(1, n + 1):
        try:
            _tick(robot, clock, gripper)
        except RobotFaultError as exc:
            return i, exc
    raise AssertionError(f"no fault in {n} ticks")


def test_a_live_gripper_on_a_moving_clock_is_no_fault(clocked) -> None:  # noqa: ANN001
    clock, _, gripper_server, make = clocked
    gripper_server.object_width = 0.03
    with make() as robot:
        for i in range(60):  # 4 s, closing on an object half-way: stopped fingers that hold it are fine
            _tick(robot, clock, gripper=0.0 if i < 20 else 1.0)
        assert robot.state().gripper_position == pytest.approx(1 - 0.03 / 0.085)


def test_a_dead_robotiq_client_is_noticed(clocked) -> None:  # noqa: ANN001
    """The gripper server answers from its cache and takes commands after its client died (gripper_server.py)."""
    clock, robot_server, gripper_server, make = clocked
    robot = make(gripper_stale_s=0.5)
    robot.connect()
    for _ in range(5):
        _tick(robot, clock)
    gripper_server.kill_client()
    n, error = _ticks_until_fault(robot, clock, 20, gripper=1.0)
    assert n == 8  # the first tick at which the cached stamp is >= 0.5 s old (8/15 s)
    message = str(error)
    assert "Robotiq client" in message and "127.0.0.1:50052" in message and "has not updated" in message
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_a_transient_modbus_miss_is_tolerated_and_a_persistent_one_is_a_fault(clocked) -> None:  # noqa: ANN001
    """robotiq_gripper_client.py sets error_code 1 for one cycle (of its 60 Hz) whose Modbus read failed, and
    reports the last width it read: one such state is a warning; every state saying so for read_error_s is not."""
    clock, robot_server, gripper_server, make = clocked
    robot = make()
    robot.connect()
    _tick(robot, clock)
    gripper_server.fail_reads(cycles=1)  # the next client cycle's read fails, then reads work again
    for _ in range(20):
        _tick(robot, clock)
    assert robot.fault is None and robot.gripper_read_errors == 1
    gripper_server.fail_reads()  # from now on every read fails
    n, error = _ticks_until_fault(robot, clock, 20)
    # Seen first at tick 1; 0.5 s later (7.5 ticks) is tick 9.
    assert n == 9 and "error_code 1" in str(error) and "Modbus" in str(error) and "0.53 s" in str(error)
    assert robot.config.gripper_read_error_s == 0.5
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_a_gripper_that_takes_commands_but_does_not_move_is_a_fault(clocked) -> None:  # noqa: ANN001
    clock, robot_server, gripper_server, make = clocked
    robot = make(gripper_stall_s=1.0)
    robot.connect()
    _tick(robot, clock, gripper=0.0)
    gripper_server.jam()
    n, error = _ticks_until_fault(robot, clock, 30, gripper=1.0)
    assert n == 16  # the close was sent at tick 1; 1 s later (15 ticks) the fingers have not moved
    assert "commanded to 0.0 mm" in str(error) and "85.0 mm" in str(error)
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_a_gripper_server_whose_client_never_reported_is_refused(clocked) -> None:  # noqa: ANN001
    _, _, gripper_server, make = clocked
    gripper_server.kill_client()  # before it ever pushed a state: the cache is empty
    with pytest.raises(RobotFaultError, match="never received a state from a Robotiq client"):
        make().connect()


def test_a_reflex_is_detected_one_tick_after_the_server_repeats_its_state(clocked) -> None:  # noqa: ANN001
    """franka_panda_client.cpp waits 1 s after a reflex; meanwhile the server repeats the last state and accepts
    (and ignores) updates (polymetis_server.cpp): the frozen state is the first sign."""
    clock, robot_server, gripper_server, make = clocked
    robot = make()
    robot.connect()
    for _ in range(3):
        _tick(robot, clock)
    clock.advance(0.03)  # between two ticks
    robot_server.reflex()
    n, error = _ticks_until_fault(robot, clock, 10)
    # Tick 1 reads the state of the reflex instant (new); tick 2 reads it again 1/15 s later: fault.
    assert n == 2
    assert robot_server.policy is not None  # the server still says "running": only the state told
    assert [c[0] for c in robot_server.commands].count("ignored_update") == 1
    assert "has not changed" in str(error) and "reflex" in str(error)
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_a_controller_ended_by_the_server_is_seen_within_a_tick_even_with_a_live_state(clocked) -> None:  # noqa: ANN001
    clock, robot_server, _, make = clocked
    robot = make()
    robot.connect()
    _tick(robot, clock)
    robot_server.stop_controller()
    n, error = _ticks_until_fault(robot, clock, 5)
    assert n == 1 and "no longer running" in str(error)


def test_reflex_restarts_as_droid_up_to_the_configured_count_per_episode(clocked, caplog) -> None:  # noqa: ANN001
    import logging

    clock, robot_server, _, make = clocked
    robot = make(reflex_restarts_per_episode=2)
    robot.connect()
    _tick(robot, clock)
    with caplog.at_level(logging.WARNING, logger="robot.franka"):
        for k in (1, 2):
            robot_server.reflex()
            t0 = clock.seconds
            for _ in range(3):
                _tick(robot, clock)
            # The driver waited for Polymetis's recovery (1 s) and started a new controller.
            assert clock.seconds - t0 >= 1.0 and robot_server.policy is not None
            assert len(robot.controller_restarts) == k
            sent = len([c for c in robot_server.commands if c[0] == "update_desired_joint_positions"])
            _tick(robot, clock)
            assert (
                len([c for c in robot_server.commands if c[0] == "update_desired_joint_positions"])
                == sent + 1
            )
    assert sum("restarted the impedance controller" in r.getMessage() for r in caplog.records) == 2
    assert "restart 2 of 2 this episode" in robot.controller_restarts[-1]
    starts = [c for c in robot_server.commands if c[0] == "start_joint_impedance"]
    assert len(starts) == 3
    robot_server.reflex()  # a third one in the same episode is a fault
    _, error = _ticks_until_fault(robot, clock, 5)
    assert "has not changed" in str(error)
    robot.disconnect()


def test_home_starts_a_new_episode_of_restarts(clocked) -> None:  # noqa: ANN001
    clock, robot_server, _, make = clocked
    robot = make(reflex_restarts_per_episode=1)
    robot.connect()
    robot_server.stop_controller()
    _tick(robot, clock)
    assert len(robot.controller_restarts) == 1
    robot.home()
    robot_server.stop_controller()
    _tick(robot, clock)
    assert len(robot.controller_restarts) == 2 and "restart 1 of 1" in robot.controller_restarts[-1]
    robot.disconnect()


def test_a_reflex_polymetis_cannot_recover_from_is_a_fault_after_the_timeout(clocked) -> None:  # noqa: ANN001
    clock, robot_server, gripper_server, make = clocked
    robot = make(reflex_restarts_per_episode=3, reflex_recovery_timeout_s=4.0)
    robot.connect()
    _tick(robot, clock)
    robot_server.reflex(recoverable=False)
    t0 = clock.seconds
    _, error = _ticks_until_fault(robot, clock, 5)
    assert 4.0 <= clock.seconds - t0 <= 4.5
    assert "did not recover within 4.0 s" in str(error)
    assert robot.controller_restarts == []
    _assert_dead_and_silent(robot, robot_server, gripper_server)


# The sender thread (the default): command I/O off the control thread ---------------------------------------


def test_the_sender_thread_sends_what_the_control_thread_computed(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = FrankaRobot(FrankaConfig(host="127.0.0.1"), kinematics=default_kinematics())
    assert robot.config.send_in_thread
    with robot:
        expected = []
        for k in range(5):
            state = robot.state()
            target = state.T_base_flange.copy()
            target[1, 3] += 0.01
            expected.append(robot.joint_targets(target, state))
            robot.command(Action(T_base_flange=target, gripper_position=0.2 * k))
            assert robot.wait_sent()
        sender = robot._sender
        assert sender is not None and sender.name == "franka-sender"
    sent = [c[1] for c in robot_server.commands if c[0] == "update_desired_joint_positions"]
    np.testing.assert_allclose(np.array(sent), np.array(expected), atol=1e-6)  # float32 on the wire
    assert len([c for c in gripper_server.commands if c[0] == "goto"]) == 5
    assert robot_server.loaded_blobs == 5  # each one a TorchScript archive the server loaded


def test_a_sender_that_falls_behind_sends_the_newest_target(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    with FrankaRobot(
        FrankaConfig(host="127.0.0.1", rpc_timeout_s=5.0), kinematics=default_kinematics()
    ) as robot:
        robot.command(Action.hold(robot.state()))
        assert robot.wait_sent()
        robot_server.hang()  # the sender's next call waits (state reads would too: post targets directly)
        base = np.array(robot_server.q)
        targets = [base + 0.001 * (i + 1) for i in range(3)]
        for q in targets:
            robot._post(q, 0.0)
        robot_server.unhang()
        assert robot.wait_sent()
    sent = [c[1] for c in robot_server.commands if c[0] == "update_desired_joint_positions"]
    assert robot.n_replaced >= 1
    np.testing.assert_allclose(sent[-1], targets[-1], atol=1e-6)
    assert not any(np.allclose(s, targets[1], atol=1e-7) for s in sent)  # replaced before it was sent


def test_a_fault_of_the_sender_is_raised_by_the_next_tick(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = FrankaRobot(FrankaConfig(host="127.0.0.1"), kinematics=default_kinematics())
    robot.connect()
    robot.command(Action.hold(robot.state()))
    assert robot.wait_sent()
    robot_server.stop_controller()  # the sender's per-tick check finds it
    robot.command(Action.hold(robot.state()))
    assert robot.wait_sent()
    with pytest.raises(RobotFaultError, match="no longer running"):
        robot.command(Action.hold(robot.state()))
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_connect_checks_that_this_torch_writes_torchscript_the_server_reads(servers, monkeypatch) -> None:  # noqa: ANN001
    from robot import _torchscript

    assert _torchscript.update_file_format() <= _torchscript.SERVER_MAX_FILE_FORMAT
    monkeypatch.setattr(_torchscript, "update_file_format", lambda: 11)
    with pytest.raises(RobotFaultError, match="file format 11.*libtorch 1.13"):
        _robot().connect()

    def no_script() -> int:
        raise RuntimeError("torch.jit.script is gone")

    monkeypatch.setattr(_torchscript, "update_file_format", no_script)
    with pytest.raises(RobotFaultError, match="cannot TorchScript-script"):
        _robot().connect()


def _archive(param_dict: dict) -> bytes:
    """What ``update_current_policy`` streams for ``param_dict``: a new container, scripted and saved."""
    import io

    from robot._torchscript import ParamDictContainer

    buffer = io.BytesIO()
    torch.jit.save(torch.jit.script(ParamDictContainer(param_dict)), buffer)
    return buffer.getvalue()


@pytest.mark.parametrize("in_thread", [False, True])
def test_updates_are_scripted_once_and_the_server_gets_the_clients_archive(
    servers,  # noqa: ANN001
    fake_polymetis,  # noqa: ANN001, F811
    monkeypatch,  # noqa: ANN001
    in_thread: bool,
) -> None:
    """``script_updates_once``: one ``torch.jit.script`` at connect, none per tick, and each update the same
    bytes, chunked as the client chunks them, as a freshly scripted container of the same parameters."""
    robot_server, _ = servers
    scripted = []
    real_script = torch.jit.script
    monkeypatch.setattr(
        torch.jit, "script", lambda obj, *a, **k: scripted.append(obj) or real_script(obj, *a, **k)
    )
    robot = _robot(send_in_thread=in_thread)
    with robot:
        at_connect = len(scripted)
        for k in range(4):
            target = robot.state().T_base_flange.copy()
            target[1, 3] += 0.005 * (k + 1)
            robot.command(Action(T_base_flange=target, gripper_position=0.0))
            robot.wait_sent()
        assert len(scripted) == at_connect  # not once more per update
    sent = [c[1] for c in robot_server.commands if c[0] == "update_desired_joint_positions"]
    assert len(sent) == 4 and len(robot_server.streamed_bytes) == 4
    for q, blob in zip(sent, robot_server.streamed_bytes):
        assert blob == _archive({"joint_pos_desired": torch.tensor(q, dtype=torch.float32)})
    # The client's own path (script per call) for comparison: the scripting is what the option saves.
    client = fake_polymetis.RobotInterface(ip_address="127.0.0.1")
    client.start_joint_impedance()
    before = len(scripted)
    client.update_desired_joint_positions(torch.zeros(7))
    assert len(scripted) == before + 1


def test_without_script_updates_once_or_a_client_without_the_stub_the_client_scripts_each_update(
    servers,  # noqa: ANN001
    fake_polymetis,  # noqa: ANN001, F811
    monkeypatch,  # noqa: ANN001
    caplog,  # noqa: ANN001
) -> None:
    import logging

    robot_server, _ = servers
    calls = []
    real = fake_polymetis.RobotInterface.update_desired_joint_positions
    monkeypatch.setattr(
        fake_polymetis.RobotInterface,
        "update_desired_joint_positions",
        lambda self, positions: calls.append(positions) or real(self, positions),
    )
    with _robot(script_updates_once=False) as robot:
        robot.command(Action.hold(robot.state()))
    assert len(calls) == 1

    class ClientWithoutTheHelper(fake_polymetis.RobotInterface):
        """A polymetis whose client has no ``_get_msg_generator`` (the driver cannot stream its own archive)."""

        _get_msg_generator = None

        def update_current_policy(self, param_dict):  # noqa: ANN001, ANN202
            generator = fake_polymetis.BaseRobotInterface._get_msg_generator(
                fake_polymetis._script(param_dict)
            )
            return self.grpc_connection.UpdateController(generator()).start

    monkeypatch.setattr(fake_polymetis, "RobotInterface", ClientWithoutTheHelper)
    with caplog.at_level(logging.WARNING, logger="robot.franka"):
        with _robot() as robot:
            robot.command(Action.hold(robot.state()))
    assert len(calls) == 2 and any("scripted anew" in r.getMessage() for r in caplog.records)
    assert robot_server.loaded_blobs == 2


def test_a_tick_reads_both_states_in_one_hand_off_and_a_hang_names_its_server(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot = _robot()
    robot.connect()
    submitted = []
    executor = robot._executor
    real_submit = executor.submit
    executor.submit = lambda fn, *a, **k: submitted.append(fn) or real_submit(fn, *a, **k)  # type: ignore[method-assign]
    state = robot.state()
    assert len(submitted) == 1 and state.gripper_position == 0.0
    _tighten_rpc_timeout(robot, 0.2)
    gripper_server.hang()
    with pytest.raises(
        RobotFaultError, match=r"Robotiq gripper server at 127.0.0.1:50052 while reading the grip"
    ):
        robot.state()
    gripper_server.unhang()
    robot.disconnect()


# No SDK, no default address ---------------------------------------------------------------------------


def test_missing_polymetis_gives_an_install_hint(no_sdks) -> None:  # noqa: ANN001, F811
    with pytest.raises(MissingDependencyError, match="pip install -e ./polymetis"):
        _robot().connect()


def test_import_robot_needs_no_sdk() -> None:
    code = (
        "import sys; sys.modules['polymetis'] = None; sys.modules['pyzed'] = None; "
        "import robot, robot.franka, robot.zed, robot.site_config; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_there_is_no_default_robot_host() -> None:
    host = next(f for f in dataclasses.fields(FrankaConfig) if f.name == "host")
    assert host.default is dataclasses.MISSING and host.default_factory is dataclasses.MISSING
    for bad in ("", "   ", "ROBOT_HOST_HERE"):
        with pytest.raises(ConfigError, match="robot.host"):
            FrankaConfig(host=bad)


def test_no_robot_address_literal_in_the_driver_code() -> None:
    ip = re.compile(r"(?<![\d.])(\d{1,3}\.\d{1,3}\.\d{1,3}\.\d{1,3})(?![\d.])")
    files = [
        *(REPO / "robot").glob("*.py"),
        REPO / "fp3" / "commands" / "check_hardware.py",
        REPO / "examples" / "site.example.toml",
    ]
    found = {
        f"{p.name}: {m}"
        for p in files
        for m in ip.findall(p.read_text())
        if m not in ("127.0.0.1", "0.0.0.0")
    }
    assert not found


def test_killing_the_robot_mid_episode_in_a_robot_env_with_real_drivers(servers, fake_zed) -> None:  # noqa: ANN001, F811
    """The whole loop (RobotEnv, both real drivers on the fakes): the episode ends with the robot's error and the
    dead server gets nothing more."""
    from robot import CameraMount, CameraRole, EnvConfig, RobotEnv, run_episode
    from robot.zed import ZedCamera, ZedConfig

    robot_server, gripper_server = servers
    fake_zed.add_device(50000001)
    camera = ZedCamera(
        "50000001", CameraRole.THIRD_PERSON, ZedConfig(resolution="VGA", fps=100, retrieve_size=(84, 47))
    )
    mount = CameraMount(role=CameraRole.THIRD_PERSON, T_parent_cam=np.eye(4), source="test")

    class Sway:
        def reset(self) -> None: ...

        def act(self, observation):  # noqa: ANN001, ANN202
            T = observation.robot.T_base_flange.copy()
            T[1, 3] += 0.005
            return Action(T_base_flange=T, gripper_position=0.0)

    def kill_at_step_5(step, obs, action, report):  # noqa: ANN001, ANN202
        if step == 5:
            robot_server.kill()

    env = RobotEnv(
        robot=_robot(),
        cameras=[camera],
        mounts={CameraRole.THIRD_PERSON: mount},
        config=EnvConfig(control_hz=100.0),
    )
    with env:
        with pytest.raises(RobotFaultError, match="127.0.0.1:50051"):
            run_episode(env, Sway(), max_steps=50, on_step=kill_at_step_5)
        updates = [c for c in robot_server.commands if c[0] == "update_desired_joint_positions"]
        assert len(updates) == 5
        calls = len(robot_server.calls), len(gripper_server.calls)
        with pytest.raises(RobotFaultError):
            env.step(Action(T_base_flange=np.eye(4), gripper_position=0.0))
    assert (len(robot_server.calls), len(gripper_server.calls)) == calls


def test_the_loopback_guard_refuses_other_addresses(loopback_only) -> None:  # noqa: ANN001, F811
    import socket

    from fakes.fixtures import NonLoopbackSocketError

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.1)
        with pytest.raises(NonLoopbackSocketError):
            s.connect(("198.51.100.7", 50051))  # TEST-NET-2: refused before any packet leaves
        with pytest.raises(NonLoopbackSocketError):
            s.bind(("0.0.0.0", 0))
        s.bind(("127.0.0.1", 0))  # loopback is fine


# What the real SDKs do that the fakes used to hide (issue 26) ---------------------------------------------


def _site(tmp_path: Path, text: str):  # noqa: ANN202
    from robot.site_config import load_site_config

    path = tmp_path / "site.toml"
    path.write_text('[robot]\nhost = "127.0.0.1"\n' + text)
    return load_site_config(path)


# The controller start: the client scripts the whole impedance policy.


def test_the_fake_start_scripts_and_streams_the_impedance_policy_as_fairo_does(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    robot_server.q = np.array([0.1, -0.5, 0.2, -2.2, 0.1, 1.9, 0.3])
    with _robot(Kq=(60.0, 50.0, 60.0, 40.0, 30.0, 20.0, 10.0)):
        pass
    assert robot_server.loaded_policies == 1
    # the TorchScript archive the server loaded: HybridJointImpedanceControl
    policy = robot_server.loaded_policy
    np.testing.assert_allclose(policy.joint_pos_desired.detach().numpy(), robot_server.q, atol=1e-6)
    np.testing.assert_allclose(torch.diag(policy.joint_pd.Kq).detach().numpy(), [60, 50, 60, 40, 30, 20, 10])
    np.testing.assert_allclose(torch.diag(policy.joint_pd.Kx).detach().numpy(), [400, 400, 400, 15, 15, 15])
    assert policy.is_terminated() is False


def test_a_controller_start_slower_than_the_rpc_timeout_is_no_fault(servers) -> None:  # noqa: ANN001
    """start_joint_impedance scripts, streams and has the server load the whole policy: it gets its own deadline
    (controller_start_timeout_s, 10 s), not the 1 s of an RPC."""
    robot_server, _ = servers
    robot_server.controller_start_delay_s = 1.3  # a loaded machine: the start takes longer than rpc_timeout_s
    robot = _robot()
    assert robot.config.rpc_timeout_s == 1.0
    with robot:
        robot.command(Action.hold(robot.state()))
        assert robot.fault is None and robot_server.policy is not None
    assert len([c for c in robot_server.commands if c[0] == "start_joint_impedance"]) == 1
    assert robot.config.controller_start_timeout_s == 10.0


def test_a_controller_start_past_its_deadline_may_still_start_and_reconnect_waits_for_it(servers) -> None:  # noqa: ANN001
    robot_server, gripper_server = servers
    robot_server.controller_start_delay_s = 1.0
    robot = _robot(controller_start_timeout_s=0.3)
    with pytest.raises(RobotFaultError) as info:
        robot.connect()
    message = str(info.value)
    assert "did not start within 0.3 s" in message and "may yet start the controller" in message
    assert "lost the Polymetis" not in message
    assert robot.fault is not None and robot.safety.stopped
    # The abandoned call goes on and starts the controller on the server.
    deadline = time.monotonic() + 10
    while robot_server.policy is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert robot_server.policy is not None
    # Reconnecting waits for that call, ends its controller, starts one of its own.
    robot_server.controller_start_delay_s = 0.0
    robot.disconnect()
    robot.release_stop()
    robot.connect()
    names = [c[0] for c in robot_server.commands]
    assert names.count("start_joint_impedance") == 2
    assert names.index("terminate_current_policy") > names.index("start_joint_impedance")
    robot.command(Action.hold(robot.state()))
    assert robot.fault is None
    robot.disconnect()


def test_reconnect_refuses_while_an_abandoned_start_still_runs(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    robot_server.controller_start_delay_s = 3.0
    robot = _robot(controller_start_timeout_s=0.2)
    with pytest.raises(RobotFaultError, match="did not start within 0.2 s"):
        robot.connect()
    robot.release_stop()
    with pytest.raises(RobotFaultError, match="still not returned"):
        robot.connect()  # waits 0.2 s more for the start abandoned 2.8 s before its end
    deadline = time.monotonic() + 15
    while robot_server.policy is None and time.monotonic() < deadline:  # the abandoned start ends, late
        time.sleep(0.02)
    robot_server.controller_start_delay_s = 0.0
    robot.release_stop()
    robot.connect()
    assert robot.fault is None
    robot.disconnect()


# Polymetis's limits: joint velocity and the Cartesian box.


def test_fast_moves_stay_under_the_servers_joint_velocity_limit(clocked) -> None:  # noqa: ANN001
    """franka_panda_client.cpp checkStateLimits: a joint faster than franka_hardware.yaml's joint_vel (2.075 rad/s
    on joints 1-4) is a reflex. DROID's 0.2 rad per 1/15 s tick asks for 3 rad/s; the driver keeps every step under
    the push-back speed (1.575 rad/s: 0.105 rad per tick)."""
    clock, robot_server, _, make = clocked
    robot_server.enforce_limits()
    with make() as robot:
        start = robot.state()
        goal = start.T_base_flange[:3, 3] + [0.0, 0.3, -0.1]
        for _ in range(60):
            clock.advance(TICK_S)
            state = robot.state()
            target = state.T_base_flange.copy()
            target[:3, 3] = goal
            robot.command(Action(T_base_flange=target, gripper_position=0.0))
            assert robot_server.limit_violations == []
        np.testing.assert_allclose(robot.state().T_base_flange[:3, 3], goal, atol=2e-3)
        sent = [c[1] for c in robot_server.commands if c[0] == "update_desired_joint_positions"]
        steps = np.abs(np.diff(np.array([start.joint_positions, *sent]), axis=0))
        assert steps[:, :4].max() <= 1.575 / 15 + 1e-6 and steps[:, 4:].max() <= 2.01 / 15 + 1e-6
        assert steps.max() > 0.1  # the bound was what limited the move


@pytest.mark.parametrize(
    "box, preset, y_reached",
    [
        (((0.1, -0.4, -0.05), (1.0, 0.4, 1.0)), None, 0.35),  # fairo's stock yaml, the driver's default
        (((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)), "droid", 0.5),  # DROID's yaml
    ],
)
def test_targets_stay_inside_the_servers_cartesian_box(clocked, box, preset, y_reached) -> None:  # noqa: ANN001
    """Stock fairo's franka_hardware.yaml has y in -0.4 .. 0.4 m (push-back from 0.35); our workspace allows
    0.65, and only DROID's file widens the box (to 1 m)."""
    clock, robot_server, _, _ = clocked
    robot_server.enforce_limits(cartesian_pos_lower=box[0], cartesian_pos_upper=box[1])
    safety = None
    if preset is not None:
        from robot.safety import POLYMETIS_PRESETS

        safety = SafetyConfig(polymetis=POLYMETIS_PRESETS[preset])
    robot = FrankaRobot(
        FrankaConfig(host="127.0.0.1", send_in_thread=False),
        safety=safety,
        kinematics=default_kinematics(),
        clock=clock,
        sleep=clock.sleep,
    )
    with robot:
        for _ in range(40):
            clock.advance(TICK_S)
            target = robot.state().T_base_flange.copy()
            target[1, 3] = 0.5  # inside our default workspace (y up to 0.65)
            robot.command(Action(T_base_flange=target, gripper_position=0.0))
        assert robot_server.limit_violations == [] and robot.fault is None
        assert robot.state().T_base_flange[1, 3] == pytest.approx(y_reached, abs=2e-3)
        assert robot.safety.config.workspace_max[1] == pytest.approx(min(0.65, box[1][1] - 0.05))


def test_the_site_names_its_polymetis_server(tmp_path: Path) -> None:
    from robot.safety import DROID_LIMITS, FAIRO_LIMITS

    assert FrankaRobot(FrankaConfig(host="127.0.0.1")).safety.config.polymetis == FAIRO_LIMITS  # the default
    site = _site(tmp_path, '[safety.polymetis]\npreset = "droid"\n')
    assert site.safety.polymetis == DROID_LIMITS
    robot = site.make_robot()
    assert robot.safety.config.workspace_max == (0.85, 0.65, 0.95)  # DROID's box leaves our workspace whole
    site = _site(
        tmp_path, "[safety.polymetis]\ncartesian_pos_upper = [1.0, 0.3, 1.0]\njoint_vel_margin = 0.6\n"
    )
    assert site.safety.polymetis.cartesian_pos_lower == (0.1, -0.4, -0.05)  # the rest from the default preset
    assert site.make_robot().safety.config.workspace_max == (0.85, 0.25, 0.95)
    np.testing.assert_allclose(site.make_robot().safety.joint_step_bounds()[0], (2.075 - 0.6) / 15)
    with pytest.raises(ConfigError, match="preset"):
        _site(tmp_path, '[safety.polymetis]\npreset = "stock"\n')
    # The example site config documents these defaults.
    from robot.franka import HOME_TOLERANCE
    from robot.site_config import load_site_config

    example = (
        (REPO / "examples" / "site.example.toml").read_text().replace('"ROBOT_HOST_HERE"', '"127.0.0.1"')
    )
    (tmp_path / "example.toml").write_text(example)
    site = load_site_config(tmp_path / "example.toml")
    assert site.safety.polymetis == FAIRO_LIMITS and site.robot.controller_start_timeout_s == 10.0
    assert site.robot.home_tolerance == HOME_TOLERANCE and site.robot.gripper_read_error_s == 0.5
    assert site.robot.reflex_restarts_per_episode == 0
    with pytest.raises(ConfigError, match="unknown key"):
        _site(tmp_path, "[safety.polymetis]\ncartesian_box = 1\n")


# The Robotiq client as it is: a one-slot queue on a thread that dies on the first RPC error.


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # as fairo's thread
def test_the_fake_gripper_client_queues_on_one_thread_that_dies_as_fairos(fake_polymetis) -> None:  # noqa: ANN001, F811
    import threading

    server = fake_polymetis.register(fake_polymetis.FakeGripperServer())
    client = fake_polymetis.GripperInterface(ip_address="127.0.0.1")
    client.goto(width=0.04, speed=0.05, force=0.1, blocking=True)  # returns once the server cached it
    assert server.commands[-1] == ("goto", {"width": 0.04, "speed": 0.05, "force": 0.1, "grasp": False})
    server.fail_gotos(1)
    client.goto(width=0.03, speed=0.05, force=0.1, blocking=False)  # returns: the thread then dies
    client._command_thr.join(timeout=5)
    assert not client._command_thr.is_alive()
    client.goto(width=0.02, speed=0.05, force=0.1, blocking=False)  # fills the slot that nothing empties
    third = threading.Thread(target=client.goto, args=(0.01, 0.05, 0.1, False), daemon=True)
    third.start()
    third.join(timeout=0.3)
    assert third.is_alive()  # waits in put() for good
    assert [c[1]["width"] for c in server.commands] == [0.04]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # as fairo's thread
def test_a_failed_goto_that_kills_the_gripper_clients_thread_is_named(clocked) -> None:  # noqa: ANN001
    clock, robot_server, gripper_server, make = clocked
    robot = make()
    robot.connect()
    _tick(robot, clock)
    gripper_server.fail_gotos(1)
    n, error = _ticks_until_fault(robot, clock, 10, gripper=1.0)
    assert n <= 2
    assert "command thread" in str(error) and "GRIPPER SERVER ERROR" in str(error)
    assert "no answer within" not in str(error)
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_home_waits_for_the_fingers_to_open_before_the_arm_moves(clocked) -> None:  # noqa: ANN001
    """GripperInterface.goto(blocking=True) returns once the server cached the command, before the fingers move
    (they open at the commanded speed: 85 mm at 0.05 m/s is 1.7 s)."""
    clock, robot_server, _, _ = clocked
    gripper_server, robot = connected_with_closed_moving_gripper(clock)
    widths = []
    move = robot._robot.move_to_joint_positions

    def recording_move(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        gripper_server._advance()
        widths.append(gripper_server.width)
        return move(*args, **kwargs)

    robot._robot.move_to_joint_positions = recording_move
    t0 = clock.seconds
    robot.home()
    assert len(widths) == 1 and widths[0] >= 0.085 - robot.config.gripper_stall_tolerance
    assert clock.seconds - t0 >= (0.085 - 0.005) / 0.05
    robot.disconnect()


def fake_polymetis_moving_gripper(clock):  # noqa: ANN001, ANN201
    from fakes import polymetis

    return polymetis.register(polymetis.FakeGripperServer(clock=clock, moving=True))


def connected_with_closed_moving_gripper(clock):  # noqa: ANN001, ANN201
    """(the gripper server, a connected robot on the fake clock) with the fingers closed and moving at the
    commanded speed."""
    gripper_server = fake_polymetis_moving_gripper(clock)
    gripper_server.width = 0.0
    robot = FrankaRobot(
        FrankaConfig(host="127.0.0.1", send_in_thread=False),
        kinematics=default_kinematics(),
        clock=clock,
        sleep=clock.sleep,
    )
    robot.connect()
    return gripper_server, robot


def test_a_gripper_that_does_not_open_before_the_move_home_is_a_fault(clocked) -> None:  # noqa: ANN001
    clock, robot_server, _, _ = clocked
    gripper_server, robot = connected_with_closed_moving_gripper(clock)
    gripper_server.object_width = 0.02  # something between the fingers keeps them from opening (no grasp)
    gripper_server.jam()
    with pytest.raises(RobotFaultError, match="commanded to 85.0 mm"):
        robot.home()
    assert "move_to_joint_positions" not in [c[0] for c in robot_server.commands]


def test_a_gripper_server_whose_robotiq_client_never_started_says_so(fake_polymetis) -> None:  # noqa: ANN001, F811
    """fairo's gripper server has metadata only after its Robotiq client's InitRobotClient; GripperInterface then
    just logs "Metadata unavailable from server." (the client failed to open the port or to activate the
    gripper, or the server runs with gripper=none)."""
    from fakes.clock import FakeClock

    clock = FakeClock()
    fake_polymetis.register(fake_polymetis.FakeRobotServer(clock=clock))
    fake_polymetis.register(fake_polymetis.FakeGripperServer(clock=clock, client_started=False))
    robot = FrankaRobot(FrankaConfig(host="127.0.0.1", send_in_thread=False), clock=clock, sleep=clock.sleep)
    t0 = clock.seconds
    with pytest.raises(RobotFaultError) as info:
        robot.connect()
    message = str(info.value)
    assert "no Robotiq client has registered" in message and "Unable to open comport" in message
    assert "max_width" not in message
    assert 10.0 <= clock.seconds - t0 <= 11.5  # connect_timeout_s


def test_a_robotiq_client_that_registers_while_connect_waits_is_used(fake_polymetis) -> None:  # noqa: ANN001, F811
    from fakes.clock import FakeClock

    clock = FakeClock()
    fake_polymetis.register(fake_polymetis.FakeRobotServer(clock=clock))
    gripper_server = fake_polymetis.register(
        fake_polymetis.FakeGripperServer(clock=clock, client_started=False)
    )

    def sleep(seconds: float) -> None:
        clock.sleep(seconds)
        if clock.seconds >= 1003.0:  # activating the gripper took 3 s
            gripper_server.start_client()

    robot = FrankaRobot(FrankaConfig(host="127.0.0.1", send_in_thread=False), clock=clock, sleep=sleep)
    with robot:
        assert robot.max_width == 0.085 and robot.state().gripper_position == 0.0


# Contact reflexes and homing.


def test_a_contact_reflex_with_the_default_config_is_a_fault_that_names_the_site_choice(clocked) -> None:  # noqa: ANN001
    clock, robot_server, gripper_server, make = clocked
    robot = make()
    assert FrankaConfig(host="127.0.0.1").reflex_restarts_per_episode == 0  # the default: a reflex ends it
    robot.connect()
    _tick(robot, clock)
    robot_server.reflex()  # a contact at the collision thresholds (40 Nm / 40 N in DROID's yaml)
    _, error = _ticks_until_fault(robot, clock, 5)
    assert "reflex_restarts_per_episode" in str(error) and "40 Nm" in str(error)
    _assert_dead_and_silent(robot, robot_server, gripper_server)


def test_a_reflex_restart_holds_the_control_loop_for_the_recovery(clocked) -> None:  # noqa: ANN001
    clock, robot_server, _, make = clocked
    robot = make(reflex_restarts_per_episode=1)
    robot.connect()
    _tick(robot, clock)
    robot_server.reflex()
    held = []
    for _ in range(3):
        t0 = clock.seconds
        _tick(robot, clock)
        held.append(clock.seconds - t0)
    assert max(held) >= 1.0  # one command() waited for Polymetis's 1 s recovery
    assert len(robot.controller_restarts) == 1
    robot.disconnect()


def test_home_tolerates_joint_7_held_off_by_its_low_stiffness(servers) -> None:  # noqa: ANN001
    """The move home ends where the trajectory executor's stiffness (default_Kq: 10 Nm/rad on joint 7) balances
    what it does not model (a wrist camera's cable): 1 Nm holds joint 7 0.1 rad off, over a 0.05 rad tolerance."""
    robot_server, _ = servers
    robot_server.q = np.array([0.3, 0.0, 0.0, -2.0, 0.0, 2.2, 0.5])
    robot_server.external_torque = np.array([0, 0, 0, 0, 0, 0, 1.0])
    with _robot() as robot:
        robot.home()
        assert robot.fault is None
        assert robot.state().joint_positions[6] == pytest.approx(-0.1, abs=1e-6)


def test_home_still_faults_when_a_joint_ends_far_from_home(servers) -> None:  # noqa: ANN001
    robot_server, _ = servers
    robot_server.external_torque = np.array([0, 0, 0, 2.5, 0, 0, 0])  # 0.1 rad on joint 4 (25 Nm/rad)
    with _robot() as robot:
        with pytest.raises(RobotFaultError, match=r"joint 4 0\.100 rad \(tolerance 0\.050\)"):
            robot.home()
    assert FrankaConfig(host="127.0.0.1", home_tolerance=0.08).home_tolerance == (0.08,) * 7
    with pytest.raises(ConfigError, match="home_tolerance"):
        FrankaConfig(host="127.0.0.1", home_tolerance=(0.05, 0.05))
