"""Browser teleop end to end without a browser: the viewer's widgets, driven the way viser drives them, steer a
twin collection session through the safety layer, and its buttons label (or discard) the demos.

The gizmo is moved with the very message a browser sends while it is dragged (``TransformControlsUpdateMessage``,
handled on viser's event loop); the slider, the toggle and the buttons through viser's server-side handle API
(assigning ``value`` runs their callbacks as a click would). Ground truth: DROID's step computed by hand, the
safety box's floor, and the twin's true flange pose.
"""

from __future__ import annotations

import asyncio
import socket
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fp3.data.raw import RawEpisode
from robot.episode import find_episodes, incomplete_episodes
from robot.geometry import make_pose, pose_error, pose_from_cartesian_position
from robot.safety import SafetyConfig
from teleop.browser import BrowserTeleop
from teleop.plan import parse_plan
from teleop.session import AutoUI, CollectionSession, SessionConfig, TwinBackend

PLAN = {
    "task": "browser_wave",
    "instruction": "move the gripper to the gizmo",
    "demos_per_scene": 1,
    "max_seconds": 20.0,
    "scenes": [{"scene_id": "bench", "object_id": "red_ball"}],
}
FLOOR = SafetyConfig().workspace_min[2]  # the safety box's floor under the flange target (m)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def drag(viewer, T: np.ndarray) -> None:
    """What viser does when a browser drags the gizmo to ``T``: the update message, on viser's own loop.

    (Private viser names: a server-side ``gizmo.position = ...`` does not fire the drag callbacks, and this
    is the exact path a browser's message takes.)"""
    from viser import _messages

    from viewer.server import GIZMO_NAME

    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    msg = _messages.TransformControlsUpdateMessage(
        name=GIZMO_NAME, wxyz=(w, x, y, z), position=tuple(map(float, T[:3, 3]))
    )
    server = viewer.server
    asyncio.run_coroutine_threadsafe(
        server.scene._handle_transform_controls_updates(0, msg), server._event_loop
    ).result(timeout=5)


def gizmo_T(widgets) -> np.ndarray:
    w, x, y, z = np.asarray(widgets.gizmo.wxyz, dtype=float)
    return make_pose(Rotation.from_quat([x, y, z, w]).as_matrix(), widgets.gizmo.position)


