"""A scripted 2-scene x 2-demo collection session in the twin: episodes, labels, metadata, discard, resume.

Ground truth comes from the twin itself, captured during the session: the object's true height (for the
success label), the cameras' true poses and intrinsics, and what the agent commanded at each tick.
"""

from __future__ import annotations

import numpy as np
import pytest
from fakes.terminal import FakeTerminal

from fp3.data.raw import RawEpisode
from robot.episode import droid_scene_id, find_episodes, incomplete_episodes
from robot.geometry import cartesian_position_from_pose
from robot.types import CameraRole
from teleop.plan import parse_plan
from teleop.session import (
    AutoUI,
    CollectionSession,
    ConsoleUI,
    ScriptedPick,
    SessionConfig,
    TwinBackend,
    count_episodes,
)

PLAN = {
    "task": "pick_ball",
    "instruction": "pick up the ball",
    "demos_per_scene": 2,
    "max_seconds": 15.0,
    "scenes": [
        {"scene_id": "bench_a", "object_id": "red_ball"},  # default variation 0: plain table, sphere
        {"scene_id": "bench_b", "object_id": "blue_cube"},  # variation 1: checker table, box, container
    ],
}


class Recorder:
    """Captures, per demo, what the loop sent and what the twin's truth was."""

    def __init__(self, backend: TwinBackend):
        self.backend = backend
        self.demos: list[dict] = []
        self._current: dict | None = None

    def new(self):
        self._current = {"actions": [], "obs": [], "ball_z": [], "T_tp": None}
        self.demos.append(self._current)

    def __call__(self, obs, action, report, agent):
        twin = self.backend.twin
        cur = self._current
        cur["actions"].append(action)
        cur["obs"].append(obs.robot)
        cur["ball_z"].append(float(twin.data.body("ball").xpos[2]))
        cur["start_z"] = float(self.backend.object_start[2])
        cur["T_tp"] = twin.true_T_base_cam(CameraRole.THIRD_PERSON)


class CountingBackend(TwinBackend):
    def __init__(self, **kw):
        super().__init__(**kw)
        self.opened: list[str] = []
        self.on_demo = None

    def open_scene(self, scene, index):
        self.opened.append(scene.scene_id)
        return super().open_scene(scene, index)

    def prepare_demo(self, env, scene, attempt):
        out = super().prepare_demo(env, scene, attempt)
        if self.on_demo is not None:
            self.on_demo()
        return out


