"""The Quest 2 teleoperator against a fake oculus_reader replaying a recorded sequence.

The robot targets are compared with an independent transcription of DROID's ``VRPolicy`` (quaternions, Euler
angles and ``add_poses`` exactly as droid/controllers/oculus_controller.py, droid/misc/transformations.py and
droid/robot_ik/robot_ik_solver.py compute them), fed the same readings and robot states.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from fakes import oculus_reader as fake_oculus
from scipy.spatial.transform import Rotation as R

from robot.errors import MissingDependencyError
from robot.geometry import cartesian_position_from_pose, make_pose, pose_from_cartesian_position
from robot.types import Action, Observation, RobotState
from teleop.mapping import MappingConfig, reorder_matrix
from teleop.oculus import OculusAgent, OculusConfig

# ------------------------------------------------------------------------------ DROID, transcribed by hand


def quat_diff(target, source):
    return (R.from_quat(target) * R.from_quat(source).inv()).as_quat()


def add_angles(delta, source):
    return (R.from_euler("xyz", delta) * R.from_euler("xyz", source)).as_euler("xyz")


class DroidVRPolicy:
    """DROID's VRPolicy with the thread body as ``read`` and ``forward`` returning the 7-D velocity action."""

    def __init__(self):
        self.vr_to_global_mat = np.eye(4)
        self.global_to_env_mat = np.array(
            [[0, -1, 0, 0], [-1, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]], dtype=float
        )  # rmat_reorder [-2, -1, -3, 4], written out
        self.reset_orientation = True
        self.reset_state()

    def reset_state(self):
        self.state = {"poses": {}, "buttons": {"A": False, "B": False}, "movement_enabled": False}
        self.update_sensor = True
        self.reset_origin = True
        self.robot_origin = None
        self.vr_origin = None
        self.vr_state = None

    def read(self, poses, buttons):
        if poses == {}:
            return
        toggled = self.state["movement_enabled"] != buttons["RG"]
        self.update_sensor = self.update_sensor or buttons["RG"]
        self.reset_orientation = self.reset_orientation or buttons["RJ"]
        self.reset_origin = self.reset_origin or toggled
        self.state["poses"] = poses
        self.state["buttons"] = buttons
        self.state["movement_enabled"] = buttons["RG"]
        stop_updating = buttons["RJ"] or buttons["RG"]
        if self.reset_orientation:
            rot_mat = np.asarray(poses["r"])
            if stop_updating:
                self.reset_orientation = False
            self.vr_to_global_mat = np.linalg.inv(rot_mat)

    def forward(self, cartesian_position, gripper_position):
        if self.update_sensor:
            rot_mat = self.global_to_env_mat @ self.vr_to_global_mat @ np.asarray(self.state["poses"]["r"])
            self.vr_state = {
                "pos": rot_mat[:3, 3],
                "quat": R.from_matrix(rot_mat[:3, :3]).as_quat(),
                "gripper": self.state["buttons"]["rightTrig"][0],
            }
            self.update_sensor = False
        robot_pos = np.array(cartesian_position[:3])
        robot_euler = cartesian_position[3:]
        robot_quat = R.from_euler("xyz", robot_euler).as_quat()
        if self.reset_origin:
            self.robot_origin = {"pos": robot_pos, "quat": robot_quat}
            self.vr_origin = {"pos": self.vr_state["pos"], "quat": self.vr_state["quat"]}
            self.reset_origin = False
        pos_action = (self.vr_state["pos"] - self.vr_origin["pos"]) - (robot_pos - self.robot_origin["pos"])
        robot_quat_offset = quat_diff(robot_quat, self.robot_origin["quat"])
        target_quat_offset = quat_diff(self.vr_state["quat"], self.vr_origin["quat"])
        euler_action = R.from_quat(quat_diff(target_quat_offset, robot_quat_offset)).as_euler("xyz")
        gripper_action = self.vr_state["gripper"] * 1.5 - gripper_position
        pos_action = pos_action * 5
        euler_action = euler_action * 2
        gripper_action = gripper_action * 3

        def lim(v):
            n = np.linalg.norm(v)
            return v / n if n > 1 else v

        action = np.concatenate([lim(pos_action), lim(euler_action), [lim(np.array(gripper_action))]]).clip(
            -1, 1
        )
        return action


