"""The closed-loop runner with scripted fake policies: exact sync indexing, async switching, watchdog, e-stop.

The fake robot below is a real ``robot.Robot`` (so every command goes through the real safety layer) that
tracks its targets perfectly and logs what it was sent; the policies encode (chunk, index) in the actions so
the robot's own log says which chunk index ran on which tick.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from fp3.runner import ActionChunk, Runner, RunnerConfig
from robot import panda
from robot.env import EnvConfig, RobotEnv
from robot.geometry import make_pose, rotation_angle
from robot.robot import Robot
from robot.types import Action, RobotState

R_DOWN = np.diag([1.0, -1.0, -1.0])
START = np.array([0.4, 0.0, 0.4])
TICK_NS = 66_666_667


class FakeRobot(Robot):
    """Perfect tracking: the state after a command is its (filtered) target; one tick of time per command."""

    advances_own_time = True

    def __init__(self, *, step_sleep: float = 0.0) -> None:
        super().__init__(name="fake robot")
        self.T = make_pose(R_DOWN, START)
        self.g = 0.0
        self.t_ns = 0
        self.step_sleep = step_sleep
        self.sent: list[Action] = []
        self.sent_ns: list[int] = []
        self.halts = 0

    def _connect(self) -> None: ...

    def _disconnect(self) -> None: ...

    def _read_state(self) -> RobotState:
        return RobotState(
            joint_positions=panda.HOME_JOINT_POSITIONS.copy(),
            joint_velocities=np.zeros(7),
            T_base_flange=self.T.copy(),
            gripper_position=self.g,
            timestamp_ns=self.t_ns,
        )

    def _send(self, action: Action, state: RobotState) -> None:
        self.sent.append(action)
        self.sent_ns.append(time.monotonic_ns())
        self.T = action.T_base_flange.copy()
        self.g = action.gripper_position
        self.t_ns += TICK_NS
        if self.step_sleep:
            time.sleep(self.step_sleep)

    def _home(self) -> None: ...

    def _halt(self) -> None:
        self.halts += 1


def make_env(step_sleep: float = 0.0) -> RobotEnv:
    return RobotEnv(
        robot=FakeRobot(step_sleep=step_sleep), cameras=[], mounts={}, config=EnvConfig(realtime=False)
    )


class CodedPolicy:
    """Chunk k (1-based, by call) moves along +x in time, sits at y = offset * k, and codes its index in the
    gripper: ``gripper[i] = i / 15``. Optionally sleeps, stalls on a call, or fails."""

    def __init__(
        self, *, latency: float = 0.0, offset: float = 0.0, stall_on: int | None = None, fail: bool = False
    ) -> None:
        self.latency = latency
        self.offset = offset
        self.stall_on = stall_on
        self.release = threading.Event()
        self.fail = fail
        self.calls: list[tuple[int, int]] = []  # (newest obs timestamp, oldest obs timestamp)
        self.returned_ns: list[int] = []

    def reset(self) -> None:
        self.calls.clear()

    def predict_chunk(self, history, instruction):  # noqa: ANN001, ANN201
        k = len(self.calls) + 1
        self.calls.append((history[-1].robot.timestamp_ns, history[0].robot.timestamp_ns))
        if self.fail:
            raise RuntimeError("scripted failure")
        if self.stall_on == k:
            self.release.wait(10.0)
        if self.latency:
            time.sleep(self.latency)
        obs_tick = history[-1].robot.timestamp_ns // TICK_NS
        i = np.arange(16)
        ticks = obs_tick + i - 1
        T = np.stack([make_pose(R_DOWN, START + [0.002 * t, self.offset * k, 0.0]) for t in ticks])
        self.returned_ns.append(time.monotonic_ns())
        return ActionChunk(T_base_flange=T, gripper=i / 15.0)


def decode(action: Action) -> int:
    return int(round(action.gripper_position * 15))


def _witness_posts(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """When the runner's inference worker posts each result (``time.monotonic_ns()``, in post order), seen from
    outside the runner's records. The worker builds a result under the lock the loop takes results under, so a
    result posted before a tick's ``checked_ns`` was there to take. (The policy's own return time is no witness:
    a preempted worker posts an unbounded while after the policy returned.)"""
    from fp3.runner import loop

    posted: list[int] = []

    class Witnessed(loop._Result):
        def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
            super().__init__(*args, **kwargs)
            posted.append(time.monotonic_ns())

    monkeypatch.setattr(loop, "_Result", Witnessed)
    return posted


def test_sync_executes_exactly_indices_1_to_8_of_each_chunk() -> None:
    env = make_env()
    policy = CodedPolicy()
    with env:
        runner = Runner(env, policy, RunnerConfig(mode="sync", max_steps=40))
        result = runner.run_episode("push the ball")
    robot = env.robot
    assert result.state == "done" and result.ticks == 40 and result.holds == 0
    assert [decode(a) for a in robot.sent] == list(range(1, 9)) * 5
    # A new chunk every 8 ticks, each predicted from the observations of ticks (t-1, t).
    assert [c[0] // TICK_NS for c in policy.calls] == [0, 8, 16, 24, 32]
    assert [c[1] // TICK_NS for c in policy.calls] == [
        0,
        7,
        15,
        23,
        31,
    ]  # the first tick repeats its observation
    # Index i of a chunk made at tick t lands on tick t + i - 1: the executed x follows the time axis exactly.
    x = np.array([a.T_base_flange[0, 3] for a in robot.sent])
    np.testing.assert_allclose(x, START[0] + 0.002 * np.arange(40), atol=1e-12)
    assert all(r.report.ok for r in runner.records)


def test_chunk_agent_plays_the_same_indices_through_run_episode() -> None:
    from fp3.runner import ChunkAgent
    from robot.env import run_episode

    env = make_env()
    policy = CodedPolicy()
    agent = ChunkAgent(policy)
    with env:
        agent.reset()
        assert run_episode(env, agent, max_steps=24) == 24
    assert [decode(a) for a in env.robot.sent] == list(range(1, 9)) * 3
    assert [c[0] // TICK_NS for c in policy.calls] == [0, 8, 16]


def test_async_always_executes_the_newest_chunk_and_never_jumps(monkeypatch: pytest.MonkeyPatch) -> None:
    env = make_env(step_sleep=0.015)
    policy = CodedPolicy(latency=0.02, offset=0.03)  # each chunk 3 cm off the last: a jump to smooth out
    cfg = RunnerConfig(mode="async", max_steps=90)
    posted_ns = _witness_posts(monkeypatch)
    with env:
        runner = Runner(env, policy, cfg)
        result = runner.run_episode("")
    robot = env.robot
    assert result.state == "done" and result.chunks >= 8
    # Each result was posted after the policy returned it, in order.
    assert len(posted_ns) == len(policy.returned_ns)
    assert all(r <= p for r, p in zip(policy.returned_ns, posted_ns, strict=True))
    ready = {c.chunk_id: c.ready_ns for c in runner.chunks}
    for rec in runner.records:
        if rec.chunk_id == 0:
            continue
        newest_ready = max(k for k, t in ready.items() if t <= rec.checked_ns)
        assert rec.chunk_id == newest_ready, (
            f"tick {rec.tick} ran chunk {rec.chunk_id}, newest was {newest_ready}"
        )
        # Independent of the runner's bookkeeping: every chunk posted before the loop last took results.
        posted = [k + 1 for k, t in enumerate(posted_ns) if t < rec.checked_ns]
        assert not posted or rec.chunk_id >= max(posted)
    # The arm never waits after the first chunk: no held tick.
    first = next(r.tick for r in runner.records if r.chunk_id)
    assert all(not r.hold for r in runner.records[first:])
    # The index run on each tick is the one meant for it: 1 + (tick - the chunk's observation tick).
    obs_tick = {k + 1: c[0] // TICK_NS for k, c in enumerate(policy.calls)}
    n_plain = 0
    for rec, sent in zip(runner.records, robot.sent, strict=True):
        if rec.chunk_id and rec.blend_weight == 0 and not rec.limited:
            assert decode(sent) == rec.chunk_index  # what the robot got is that chunk's action
            n_plain += 1
        if rec.chunk_id:
            assert rec.chunk_index == 1 + rec.tick - obs_tick[rec.chunk_id]
    assert n_plain > 30
    # No step between consecutive commands exceeds the safety bounds, though the chunks jump 3 cm.
    steps = [
        np.linalg.norm(b.T_base_flange[:3, 3] - a.T_base_flange[:3, 3])
        for a, b in zip(robot.sent, robot.sent[1:])
    ]
    assert max(steps) <= cfg.max_step_translation + 1e-9
    ys = np.array([a.T_base_flange[1, 3] for a in robot.sent])
    assert np.max(np.abs(np.diff(ys))) < 0.03 * 0.5, (
        "the blend should spread each 3 cm switch over several ticks"
    )


def test_async_a_switch_during_a_blend_continues_from_the_blended_command(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A chunk that arrives while the last switch is still blending (what a late chunk causes: the next one is
    asked for at once) blends from the command the old plan would send now, not from the old chunk's raw target
    (that jumps by the blend still to go). The arrivals are made deterministic: chunk 2 is adopted on tick 6,
    chunk 3 on tick 7."""
    gates = {2: threading.Event(), 3: threading.Event()}

    class Gated(CodedPolicy):
        def predict_chunk(self, history, instruction):  # noqa: ANN001, ANN202
            k = len(self.calls) + 1
            if k in gates:
                assert gates[k].wait(10.0), f"chunk {k} was never released"
            return super().predict_chunk(history, instruction)

    env = make_env()
    policy = Gated(offset=0.03)  # chunk k sits at y = 0.03 k
    posted_ns = _witness_posts(monkeypatch)
    # Lead 8: the next chunk is asked for as soon as the last one is adopted.
    cfg = RunnerConfig(mode="async", max_steps=9, async_lead_ticks=8)

    def on_tick(rec, obs, current):  # noqa: ANN001, ANN202
        for tick, k in ((5, 2), (6, 3)):  # released and posted before the next tick takes results
            if rec.tick == tick:
                gates[k].set()
                deadline = time.monotonic() + 10.0
                while len(posted_ns) < k:
                    assert time.monotonic() < deadline, f"chunk {k} was not posted"
                    time.sleep(0.001)

    with env:
        runner = Runner(env, policy, cfg, on_tick=on_tick)
        runner.run_episode("")
    assert [r.chunk_id for r in runner.records[5:8]] == [1, 2, 3]
    y = [a.T_base_flange[1, 3] for a in env.robot.sent]
    # By hand (blend_ticks 4: weights 4/5, 3/5, ...): tick 6 is 1/5 of the way from chunk 1 (0.03) to chunk 2
    # (0.06); on tick 7 chunk 2's plan would send 0.06 - 3/5 * 0.03 = 0.042, and the command is 1/5 of the way
    # from there to chunk 3 (0.09). Blending from chunk 2's raw 0.06 instead would send 0.066: a 3 cm step.
    np.testing.assert_allclose(y[5:8], [0.03, 0.036, 0.0516], atol=1e-12)