@pytest.mark.slow
def test_scripted_2x2_session_writes_4_labelled_episodes_and_resumes(tmp_path):
    plan = parse_plan(PLAN, source="test plan")
    backend = CountingBackend(width=128, height=72, seed=3)
    rec = Recorder(backend)
    backend.on_demo = rec.new
    ui = AutoUI(discard={2})  # the second attempt is discarded by the operator
    session = CollectionSession(
        plan,
        backend=backend,
        agent=ScriptedPick(backend, speed=2.0),
        ui=ui,
        config=SessionConfig(root=tmp_path, operator="Test Operator", teleop="scripted"),
        on_tick=rec,
    )
    results = session.run()

    assert [r.discarded for r in results] == [False, True, False, False, False]
    assert len(rec.demos) == 5
    episodes = find_episodes(tmp_path, include_failure=True)
    assert len(episodes) == 4
    assert incomplete_episodes(tmp_path) == []  # nothing half-written left behind
    kept = [d for d, r in zip(rec.demos, results) if not r.discarded]
    kept_results = [r for r in results if not r.discarded]
    by_path = {r.path: (r, d) for r, d in zip(kept_results, kept)}
    scenes = []
    for ep_path in episodes:
        r, demo = by_path[ep_path]
        with RawEpisode(ep_path) as ep:
            a = ep.attrs
            # labels: the twin's truth, computed here from the object's recorded true height
            lifted = max(demo["ball_z"]) - demo["start_z"] > 0.1
            assert bool(a["success"]) == lifted == r.success
            assert bool(a["failure"]) == (not lifted)
            assert ("success" in ep_path.parts) == lifted
            # metadata
            # the plan's name, and DROID's integer for it (DROID's parser runs int(scene_id))
            scenes.append(ep.scene)
            assert a["scene_id"] == droid_scene_id(ep.scene) and a["fp3_scene_name"] == ep.scene
            want_object = {"bench_a": "red_ball", "bench_b": "blue_cube"}[ep.scene]
            assert a["object_id"] == want_object
            assert a["task"] == "pick_ball" and a["current_task"] == "pick up the ball" == ep.instruction
            assert a["user"] == "Test Operator" == a["operator"]
            assert a["robot_serial_number"] == "sim"
            # every tick recorded: commanded actions and robot states as the loop saw them
            assert ep.length == len(demo["actions"])
            want_actions = np.stack([cartesian_position_from_pose(x.T_base_flange) for x in demo["actions"]])
            assert np.allclose(ep.action_cartesian_position, want_actions, atol=1e-9)
            assert np.allclose(ep.action_gripper_position, [x.gripper_position for x in demo["actions"]])
            assert np.allclose(
                ep.cartesian_position, np.stack([s.cartesian_position for s in demo["obs"]]), atol=1e-9
            )
            ts = ep.array("observation/timestamp/robot_state/robot_timestamp_nanos")
            assert ts.shape == (ep.length,)
            # extrinsics and intrinsics: the twin's true ones
            assert np.allclose(ep.T_base_cam("third_person")[0], demo["T_tp"], atol=1e-6)
            for role in ("third_person", "wrist"):
                K = ep.intrinsics(role)[0]
                f = 0.5 * 72 / np.tan(np.deg2rad(70.0 if role == "third_person" else 60.0) / 2)
                assert np.allclose(K, [[f, 0, 63.5], [0, f, 35.5], [0, 0, 1]], atol=1e-6)
                fr = ep.frame(role, ep.length - 1)
                assert fr.rgb.shape == (72, 128, 3) and fr.depth.shape == (72, 128)
                assert np.isfinite(fr.depth).mean() > 0.5
    assert sorted(scenes) == ["bench_a", "bench_a", "bench_b", "bench_b"]
    assert all(r.success for r in kept_results)  # the scripted pick works in both variations

    # the scenes look different: table colour and texture differ in the third-person view
    means = {}
    for ep_path in episodes:
        with RawEpisode(ep_path) as ep:
            means.setdefault(ep.scene, ep.frame("third_person", 0).rgb.reshape(-1, 3).mean(0))
    assert np.abs(means["bench_a"] - means["bench_b"]).max() > 10

    # the converter reads every episode
    convert = pytest.importorskip("fp3.data.convert")
    from fp3.perception.cloud import PerceptionConfig

    settings = convert.ConvertSettings(perception=PerceptionConfig(n_points=128))
    for i, ep_path in enumerate(episodes):
        out = convert.convert_episode(ep_path, tmp_path / "processed" / f"{i}.h5", settings=settings)
        assert out["frames"] > 10 and out["instruction"] == "pick up the ball"

    # progress on disk and resume: a second session over the same root has nothing to do
    assert count_episodes(tmp_path, "pick_ball") == {"bench_a": (2, 0), "bench_b": (2, 0)}
    assert count_episodes(tmp_path, "other_task") == {}
    backend2 = CountingBackend(width=128, height=72)
    ui2 = AutoUI()
    again = CollectionSession(
        plan,
        backend=backend2,
        agent=ScriptedPick(backend2),
        ui=ui2,
        config=SessionConfig(root=tmp_path, operator="Test Operator"),
    ).run()
    assert again == [] and backend2.opened == []
    assert "total 4/4" in ui2.lines[-1]


@pytest.mark.slow
def test_quest_session_in_the_twin_records_a_failure_on_b(tmp_path, monkeypatch):
    """The whole chain with the Quest: fake oculus_reader -> reader thread -> DROID mapping -> safety -> writer."""
    import sys

    from fakes import oculus_reader as fake_oculus
    from test_teleop_oculus import recording

    n = 400
    fake_oculus.load(recording(n, grip=set(range(10, n)), trigger=lambda k: 0.3, b=set(range(150, n))))
    monkeypatch.setitem(sys.modules, "oculus_reader", fake_oculus)
    from teleop.oculus import OculusAgent

    plan = parse_plan(
        {
            "task": "wave",
            "instruction": "wave the arm",
            "demos_per_scene": 1,
            "max_seconds": 30,
            "scenes": [{"scene_id": "only", "object_id": "none"}],
        }
    )

    class Backend(TwinBackend):
        def prepare_demo(self, env, scene, attempt):
            out = super().prepare_demo(env, scene, attempt)
            fake_oculus.instances[0].auto_advance = True  # the operator starts moving when the demo starts
            return out

    backend = Backend(width=96, height=54, realtime=True)  # paced like a human session
    from robot.sim import SimCamera

    svo_calls = []

    def start_recording(self, path):  # a ZED-like camera: records an SVO into the episode while it runs
        self.recording = path
        path.write_bytes(b"svo")
        svo_calls.append(("start", self.serial, path))
        return path

    def stop_recording(self):
        path, self.recording = getattr(self, "recording", None), None
        if path is not None:
            svo_calls.append(("stop", self.serial, path))
        return path

    monkeypatch.setattr(SimCamera, "start_recording", start_recording, raising=False)
    monkeypatch.setattr(SimCamera, "stop_recording", stop_recording, raising=False)
    with OculusAgent() as agent:
        results = CollectionSession(
            plan,
            backend=backend,
            agent=agent,
            ui=AutoUI(),
            config=SessionConfig(root=tmp_path, operator="Op", teleop="oculus", max_attempts_per_scene=1),
        ).run()
    assert len(results) == 1 and results[0].success is False and results[0].reason == "operator"
    (path,) = find_episodes(tmp_path, include_failure=True)
    assert "failure" in path.parts
    with RawEpisode(path) as ep:
        assert ep.success is False and ep.attrs["fp3_teleop"] == "oculus"
        moving = ep.movement_enabled
        assert moving.any()
        xyz = ep.cartesian_position[:, :3]
        assert np.linalg.norm(xyz[-1] - xyz[0]) > 0.01  # the arm followed the controller
        target = ep.array("action/target_cartesian_position")
        assert target.shape == (ep.length, 6)
        on = ep.array("observation/controller_info/controller_on")
        assert on.shape == (ep.length,) and on.mean() > 0.8  # a starved CI machine may miss a beat
        assert ep.frame_source("wrist") == "rgbd"  # frames still read from the RGB-D recording
    assert sorted(c[0] for c in svo_calls) == ["start", "start", "stop", "stop"]
    for serial in {c[1] for c in svo_calls}:
        assert (path / "recordings" / "SVO" / f"{serial}.svo").read_bytes() == b"svo"