def droid_robot_step(cartesian_position, gripper_position, velocity):
    """DROID's robot side: cartesian_velocity_to_delta (0.075 m, 0.15 rad), add_poses; gripper 0.25 per step."""

    def lim(v):
        n = np.linalg.norm(v)
        return v / n if n > 1 else v

    lin = lim(velocity[:3]) * 0.075
    rot = lim(velocity[3:6]) * 0.15
    pos = lin + np.asarray(cartesian_position[:3])
    euler = add_angles(rot, cartesian_position[3:6])
    grip = float(np.clip(gripper_position + velocity[6] * 0.25, 0, 1))
    return np.concatenate([pos, euler]), grip


# ------------------------------------------------------------------------------ a recorded session


def controller_pose(t: float) -> np.ndarray:
    """A plausible right-controller path in the headset frame (y up, -z forward), metres."""
    p = np.array([0.25 + 0.10 * np.sin(0.8 * t), -0.30 + 0.05 * t, -0.45 - 0.12 * np.sin(0.5 * t)])
    Rm = R.from_euler(
        "xyz", [0.3 + 0.25 * np.sin(0.6 * t), -0.2 + 0.3 * t, 0.1 * np.cos(0.9 * t)]
    ).as_matrix()
    return make_pose(Rm, p)


def recording(n: int, *, grip, trigger, a=(), b=(), joystick=()):
    msgs = []
    for k in range(n):
        buttons = {
            "RG": k in grip,
            "A": k in a,
            "B": k in b,
            "RJ": k in joystick,
            "RTr": trigger(k) > 0.5,
            "rightTrig": (trigger(k),),
            "rightGrip": (1.0 if k in grip else 0.0,),
            "rightJS": (0.0, 0.0),
        }
        left = make_pose(np.eye(3), [-0.2, -0.3, -0.4])
        msgs.append(fake_oculus.format_message({"r": controller_pose(k / 15.0), "l": left}, buttons))
    return msgs


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class FollowerRobot:
    """A robot that covers 70 % of the way to each target per tick (so measured != commanded)."""

    def __init__(self):
        self.T = make_pose(R.from_euler("xyz", [np.pi, 0.05, 0.2]).as_matrix(), [0.5, 0.05, 0.35])
        self.g = 0.0

    def state(self) -> RobotState:
        return RobotState(np.zeros(7), np.zeros(7), self.T.copy(), self.g, 0)

    def obs(self) -> Observation:
        return Observation(robot=self.state(), frames={}, T_base_cam={}, timestamp_ns=0)

    def apply(self, action: Action) -> None:
        p = self.T[:3, 3] + 0.7 * (action.T_base_flange[:3, 3] - self.T[:3, 3])
        rv = R.from_matrix(action.T_base_flange[:3, :3] @ self.T[:3, :3].T).as_rotvec()
        self.T = make_pose(R.from_rotvec(0.7 * rv).as_matrix() @ self.T[:3, :3], p)
        self.g = self.g + 0.7 * (action.gripper_position - self.g)


@pytest.fixture
def installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "oculus_reader", fake_oculus)
    yield fake_oculus


def make_agent(messages, **mapping):
    fake_oculus.load(messages)
    clock = FakeClock()
    agent = OculusAgent(OculusConfig(mapping=MappingConfig(**mapping)), clock=clock).start(thread=False)
    return agent, agent.reader, clock


# ------------------------------------------------------------------------------ tests


def test_reorder_matrix_is_droids_axis_remap():
    G = reorder_matrix([-2, -1, -3, 4])
    v = np.array([1.0, 2.0, 3.0, 1.0])  # a point in the VR frame
    assert np.allclose(G @ v, [-2.0, -1.0, -3.0, 1.0])  # base x = -vr y, base y = -vr x, base z = -vr z
    assert np.isclose(np.linalg.det(G[:3, :3]), 1.0)