def test_async_step_limiter_bounds_a_large_switch() -> None:
    env = make_env(step_sleep=0.01)
    policy = CodedPolicy(latency=0.015, offset=0.2)  # 20 cm between chunks, no blending
    cfg = RunnerConfig(mode="async", max_steps=40, blend_ticks=0)
    with env:
        runner = Runner(env, policy, cfg)
        runner.run_episode("")
    sent = env.robot.sent
    d = [np.linalg.norm(b.T_base_flange[:3, 3] - a.T_base_flange[:3, 3]) for a, b in zip(sent, sent[1:])]
    r = [rotation_angle(a.T_base_flange[:3, :3].T @ b.T_base_flange[:3, :3]) for a, b in zip(sent, sent[1:])]
    assert max(d) == pytest.approx(cfg.max_step_translation, abs=1e-9)
    assert max(r) <= cfg.max_step_rotation + 1e-9
    assert any(rec.limited for rec in runner.records)


def test_watchdog_holds_the_pose_when_the_policy_stalls(caplog: pytest.LogCaptureFixture) -> None:
    env = make_env(step_sleep=0.005)
    policy = CodedPolicy(stall_on=2)
    messages: dict[int, str] = {}

    def on_tick(rec, obs, current):  # noqa: ANN001, ANN202
        messages[rec.tick] = runner.message
        if rec.tick == 40:
            policy.release.set()

    with env, caplog.at_level(logging.WARNING, logger="fp3.runner.loop"):
        runner = Runner(env, policy, RunnerConfig(mode="async", max_steps=70), on_tick=on_tick)
        result = runner.run_episode("")
    recs = runner.records
    held = [r for r in recs if r.hold]
    assert held, "the stalled policy must make the watchdog hold"
    # Chunk 1 runs to its last index (15) while chunk 2 is late, then the pose is held.
    assert max(r.chunk_index for r in recs if r.chunk_id == 1) == 15
    sent = env.robot.sent
    for r in held:
        assert np.allclose(sent[r.tick].T_base_flange, sent[r.tick - 1].T_base_flange), "a hold must not move"
        assert "watchdog" in messages[r.tick]
    assert any("watchdog" in m.message for m in caplog.records)
    # Released at tick 40: chunks flow again and the arm moves.
    assert any(r.chunk_id >= 2 for r in recs if r.tick > 40)
    assert not recs[-1].hold and result.state == "done"