def test_console_ui_keys():
    import io

    from teleop.plan import Scene

    scene = Scene("s", "o", setup="put the mug down")
    out = io.StringIO()
    ui = ConsoleUI(stdin=io.StringIO("\ns\nq\n\nd\nx\n"), stdout=out)
    assert ui.confirm_scene(scene, 0, 8, 3, 10) == "go"
    assert "put the mug down" in out.getvalue() and "3/10" in out.getvalue()
    assert ui.before_demo(scene, 4, 10) == "skip"
    assert ui.before_demo(scene, 4, 10) == "quit"
    assert ui.review(scene, True, 40, "operator") == "keep"
    assert ui.review(scene, True, 40, "operator") == "discard"
    assert ui.review(scene, False, 40, "operator") == "keep"  # anything else keeps
    assert ui.before_demo(scene, 4, 10) == "quit"  # end of input: nobody is there


class _NoRobotBackend:
    """Scenes without a twin: the progress lines depend only on the demos' outcomes."""

    robot_serial = "sim"

    def open_scene(self, scene, index):
        import contextlib

        return contextlib.nullcontext(None)

    def prepare_demo(self, env, scene, attempt):
        return {}


@pytest.mark.parametrize("where", ["terminal", "pipe", "no-progress"])
def test_collection_progress_line_per_demo_and_summary(where, tmp_path, monkeypatch):
    import io
    import sys

    from teleop.session import DemoResult

    # per attempt over the session: (success, discarded, steps); scene a then scene b, 2 successes each
    outcomes = iter(
        [
            (True, False, 100),
            (False, True, 80),
            (False, False, 90),
            (True, False, 110),
            (True, False, 120),
            (True, False, 130),
        ]
    )

    class Session(CollectionSession):
        def record_demo(self, env, scene, *, placement, attempt):
            ok, dropped, steps = next(outcomes)
            return DemoResult(scene.scene_id, ok, steps, "", None if dropped else tmp_path, dropped)

    stream = FakeTerminal() if where != "pipe" else io.StringIO()
    monkeypatch.setattr(sys, "stderr", stream)
    plan = parse_plan(PLAN, source="test plan")
    ui = AutoUI()
    Session(
        plan,
        backend=_NoRobotBackend(),
        agent=None,
        ui=ui,
        config=SessionConfig(root=tmp_path, progress=where != "no-progress"),
    ).run()
    text = stream.text if where != "pipe" else stream.getvalue()
    lines = [x for x in text.splitlines() if x.startswith("[collect]")]
    summary = (
        "[collect] 4/4 demos kept of the plan; this session: 4 successes, 1 failures, 1 discarded, "
        "550 frames, "
    )
    if where == "terminal":
        kept = [int(x.split()[1].split("/")[0]) for x in lines[:-1]]
        assert kept == [1, 1, 1, 2, 3, 4]  # one line per demo: the plan's count of kept successes
        assert all(x.split()[1].endswith("/4") for x in lines[:-1])
        assert ", ETA " in lines[0] and "| 1 ok, 0 failed, 0 discarded this session" in lines[0]
        assert lines[2].endswith("| 1 ok, 1 failed, 1 discarded this session")
        assert lines[-1].startswith(summary)
    elif where == "pipe":
        assert len(lines) == 1 and lines[0].startswith(summary)
    else:
        assert lines == []
    assert "total 4/4" in ui.lines[-1]