def test_targets_equal_droids_mapping_by_hand(installed):
    grip = set(range(5, 40)) | set(range(46, 70))
    msgs = recording(70, grip=grip, trigger=lambda k: min(1.0, max(0.0, (k - 10) / 20.0)))
    agent, reader, clock = make_agent(msgs)
    ref = DroidVRPolicy()
    robot = FollowerRobot()
    compared = moved = 0
    frozen_targets = []
    for k in range(70):
        assert reader.advance()
        clock.t += 1 / 15
        assert agent.poll()
        assert not agent.poll()  # the same message read twice is not new (and changes nothing)
        poses, buttons = reader.get_transformations_and_buttons()
        ref.read(poses, buttons)
        state = robot.state()
        action = agent.act(robot.obs())
        if k in grip:
            vel = ref.forward(state.cartesian_position, state.gripper_position)
            want_cart, want_grip = droid_robot_step(state.cartesian_position, state.gripper_position, vel)
            want_T = pose_from_cartesian_position(want_cart)
            assert np.allclose(action.T_base_flange, want_T, atol=1e-7), f"tick {k}"
            assert action.gripper_position == pytest.approx(want_grip, abs=1e-9), f"tick {k}"
            assert agent.movement_enabled
            compared += 1
            moved += np.linalg.norm(action.T_base_flange[:3, 3] - state.T_base_flange[:3, 3]) > 1e-3
        else:
            assert not agent.movement_enabled
            if k >= 40:
                frozen_targets.append(action)
        robot.apply(action)
    assert compared == len(grip) and moved > 30
    # the trigger ramps to 1, so the gripper closed (DROID settles at min(1.5 * trigger, 1))
    assert robot.g > 0.95
    # grip release freezes the target: every released tick sends the same pose and gripper
    assert len(frozen_targets) == 6
    for a in frozen_targets[1:]:
        assert np.array_equal(a.T_base_flange, frozen_targets[0].T_base_flange)
        assert a.gripper_position == frozen_targets[0].gripper_position


def test_release_freezes_target_at_last_command_and_regrip_reanchors(installed):
    grip = set(range(0, 10)) | set(range(20, 30))
    msgs = recording(30, grip=grip, trigger=lambda k: 0.4)
    agent, reader, clock = make_agent(msgs)
    robot = FollowerRobot()
    last = None
    for k in range(30):
        reader.advance()
        clock.t += 1 / 15
        agent.poll()
        before = robot.state().T_base_flange.copy()
        action = agent.act(robot.obs())
        if k == 10:  # first released tick: the last commanded target, not the measured pose
            assert np.array_equal(action.T_base_flange, last.T_base_flange)
            assert not np.allclose(action.T_base_flange, before, atol=1e-6)
        if 10 <= k < 20:
            assert np.array_equal(action.T_base_flange, last.T_base_flange)
            assert agent.status_message == "hold the grip to move"
        if k == 20:
            # re-anchored at the measured pose: the hand moved while released but the robot does not jump
            step = np.linalg.norm(action.T_base_flange[:3, 3] - before[:3, 3])
            assert step < 1e-9
        if k not in range(10, 20):
            last = action
        robot.apply(action)


def test_trigger_maps_to_gripper(installed):
    # trigger fixed at 0.4: DROID's gripper settles at 1.5 * 0.4 = 0.6, stepping at most 0.25 per tick
    msgs = recording(40, grip=set(range(40)), trigger=lambda k: 0.4)
    agent, reader, clock = make_agent(msgs)
    robot = FollowerRobot()
    g = []
    for _ in range(40):
        reader.advance()
        clock.t += 1 / 15
        agent.poll()
        a = agent.act(robot.obs())
        g.append(a.gripper_position)
        robot.g = a.gripper_position  # a gripper that reaches its target each tick
    assert g[0] == pytest.approx(0.25)  # 3 * (0.6 - 0) = 1.8 -> limited to 1 -> 0.25 per tick
    assert np.all(np.diff(g) <= 0.25 + 1e-12)
    assert g[-1] == pytest.approx(0.6, abs=1e-6)
    assert agent.last_command.target_gripper_position == pytest.approx(0.4)


@pytest.mark.parametrize("button,label", [("A", True), ("B", False)])
def test_a_and_b_end_the_episode_with_the_right_label(installed, button, label):
    msgs = recording(12, grip=set(range(2, 12)), trigger=lambda k: 0.0, **{button.lower(): {8, 9, 10}})
    agent, reader, clock = make_agent(msgs)
    robot = FollowerRobot()
    ends = []
    for _ in range(12):
        reader.advance()
        clock.t += 1 / 15
        agent.poll()
        robot.apply(agent.act(robot.obs()))
        ends.append(agent.episode_end())
    assert ends[:8] == [None] * 8
    assert ends[8:] == [label] * 4
    # a new episode starts clean; a button still held at reset does not end it
    agent.reset()
    assert agent.episode_end() is None