def test_sync_watchdog_discards_a_late_chunk_and_replans() -> None:
    env = make_env(step_sleep=0.005)
    policy = CodedPolicy(stall_on=2)
    # Chunks 1 and 3 must arrive within the timeout, however loaded the machine: a generous one (the default),
    # which the stalled chunk 2 still exceeds (it is released from tick 15, after the loop gave up on it).
    cfg = RunnerConfig(mode="sync", max_steps=40, inference_timeout_s=2.0)

    def on_tick(rec, obs, current):  # noqa: ANN001, ANN202
        if rec.tick == 15:
            policy.release.set()

    with env:
        runner = Runner(env, policy, cfg, on_tick=on_tick)
        result = runner.run_episode("")
    recs = runner.records
    assert [r.chunk_index for r in recs[:8]] == list(range(1, 9))
    assert all(r.hold for r in recs[8:16])
    assert result.holds >= 8
    # The late chunk (from tick 8's observation) is never executed; a fresh one starts again at index 1.
    assert 2 not in {r.chunk_id for r in recs}
    resumed = [r for r in recs if r.chunk_id >= 3]
    assert resumed and resumed[0].chunk_index == 1
    assert [r.chunk_index for r in resumed[:8]] == list(range(1, 9))


def test_repeated_inference_failures_hold_then_end_the_episode() -> None:
    env = make_env()
    policy = CodedPolicy(fail=True)
    with env:
        runner = Runner(env, policy, RunnerConfig(mode="sync", max_steps=50, max_consecutive_failures=3))
        result = runner.run_episode("")
    assert result.state == "error" and "scripted failure" in result.message
    assert len(policy.calls) == 3
    start = make_pose(R_DOWN, START)
    assert all(np.allclose(a.T_base_flange, start) for a in env.robot.sent), "the arm must not move"