def wait(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


class Operator:
    """Plays the person at the page, tick by tick (called by the session after each tick, in its thread)."""

    def __init__(self, backend: TwinBackend, viewer, teleop: BrowserTeleop) -> None:
        self.backend, self.viewer, self.teleop = backend, viewer, teleop
        self.demo = -1
        self.tick = 0
        self.log: list[list[dict]] = []
        self.snapped: list[tuple[np.ndarray, np.ndarray]] = []  # (gizmo pose, true flange) at each demo start
        self.home = None
        self.G1 = self.G2 = None

    def new_demo(self) -> None:
        self.demo += 1
        self.tick = 0
        self.log.append([])

    def __call__(self, obs, action, report, agent) -> None:
        self.tick += 1
        k, w = self.tick, self.viewer.teleop_widgets
        truth = self.backend.twin.world.T_base_flange().copy()
        self.log[-1].append(
            {
                "flange": obs.robot.T_base_flange.copy(),
                "action": action,
                "sent": report.action,
                "clipped": report.clipped,
                "truth": truth,
            }
        )
        if k == 1:
            # the viewer thread puts the gizmo back on the flange after each reset
            assert wait(lambda: self.viewer.teleop_syncs == self.demo + 1), "the gizmo was not re-placed"
            self.snapped.append((gizmo_T(w), truth))
        if self.demo == 0:  # drag to G1, then below the safety box's floor, then Failure
            if k == 1:
                self.home = obs.robot.T_base_flange.copy()
                R1 = Rotation.from_euler("z", 0.3).as_matrix() @ self.home[:3, :3]
                self.G1 = make_pose(R1, self.home[:3, 3] + [0.06, -0.10, -0.08])
                drag(self.viewer, self.G1)
            elif k == 45:
                self.G2 = make_pose(self.G1[:3, :3], [self.G1[0, 3], self.G1[1, 3], 0.05])
                drag(self.viewer, self.G2)
            elif k == 75:
                w.failure.value = True  # a click
        elif self.demo == 1:  # close the gripper with the slider, then Discard
            if k == 1:
                w.gripper.value = 1.0
            elif k == 6:
                w.discard.value = True
        elif self.demo == 2:  # clutch off, drag, clutch on, then Success
            if k == 1:
                w.move.value = False
                drag(self.viewer, self.G1)
            elif k == 5:
                w.move.value = True
            elif k == 12:
                w.success.value = True


@pytest.mark.slow
def test_gizmo_slider_toggle_and_buttons_drive_a_twin_session(tmp_path) -> None:
    from viewer.server import LiveViewer, ViewerConfig

    plan = parse_plan(PLAN, source="test plan")
    teleop = BrowserTeleop()
    viewer = LiveViewer(ViewerConfig(port=free_port(), draw_robot=False))
    viewer.attach_teleop(teleop)

    class Backend(TwinBackend):
        def prepare_demo(self, env, scene, attempt):
            out = super().prepare_demo(env, scene, attempt)
            op.new_demo()
            return out

    backend = Backend(width=96, height=54)
    op = Operator(backend, viewer, teleop)
    ui = AutoUI()
    viewer.start()
    try:
        with pytest.raises(RuntimeError, match="before start"):
            viewer.attach_teleop(teleop)
        session = CollectionSession(
            plan,
            backend=backend,
            agent=teleop,
            ui=ui,
            config=SessionConfig(root=tmp_path, operator="Op", teleop="browser"),
            on_tick=op,
        )
        results = session.run()
    finally:
        viewer.close()

    # Failure (kept), Discard (gone), Success (kept; the plan is complete); the buttons were the review
    assert [(r.success, r.discarded, r.steps) for r in results] == [
        (False, False, 75),
        (False, True, 6),
        (True, False, 12),
    ]
    assert ui.attempts == 0
    assert incomplete_episodes(tmp_path) == []
    episodes = find_episodes(tmp_path, include_failure=True)
    assert len(episodes) == 2
    (fail_path,) = [p for p in episodes if "failure" in p.parts]
    (ok_path,) = [p for p in episodes if "success" in p.parts]

    # each demo starts with the gizmo on the true home flange, not where the last demo left it
    for gizmo, truth in op.snapped:
        dp, dr = pose_error(gizmo, truth)
        assert dp < 2e-3 and dr < 1e-2
    assert pose_error(op.snapped[1][0], op.G2)[0] > 0.3

    G1, G2 = op.G1, op.G2
    with RawEpisode(fail_path) as ep:
        assert ep.success is False and ep.attrs["fp3_teleop"] == "browser" and ep.length == 75
        cmd = ep.action_cartesian_position
        target = ep.array("action/target_cartesian_position")
        sent = ep.array("action/sent_cartesian_position")
        clipped = ep.array("action/safety_clipped")
        moving = ep.movement_enabled
    log = op.log[0]
    # tick 1: no goal yet, the robot holds home
    assert not moving[0] and np.allclose(cmd[0, :3], op.home[:3, 3], atol=1e-9)
    # ticks 2..45 follow G1 with DROID's step, by hand: |5 * error| < 1, so the step is 0.375 * error
    for t in range(1, 45):
        p = log[t]["flange"][:3, 3]
        assert moving[t]
        np.testing.assert_allclose(cmd[t, :3], p + 0.375 * (G1[:3, 3] - p), atol=1e-9)
        np.testing.assert_allclose(
            pose_from_cartesian_position(cmd[t]), log[t]["action"].T_base_flange, atol=1e-9
        )
        assert not clipped[t]
        np.testing.assert_allclose(pose_from_cartesian_position(target[t]), G1, atol=1e-9)  # the gizmo's pose
    dp, dr = pose_error(log[44]["truth"], G1)  # the twin's true flange reached the gizmo
    assert dp < 0.01 and dr < 0.03, (dp, dr)
    # ticks 46..75 aim below the floor: the agent asks for it, the safety layer never sends it
    late = slice(46, 75)
    assert cmd[late, 2].min() < FLOOR - 0.02
    for t in range(65, 75):  # resting on the floor, the error is small again: DROID's step, by hand
        p = log[t]["flange"][:3, 3]
        np.testing.assert_allclose(cmd[t, :3], p + 0.375 * (G2[:3, 3] - p), atol=1e-9)
    assert sent[:, 2].min() >= FLOOR - 1e-9
    assert clipped[late].any()
    truth_z = np.array([d["truth"][2, 3] for d in log])
    assert truth_z.min() > FLOOR - 0.01
    np.testing.assert_allclose(
        np.array([d["truth"][:2, 3] for d in log[60:]]), np.tile(G2[:2, 3], (15, 1)), atol=0.01
    )  # x, y still follow the gizmo

    # the discarded demo: the slider closed the gripper at DROID's rate (0.25 per tick, gain 3), by hand
    g = [d["action"].gripper_position for d in op.log[1]]
    g0 = op.log[1][0]["action"].gripper_position  # tick 1: the measured (open) gripper, no slider yet
    assert g0 < 0.01
    want = [g0]
    for _ in range(4):
        want.append(min(want[-1] + 0.25 * min(3 * (1.0 - want[-1]), 1.0), 1.0))
    assert g[:5] == pytest.approx(want) and want[3] == pytest.approx(0.75 + g0)

    with RawEpisode(ok_path) as ep:
        assert ep.success is True and ep.length == 12
        cmd = ep.action_cartesian_position
        moving = ep.movement_enabled
    log = op.log[2]
    home = log[0]["flange"]
    # clutch off: the gizmo moved but the robot held its pose; clutch on: it heads for the gizmo
    assert not moving[:5].any() and moving[5:].all()
    np.testing.assert_allclose(cmd[0, :3], home[:3, 3], atol=1e-9)
    for t in range(1, 5):  # held where the clutch was released
        np.testing.assert_allclose(cmd[t, :3], log[1]["flange"][:3, 3], atol=1e-9)
    for t in range(5, 12):
        p = log[t]["flange"][:3, 3]
        np.testing.assert_allclose(cmd[t, :3], p + 0.375 * (G1[:3, 3] - p), atol=1e-9)
    assert np.linalg.norm(log[-1]["truth"][:3, 3] - G1[:3, 3]) < 0.5 * np.linalg.norm(home[:3, 3] - G1[:3, 3])


def test_widgets_call_the_teleoperator_and_refuse_late_attachment() -> None:
    """Each widget reaches the agent; the reanchor button puts the goal back on the flange."""
    from robot.types import Observation, RobotState
    from viewer.server import LiveViewer, ViewerConfig

    teleop = BrowserTeleop()
    viewer = LiveViewer(ViewerConfig(port=free_port(), draw_robot=False))
    with pytest.raises(TypeError, match="set_target"):
        viewer.attach_teleop(object())
    viewer.attach_teleop(teleop)
    viewer.start()
    try:
        w = viewer.teleop_widgets
        assert w is not None and w.reanchor is not None
        assert w.gizmo.visible is False  # hidden until the flange pose is known
        T = make_pose(Rotation.from_euler("xyz", [np.pi, 0.2, 0.1]).as_matrix(), [0.5, 0.1, 0.3])
        drag(viewer, T)
        np.testing.assert_allclose(teleop.gizmo_pose(), T, atol=1e-9)
        home = make_pose(np.diag([1.0, -1.0, -1.0]), [0.36, 0.0, 0.49])
        teleop.act(
            Observation(
                robot=RobotState(np.zeros(7), np.zeros(7), home, 0.0, 0),
                frames={},
                T_base_cam={},
                timestamp_ns=0,
            )
        )
        rev = teleop.revision
        w.reanchor.value = True
        assert teleop.revision == rev + 1
        np.testing.assert_allclose(teleop.gizmo_pose(), home)
        assert wait(lambda: viewer.teleop_syncs >= 1)
        assert w.gizmo.visible is True
        np.testing.assert_allclose(gizmo_T(w), home, atol=1e-9)
        w.gripper.value = 0.4
        assert teleop.gripper_target() == pytest.approx(0.4)
        w.move.value = False
        assert teleop.enabled is False
        assert teleop.episode_end() is None
        w.failure.value = True
        w.success.value = True  # the first press wins
        assert teleop.episode_end() is False and not teleop.discard_requested
    finally:
        viewer.close()


def test_collect_wires_the_pages_emergency_stop_to_the_robots_safety_latch(capsys) -> None:
    """E-STOP on the collection page latches the open scene's safety stop and ends the demo as a failure."""
    import types

    from fp3.commands.collect import Config, _start_viewer
    from robot.safety import SafetyLayer
    from robot.types import Action, RobotState

    safety = SafetyLayer()
    backend = types.SimpleNamespace(env=types.SimpleNamespace(robot=types.SimpleNamespace(safety=safety)))
    teleop = BrowserTeleop()
    viewer = _start_viewer(
        Config(plan="unused.toml", teleop="browser", viewer_port=free_port()),
        teleop,
        backend,
        "move the gripper",
    )
    try:
        assert viewer.teleop_widgets is not None and viewer._instruction.value == "move the gripper"
        viewer._estop_btn.value = True  # a click
        assert safety.stopped and teleop.episode_end() is False
        state = RobotState(np.zeros(7), np.zeros(7), make_pose(np.eye(3), [0.4, 0.0, 0.4]), 0.0, 0)
        report = safety.filter(
            Action(T_base_flange=make_pose(np.eye(3), [0.45, 0.0, 0.4]), gripper_position=0.0), state
        )
        assert report.refused is not None  # every later command is refused
    finally:
        viewer.close()
    assert "EMERGENCY STOP" in capsys.readouterr().out