def test_headset_timeout_stops_motion_and_says_so(installed):
    msgs = recording(40, grip=set(range(40)), trigger=lambda k: 0.0)
    agent, reader, clock = make_agent(msgs, headset_timeout_s=0.5)
    robot = FollowerRobot()
    for _ in range(10):
        reader.advance()
        clock.t += 1 / 15
        agent.poll()
        robot.apply(agent.act(robot.obs()))
    assert agent.movement_enabled and agent.controller_on
    reader.go_silent()  # grip still held in the last message
    actions = []
    for _ in range(15):  # 1 s of ticks with no new message
        clock.t += 1 / 15
        agent.poll()
        before = robot.state().T_base_flange.copy()
        a = agent.act(robot.obs())
        actions.append(a)
        if clock.t - 100.0 - 10 / 15 > 0.5 + 1e-9:
            assert not agent.movement_enabled and not agent.controller_on
            assert "headset lost" in agent.status_message
        robot.apply(a)
    lost = [a for a in actions[8:]]
    for a in lost[1:]:
        assert np.array_equal(a.T_base_flange, lost[0].T_base_flange)  # stopped: a fixed target
    # the headset comes back: motion resumes from a fresh anchor, no jump toward the hand
    reader.silent = False
    reader.advance()
    clock.t += 1 / 15
    agent.poll()
    before = robot.state().T_base_flange.copy()
    a = agent.act(robot.obs())
    assert agent.movement_enabled
    assert np.linalg.norm(a.T_base_flange[:3, 3] - before[:3, 3]) < 1e-9


def test_joystick_click_redefines_forward(installed):
    # grip from 2: forward latched at message 2; joystick at 20 re-latches forward at the pose of message 20
    msgs = recording(25, grip=set(range(2, 25)), trigger=lambda k: 0.0, joystick={20})
    agent, reader, clock = make_agent(msgs)
    robot = FollowerRobot()
    for k in range(25):
        reader.advance()
        clock.t += 1 / 15
        agent.poll()
        if k == 2:
            assert np.allclose(agent.mapping.vr_to_global, np.linalg.inv(controller_pose(2 / 15)), atol=1e-6)
        robot.apply(agent.act(robot.obs()))
    assert np.allclose(agent.mapping.vr_to_global, np.linalg.inv(controller_pose(20 / 15)), atol=1e-6)


def test_reader_thread_and_lazy_import(installed, monkeypatch):
    import time as _time

    fake_oculus.load(recording(400, grip=set(), trigger=lambda k: 0.0), auto_advance=True)
    agent = OculusAgent()
    assert agent.reader is None  # nothing imported or opened before start()
    with agent:
        deadline = _time.monotonic() + 5
        while agent.messages < 5 and _time.monotonic() < deadline:
            _time.sleep(0.02)
        assert agent.messages >= 5  # the 50 Hz thread is reading
        robot = FollowerRobot()
        a = agent.act(robot.obs())
        assert np.allclose(a.T_base_flange, robot.T)  # grip not held: hold still
    assert not agent.reader.running
    monkeypatch.setitem(sys.modules, "oculus_reader", None)
    with pytest.raises(MissingDependencyError, match="oculus_reader"):
        OculusAgent().start()


def test_process_data_round_trip():
    T = controller_pose(0.3)
    msg = fake_oculus.format_message(
        {"r": T}, {"RG": True, "A": False, "rightTrig": (0.25,), "rightJS": (0.1, -0.2)}
    )
    transforms, buttons = fake_oculus.OculusReader.process_data(msg)
    assert np.allclose(transforms["r"], T, atol=1e-8)
    assert buttons["RG"] is True and buttons["A"] is False and buttons["rightTrig"] == (0.25,)
    assert cartesian_position_from_pose(T).shape == (6,)


def test_button_parser_skips_lone_tokens_and_left_buttons_need_a_left_pose():
    """oculus_reader buttons_parser.parse_buttons: an item of one token is skipped (not a () value)."""
    _, buttons = fake_oculus.OculusReader.process_data(
        "r:" + " ".join(["0"] * 16) + "&R,RG,junk,rightTrig 0.5"
    )
    assert "junk" not in buttons and buttons["RG"] is True and buttons["rightTrig"] == (0.5,)
    right_only = fake_oculus.format_message({"r": controller_pose(0.0)}, {"RG": True})
    _, b = fake_oculus.OculusReader.process_data(right_only)
    assert "X" not in b and "leftTrig" not in b and ",L" not in right_only
    both = fake_oculus.format_message({"r": controller_pose(0.0), "l": controller_pose(0.1)}, {"X": True})
    _, b = fake_oculus.OculusReader.process_data(both)
    assert b["X"] is True and b["leftTrig"] == (0.0,)