def test_a_too_short_chunk_is_a_failure_not_a_crash() -> None:
    class Short(CodedPolicy):
        def predict_chunk(self, history, instruction):  # noqa: ANN001, ANN202
            full = super().predict_chunk(history, instruction)
            return ActionChunk(T_base_flange=full.T_base_flange[:5], gripper=full.gripper[:5])

    env = make_env()
    with env:
        runner = Runner(env, Short(), RunnerConfig(mode="sync", max_steps=20))
        result = runner.run_episode("")
    assert result.state == "error" and "returned 5 actions" in result.message
    assert all(r.hold for r in runner.records)


def test_emergency_stop_from_another_thread_halts_within_one_tick() -> None:
    env = make_env(step_sleep=0.01)
    policy = CodedPolicy()
    stamp: list[int] = []

    def press() -> None:
        time.sleep(0.25)
        runner.emergency_stop("test")

    with env:
        # Stamped as the stop latches (emergency_stop has raised the runner's flag just before): a stamp taken in
        # press() before the call would count the ticks a preempted presser thread let run before it pressed.
        latch = env.robot.safety.latch_stop

        def stamped_latch(reason: str) -> None:
            stamp.append(time.monotonic_ns())
            latch(reason)

        env.robot.safety.latch_stop = stamped_latch
        runner = Runner(env, policy, RunnerConfig(mode="sync", max_steps=500))
        presser = threading.Thread(target=press)
        presser.start()
        result = runner.run_episode("")
        presser.join(timeout=5)
        assert result.state == "estopped"
        after = [r for r in runner.records if r.decided_ns > stamp[0]]
        assert len(after) <= 1
        assert all(r.report.refused for r in after)
        n_sent = len(env.robot.sent)
        accepted_after = [t for t in env.robot.sent_ns if t > stamp[0]]
        assert len(accepted_after) <= 1  # at most the command already inside the safety layer when pressed
        assert env.robot.halts >= 1 and env.robot.safety.stopped
        # Latched: a new episode refuses to start, and a direct command is refused.
        assert runner.run_episode("").state == "estopped"
        report = env.robot.command(
            Action(T_base_flange=make_pose(R_DOWN, START + 0.05), gripper_position=0.0)
        )
        assert report.refused and "stop latched" in report.refused
        assert len(env.robot.sent) == n_sent + 1 and np.allclose(
            env.robot.sent[-1].T_base_flange, env.robot.T
        )


