"""What fp3 eval records per trial beside its outcome (issue 24, items 1 and 6): the furthest phase from the
twin's ground truth, the closest gripper-object distance, the gripper command's first close and crossings,
the chunks' jerk; and a trial whose policy never produced a chunk, an error counted apart."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from fp3.evaluation import EvalConfig, Evaluation, TrialResult, markdown_table
from fp3.evaluation.metrics import GripperCommands, chunk_jerk_mm, mean_chunk_jerk_mm
from fp3.evaluation.policies import HoldPolicy
from fp3.evaluation.protocol import NO_CHUNK, load_trials
from robot.chunk import ActionChunk
from robot.sim.tasks import PHASES, PhaseTracker, get_task
from teleop.experts import ExpertChunkPolicy, make_expert, waypoint_action

# ---------------------------------------------------------------------------------------------- helpers


def _config(task: str, *, seconds: float, trials: int = 1, **kw) -> EvalConfig:
    return EvalConfig(
        task=task,
        trials=trials,
        trials_per_scene=1,
        settings=("in_domain",),
        max_seconds=seconds,
        cameras=(),
        **kw,
    )


def never_close(path):
    return [dataclasses.replace(w, gripper_position=0.0) for w in path]


def until(label):
    """The expert's path up to the end of the waypoint ``label``; then it holds there (the last waypoint's
    pose and gripper), as a policy that stops at that phase would."""

    def edit(path):
        labels = [w.label for w in path]
        return path[: labels.index(label) + 1]

    return edit


def expert_factory(task_name: str, edit=None, plans: list | None = None, policies: list | None = None):
    task = get_task(task_name)

    def factory(twin, rng):
        expert = make_expert(task, twin, rng)
        plan = expert.plan

        def planned():
            path = plan() if edit is None else edit(plan())
            if plans is not None:
                plans.append(path)
            return path

        expert.plan = planned
        policy = ExpertChunkPolicy(expert)
        if policies is not None:
            policies.append(policy)
        return policy

    return factory


class Zigzag:
    """Holds the newest pose, its chunk's positions zigzagging ``amplitude`` m up and down from one index to
    the next, the gripper 0, 1, 0, 1, ...: every interior step's second difference is 2 x amplitude, and
    every executed action crosses 0.5."""

    def __init__(self, amplitude: float, pred_horizon: int = 16) -> None:
        self.amplitude, self.pred_horizon = amplitude, pred_horizon

    def reset(self) -> None:
        pass

    def predict_chunk(self, history, instruction):
        T = np.repeat(history[-1].robot.T_base_flange[None], self.pred_horizon, axis=0)
        T[:, 2, 3] += self.amplitude * (np.arange(self.pred_horizon) % 2)
        return ActionChunk(T_base_flange=T, gripper=(np.arange(self.pred_horizon) % 2).astype(float))


class Broken:
    """A policy whose every chunk fails (a checkpoint that cannot run here)."""

    def reset(self) -> None:
        pass

    def predict_chunk(self, history, instruction):
        raise ValueError("point_clouds['wrist'] must be (1, N, 6), got (2, 256, 6)")


# ---------------------------------------------------------------------------------------------- the measures


def test_chunk_jerk_by_hand():
    def chunk(p):
        T = np.repeat(np.eye(4)[None], len(p), axis=0)
        T[:, :3, 3] = p
        return ActionChunk(T_base_flange=T, gripper=np.zeros(len(p)))

    i = np.arange(16.0)[:, None]
    assert chunk_jerk_mm(chunk(0.01 * i * [1.0, -2.0, 0.5])) == pytest.approx(0.0, abs=1e-9)  # constant speed
    # p = a i^2 / 2 along a unit direction: every second difference is a (here 3 mm)
    d = np.array([2.0, 3.0, 6.0]) / 7.0
    assert chunk_jerk_mm(chunk(0.003 * i**2 / 2 * d)) == pytest.approx(3.0)
    # a step of 1 cm at index 5 only: second differences of 1 cm at indices 5 and 6, of the 14 interior ones
    step = np.where(i >= 6, 0.01, 0.0) * [1.0, 0.0, 0.0]
    assert chunk_jerk_mm(chunk(step)) == pytest.approx(2 * 10.0 / 14)
    assert chunk_jerk_mm(chunk(np.zeros((2, 3)))) == 0.0
    assert mean_chunk_jerk_mm([]) is None
    assert mean_chunk_jerk_mm([chunk(step), chunk(0.003 * i**2 / 2 * d)]) == pytest.approx((20 / 14 + 3) / 2)


def test_gripper_crossings_by_hand():
    g = GripperCommands()
    for tick, command in enumerate([0.0, 0.2, 0.5, 0.9, 0.49, 0.6, 1.0, 0.0]):
        g.add(tick, command)
    assert (g.crossings, g.first_close_tick) == (4, 2)  # up at 2 (0.5 counts as closed), down 4, up 5, down 7
    never = GripperCommands()
    for tick in range(5):
        never.add(tick, 0.3)
    assert (never.crossings, never.first_close_tick) == (0, -1)


# ---------------------------------------------------------------------------------------------- the phases


@pytest.mark.parametrize("task_name, seconds", [("clean_table", 8.0), ("stand_up_cup", 10.0)])
def test_the_expert_reaches_every_phase_in_order(task_name, seconds, monkeypatch, tmp_path):
    trackers: list[PhaseTracker] = []
    original = PhaseTracker.__init__

    def tracked(self, task, twin):
        original(self, task, twin)
        trackers.append(self)

    monkeypatch.setattr(PhaseTracker, "__init__", tracked)
    plans: list = []
    policies: list = []
    evaluation = Evaluation(
        _config(task_name, seconds=seconds),
        expert_factory(task_name, plans=plans, policies=policies),
        out=tmp_path,
    )
    (r,) = evaluation.run()
    assert r.success and r.furthest_phase == "success" and r.end_state == "success"
    (tracker,) = trackers
    ticks = [tracker.first_tick[p] for p in PHASES[:-1]]
    assert ticks == sorted(ticks) and ticks[0] > 0 and ticks[-1] < r.ticks
    # the expert's own timing: it touches at the close (tick 40 from home, as the demos), closes once, opens once
    assert r.closest_distance_mm == 0.0
    assert (r.first_close_tick, r.gripper_crossings) == (40, 2)
    # its jerk, computed from the plan alone: sync chunk k is predicted at tick 8 k and holds ticks 8 k - 1 ..
    # 8 k + 14 of the path (from the pose the policy started at)
    (path,) = plans
    (policy,) = policies
    hz = tracker.twin.config.control_hz
    expected = []
    for k in range(r.chunks):
        ticks_k = [max(8 * k - 1 + j, 0) for j in range(16)]
        p = np.array([waypoint_action(path, policy._start, t, hz).T_base_flange[:3, 3] for t in ticks_k])
        expected.append(np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1).mean() * 1e3)
    assert r.chunks == -(-r.ticks // 8)
    assert r.chunk_jerk_mm == pytest.approx(float(np.mean(expected)), abs=2e-3)
    assert 0.5 < r.chunk_jerk_mm < 3.0  # the demos' 1.5 mm
    # and the written record carries it all
    (row,) = list(csv.DictReader(open(tmp_path / "trials.csv")))
    assert (row["furthest_phase"], row["first_close_tick"], row["gripper_crossings"], row["chunks"]) == (
        "success",
        "40",
        "2",
        str(r.chunks),
    )


CASES = [
    ("clean_table", None, 8.0, "success"),
    ("clean_table", never_close, 8.0, "reached"),
    ("clean_table", until("close"), 5.0, "grasped"),
    ("clean_table", until("lift"), 6.0, "lifted"),
    ("clean_table", until("lower"), 7.0, "over_target"),
    ("stand_up_cup", never_close, 6.0, "reached"),
    ("stand_up_cup", until("lift"), 6.0, "lifted"),
    ("stand_up_cup", until("turn upright"), 8.0, "over_target"),
]


@pytest.mark.parametrize("task_name, edit, seconds, phase", CASES)
def test_a_policy_stops_at_its_phase(task_name, edit, seconds, phase):
    """The expert made to stop at a known phase (never closing; holding once closed, lifted, over the target)
    gets exactly that far."""
    (r,) = Evaluation(_config(task_name, seconds=seconds), expert_factory(task_name, edit)).run()
    assert r.furthest_phase == phase
    assert r.success == (phase == "success")
    if edit is never_close:
        assert (r.first_close_tick, r.gripper_crossings) == (-1, 0)
        assert r.closest_distance_mm <= 25.0
    elif phase != "success":
        assert (r.first_close_tick, r.gripper_crossings) == (40, 1)  # closed at tick 40, never opened


def test_the_hold_policy_reaches_nothing(tmp_path):
    (r,) = Evaluation(_config("clean_table", seconds=1.0), lambda twin, rng: HoldPolicy(), out=tmp_path).run()
    assert (r.furthest_phase, r.first_close_tick, r.gripper_crossings, r.chunk_jerk_mm) == (
        "none",
        -1,
        0,
        0.0,
    )
    assert r.closest_distance_mm > 25.0 and r.chunks == 2  # 15 ticks, 8 per chunk
    md = (tmp_path / "results.md").read_text()
    assert "| Clean Table | In-domain | 1 | 0 (0%) | 0 (0%) | 0 (0%) | 0 (0%) | 0 (0%) | 0 |" in md


def test_a_known_jerk_and_crossings_are_recorded(tmp_path):
    (r,) = Evaluation(
        _config("clean_table", seconds=1.0), lambda twin, rng: Zigzag(0.004), out=tmp_path
    ).run()
    assert r.chunk_jerk_mm == pytest.approx(8.0)  # 2 x 4 mm on every interior step of every chunk
    # executed indices 1..8 of each chunk: 1, 0, 1, ... and 0 -> 1 across a switch: every tick crosses
    assert (r.ticks, r.gripper_crossings, r.first_close_tick) == (15, 15, 0)
    (line,) = (tmp_path / "trials.jsonl").read_text().splitlines()
    assert json.loads(line)["chunk_jerk_mm"] == pytest.approx(8.0)


# ---------------------------------------------------------------------------------------------- no chunk


def test_a_trial_without_a_chunk_is_an_error_counted_apart(tmp_path):
    task = get_task("clean_table")
    broken = task.train_scenes[7].scene_id

    def factory(twin, rng):
        return Broken() if twin.task_scene.scene_id == broken else HoldPolicy()

    config = EvalConfig(
        task="clean_table", trials=2, trials_per_scene=1, settings=("in_domain",), max_seconds=1.0, cameras=()
    )
    results = Evaluation(config, factory, out=tmp_path, policy_name="mixed").run()
    held, failed = results
    assert (held.end_state, held.chunks) == ("done", 2)
    assert (failed.end_state, failed.chunks, failed.success, failed.no_chunk) == (NO_CHUNK, 0, False, True)
    assert "inference failures in a row" in failed.message and failed.chunk_jerk_mm is None
    md = (tmp_path / "results.md").read_text()
    # one scored trial (the hold's failure), the error beside it, not in the denominator
    assert "| Clean Table | mixed | 0% (0/1) [0, 79] + 1 no-chunk error |" in md
    assert "1 of 2 trials ended without a single chunk" in md
    assert "| Clean Table | In-domain | 1 | 0 (0%) |" in md and md.count("| 1 |\n") >= 1
    (row,) = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert (row["successes"], row["trials"], row["no_chunk"]) == ("0", "1", "1")
    rows = list(csv.DictReader(open(tmp_path / "trials.csv")))
    assert [r["end_state"] for r in rows] == ["done", NO_CHUNK] and rows[1]["chunks"] == "0"


def test_fp3_eval_exits_nonzero_when_no_trial_got_a_chunk(tmp_path, capsys, monkeypatch):
    from fp3.commands import eval as eval_command

    monkeypatch.setattr(
        eval_command, "_policy_factory", lambda config: ((lambda twin, rng: Broken()), "broken")
    )
    config = eval_command.Config(
        policy="hold",
        trials=2,
        trials_per_scene=1,
        max_seconds=1.0,
        settings=("in_domain",),
        out=str(tmp_path),
    )
    assert eval_command.main(config) == 1
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("fp3 eval:")]
    assert len(err) == 1 and err[0].startswith("fp3 eval: every trial (2/2) ended without a chunk")
    assert "point_clouds['wrist']" in err[0]
    assert "no scored trial (2 no-chunk errors)" in (tmp_path / "results.md").read_text()
    # a policy that runs exits 0 on the same trials
    monkeypatch.setattr(
        eval_command, "_policy_factory", lambda config: ((lambda twin, rng: HoldPolicy()), "hold")
    )
    assert eval_command.main(dataclasses.replace(config, overwrite=True)) == 0


# ---------------------------------------------------------------------------------------------- old records


OLD_RECORD = {  # a trials.jsonl line written before the new fields (the shipped checkpoint's first table)
    "task": "clean_table",
    "setting": "in_domain",
    "scene_id": "clean_table_train_01",
    "object_id": "white_paper_ball",
    "trial": 0,
    "seed": 2968811710,
    "success": False,
    "ticks": 450,
    "sim_seconds": 29.7,
    "end_state": "done",
    "message": "",
    "placement": "{}",
    "wall_seconds": 65.3,
    "rollout": "",
}


def test_old_trials_read_back_with_defaults(tmp_path):
    (tmp_path / "trials.jsonl").write_text(json.dumps(OLD_RECORD) + "\n" + json.dumps(OLD_RECORD) + "\n")
    results = load_trials(tmp_path)
    assert len(results) == 2 and results[0].furthest_phase == "" and results[0].chunks is None
    assert results[0].holds == 0 and not results[0].no_chunk
    md = markdown_table(results)
    assert "| Clean Table | policy | 0% (0/2) [0, 66] |" in md
    assert "| Clean Table | In-domain | 0 of 2 recorded | - | - | - | - | - | 0 |" in md
    new = TrialResult.from_record({**OLD_RECORD, "furthest_phase": "lifted", "unknown_later_field": 1})
    assert new.furthest_phase == "lifted"
    with pytest.raises(ValueError, match="lacks seed"):
        TrialResult.from_record({k: v for k, v in OLD_RECORD.items() if k != "seed"})


def test_the_view_of_an_eval_still_reads_its_trials(tmp_path):
    """fp3 view OUT lists an eval's trials from trials.jsonl; the new fields change nothing there."""
    from fp3.data.replay import read_trials

    (r,) = Evaluation(_config("clean_table", seconds=0.5), lambda twin, rng: HoldPolicy(), out=tmp_path).run()
    (record,) = read_trials(tmp_path)
    assert record["end_state"] == "done" and record["furthest_phase"] == "none"
    assert TrialResult.from_record(record) == r


# ---------------------------------------------------------------------------------------------- fp3 demo


def test_fp3_demo_says_how_far_a_failure_got(capsys, monkeypatch):
    from fp3.commands import demo

    monkeypatch.setattr(
        demo, "_policy", lambda config: (expert_factory("clean_table", until("lift")), "stuck")
    )
    import fp3.evaluation

    # 6 s episodes, not the task's 30
    monkeypatch.setattr(fp3.evaluation, "EvalConfig", lambda **kw: EvalConfig(**{**kw, "max_seconds": 6.0}))
    rc = demo.main(demo.Config(headless=True, episodes=1, policy="expert", realtime=False, progress=False))
    assert rc == 0
    out = capsys.readouterr().out
    (line,) = [x for x in out.splitlines() if x.startswith("[demo] episode 1/1")]
    assert "failure" in line and line.endswith("; got as far as lifting the ball)")