def test_a_reader_whose_stop_hangs_is_bounded_and_reported(installed, caplog):
    import logging
    import time as _time

    fake_oculus.load(recording(5, grip=set(), trigger=lambda k: 0.0))
    agent = OculusAgent(OculusConfig(stop_timeout_s=0.2)).start(thread=False)
    agent.reader.stop_blocks = True  # OculusReader.stop() joins a logcat thread stuck in readline()
    t0 = _time.monotonic()
    with caplog.at_level(logging.WARNING, logger="teleop.oculus"):
        assert agent.close() is False
    assert _time.monotonic() - t0 < 5.0  # bounded (0.2 s asked; generous for a loaded machine)
    assert agent.reader_stopped is False
    assert any("did not stop within 0.2 s" in r.getMessage() for r in caplog.records)
    agent.reader.unblock.set()
    fake_oculus.load(recording(5, grip=set(), trigger=lambda k: 0.0))
    agent = OculusAgent().start(thread=False)
    assert agent.close() is True and agent.reader_stopped is True


def test_a_wifi_headset_that_is_not_there_says_headset_not_found(installed):
    from robot.errors import ConfigError

    fake_oculus.load([], headset_missing=True)
    with pytest.raises(ConfigError, match="headset not found.*127.0.0.1:5555"):
        OculusAgent(OculusConfig(ip_address="127.0.0.1")).start(thread=False)
    fake_oculus.load([], headset_missing=True)
    with pytest.raises(ConfigError, match="found no Quest"):
        OculusAgent().start(thread=False)


def _wait(predicate, timeout: float = 15.0) -> bool:
    import time as _time

    end = _time.monotonic() + timeout
    while not predicate():
        if _time.monotonic() > end:
            return False
        _time.sleep(0.02)
    return True


def test_a_usb_unplug_stops_oculus_readers_spinning_loop_and_the_reader_reconnects(installed):
    """oculus_reader's logcat loop (reader.py) reads "" at once, for ever, once adb closes its connection: it
    spins on a core and competes for the GIL until the process ends. The agent stops it, then reopens the
    connection with the reader's own run() until the headset is back (issue 26, item 6)."""
    import time as _time

    msgs = recording(3, grip=set(), trigger=lambda k: 0.0)
    fake_oculus.load([], live=True)
    agent = OculusAgent(OculusConfig(logcat_check_s=0.3)).start()
    try:
        reader, adb = agent.reader, fake_oculus.adb
        assert reader.live and adb.wait_logcats(1)
        fake_oculus.send(msgs[0])
        assert _wait(lambda: agent.messages >= 1)
        logcat = reader.thread
        adb.unplug()  # the cable: adb closes the logcat connection
        assert _wait(lambda: reader.readlines > 1000)  # the real loop spins on the closed connection...
        assert _wait(lambda: not logcat.is_alive())  # ...until the agent stops it
        assert agent.logcat_dead == 1
        _time.sleep(1.0)  # unplugged meanwhile: reconnecting fails quietly, nothing spins
        spun = reader.readlines
        _time.sleep(0.5)
        assert reader.readlines == spun and agent.logcat_reopened == 0
        adb.plug()  # the headset is back: a new logcat connection, and its messages arrive
        assert adb.wait_logcats(2) and _wait(lambda: agent.logcat_reopened == 1)
        fake_oculus.send(msgs[1])
        assert _wait(lambda: agent.messages >= 2)
        assert reader.thread is not logcat and reader.thread.is_alive()
        fake_oculus.send(msgs[2])
        assert _wait(lambda: agent.messages >= 3)
    finally:
        reader.running = False
        fake_oculus.adb.unplug()  # lets the logcat thread end, so close() does not wait on it
        agent.close()


def test_a_quiet_headset_is_left_alone(installed):
    """A headset that stops sending (asleep, taken off) leaves the logcat thread blocked in readline: not a
    spin, so the agent neither stops nor reopens it, and the next message arrives on the same connection."""
    import time as _time

    msgs = recording(2, grip=set(), trigger=lambda k: 0.0)
    fake_oculus.load([], live=True)
    agent = OculusAgent(OculusConfig(logcat_check_s=0.2)).start()
    try:
        reader, adb = agent.reader, fake_oculus.adb
        assert adb.wait_logcats(1)
        fake_oculus.send(msgs[0])
        assert _wait(lambda: agent.messages >= 1)
        logcat = reader.thread
        _time.sleep(1.5)  # quiet for several check periods
        assert logcat.is_alive() and reader.running and adb.logcats == 1
        assert agent.logcat_dead == 0 and agent.logcat_reopened == 0
        assert reader.readlines <= 2  # blocked, not spinning
        fake_oculus.send(msgs[1])
        assert _wait(lambda: agent.messages >= 2)
    finally:
        reader.running = False
        fake_oculus.adb.unplug()
        agent.close()