def test_session_maps_the_viewer_controls() -> None:
    from fp3.runner import RunSession
    from viewer.server import ViewerCommand

    env = make_env(step_sleep=0.002)
    policy = CodedPolicy()
    with env:
        session = RunSession(env, policy, RunnerConfig(mode="sync", max_steps=10_000), home_on_start=False)
        seen: list[str] = []

        def on_tick(rec, obs, current):  # noqa: ANN001, ANN202
            seen.append(session.runner.state)
            if rec.tick == 20:
                session.handle_command(ViewerCommand("pause"))
            if rec.tick == 40:
                session.handle_command(ViewerCommand("start"))
            if rec.tick == 60:
                session.handle_command(ViewerCommand("stop"))

        inner = session.runner.on_tick
        session.runner.on_tick = lambda *a: (inner(*a), on_tick(*a))[1]
        session.handle_command(ViewerCommand("start", instruction="from the page"))
        session.serve("from the command line", autostart=False, linger=False)
    (result,) = session.results
    assert result.state == "stopped" and result.ticks == 61
    assert session.runner.instruction == "from the page"
    held = [r.tick for r in session.runner.records if r.hold == "paused"]
    assert held == list(range(21, 41))
    assert "paused" in seen and seen[-1] == "running"
    # Paused ticks do not move the arm; after resuming, a fresh chunk starts at index 1.
    sent = env.robot.sent
    assert all(np.allclose(sent[t].T_base_flange, sent[20].T_base_flange) for t in held)
    assert session.runner.records[41].chunk_index == 1


def test_emergency_stop_halts_the_twin() -> None:
    """On the MuJoCo twin: the arm is moving; after the e-stop no command moves it and it comes to rest."""
    from fp3.runner import ScriptedCirclePolicy
    from robot.sim import Twin, TwinConfig

    with Twin(TwinConfig(width=64, height=36)) as twin, twin.env() as env:
        positions: list[np.ndarray] = []

        def on_tick(rec, obs, current):  # noqa: ANN001, ANN202
            positions.append(twin.data.site("flange").xpos.copy())
            if rec.tick == 45:
                runner.emergency_stop("test")

        runner = Runner(
            env, ScriptedCirclePolicy(), RunnerConfig(mode="sync", max_steps=200), on_tick=on_tick
        )
        result = runner.run_episode("")
        assert result.state == "estopped" and result.ticks == 46
        speed_before = np.linalg.norm(positions[-1] - positions[-2]) * 15
        assert speed_before > 0.01, "the arm should have been moving when the stop was pressed"
        p_stop = twin.data.site("flange").xpos.copy()
        for _ in range(15):  # one more second of commands, all refused
            report = env.step(
                Action(T_base_flange=make_pose(R_DOWN, p_stop + [0.05, 0, 0]), gripper_position=1.0)
            )
            assert report.refused
        drift = np.linalg.norm(twin.data.site("flange").xpos - p_stop)
        assert drift < 0.01, f"the flange drifted {drift * 1000:.1f} mm after the stop"
        assert np.max(np.abs(twin.data.qvel[:7])) < 0.02


def test_a_checkpoint_gets_its_training_datas_clouds(tmp_path):
    """The crop box and point count the data was converted with come back from the checkpoint's extra.json;
    a checkpoint that records none gets FP3's default (the released 1 m box, 4000 points)."""
    import json

    from fp3.perception import PerceptionConfig
    from fp3.runner.policies import PolicyUnavailableError, checkpoint_perception

    (tmp_path / "extra.json").write_text(
        json.dumps(
            {
                "perception": {
                    "n_points": 2000,
                    "crop_min": [-1.0, -1.0, 0.01],
                    "crop_max": [1.0, 1.0, 1.0],
                    "seed": 0,
                }
            }
        )
    )
    got = checkpoint_perception(tmp_path)
    assert got == PerceptionConfig(n_points=2000, crop_min=(-1.0, -1.0, 0.01), crop_max=(1.0, 1.0, 1.0))
    (tmp_path / "extra.json").write_text(json.dumps({"step": 5, "perception": None}))
    assert checkpoint_perception(tmp_path) == PerceptionConfig()
    assert checkpoint_perception(tmp_path / "elsewhere") == PerceptionConfig()
    (tmp_path / "extra.json").write_text(json.dumps({"perception": {"n_points": 10, "colour_space": "hsv"}}))
    with pytest.raises(PolicyUnavailableError, match="colour_space"):
        checkpoint_perception(tmp_path)
