"""The evaluation harness: Wilson intervals, the trial plan, and the table a fake policy must give."""

from __future__ import annotations

import csv
import io
import json
import sys

import numpy as np
import pytest
from fakes.terminal import FakeTerminal
from scipy.stats import binomtest

from fp3.evaluation import EvalConfig, Evaluation, TrialResult, markdown_table, plan_trials, wilson_interval
from fp3.evaluation.policies import HoldPolicy
from robot.sim.tasks import get_task


@pytest.mark.parametrize("k,n", [(0, 20), (1, 20), (10, 20), (19, 20), (20, 20), (2, 4), (3, 7)])
def test_wilson_matches_scipy(k, n):
    lo, hi = wilson_interval(k, n)
    ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert lo == pytest.approx(ref.low, abs=1e-9) and hi == pytest.approx(ref.high, abs=1e-9)


def test_wilson_by_hand():
    # 2/4: centre (0.5 + z^2/8) / (1 + z^2/4) = 0.5; half-width z sqrt(1/16 + z^2/64) / (1 + z^2/4)
    z = 1.959963984540054
    half = z * np.sqrt(1 / 16 + z * z / 64) / (1 + z * z / 4)
    assert wilson_interval(2, 4) == pytest.approx((0.5 - half, 0.5 + half))
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


def test_plan_is_the_papers_protocol_and_seeded():
    task = get_task("clean_table")
    specs = plan_trials(task, EvalConfig())
    assert len(specs) == 40
    for setting, scenes, picks in (
        ("in_domain", task.train_scenes, [0, 2, 5, 7]),
        ("in_the_wild", task.unseen_scenes, [0, 1, 2, 3]),
    ):
        mine = [s for s in specs if s.setting == setting]
        assert len(mine) == 20
        assert sorted({s.scene_index for s in mine}) == picks
        for i in picks:
            assert [s.trial for s in mine if s.scene_index == i] == [0, 1, 2, 3, 4]
            assert all(s.scene_id == scenes[i].scene_id for s in mine if s.scene_index == i)
    assert len({s.seed for s in specs}) == 40
    assert [s.seed for s in plan_trials(task, EvalConfig())] == [s.seed for s in specs]
    assert not {s.seed for s in plan_trials(task, EvalConfig(seed=1))} & {s.seed for s in specs}


def _result(setting, scene, success, trial=0):
    return TrialResult(
        task="clean_table",
        setting=setting,
        scene_id=scene,
        object_id="o",
        trial=trial,
        seed=trial,
        success=success,
        ticks=1,
        sim_seconds=0.1,
        end_state="",
        message="",
        placement="{}",
        wall_seconds=0.0,
    )


def test_table_layout_and_cells():
    results = [_result("in_domain", "a", i != 3, i) for i in range(20)]
    results += [_result("in_the_wild", "b", i < 16, i) for i in range(20)]
    md = markdown_table(results, policy="fake")
    lines = md.splitlines()
    assert lines[0] == "| Task | Policy | In-domain | In-the-wild |"
    # 19/20: Wilson [76.4, 99.1]; 16/20: [58.4, 91.9]
    assert lines[2] == "| Clean Table | fake | 95% (19/20) [76, 99] | 80% (16/20) [58, 92] |"
    assert lines[3] == "| Clean Table | FP3 (paper, real robot) | 100% (20 trials) | 95% (20 trials) |"


@pytest.mark.slow
def test_fake_policy_gives_the_expected_table(tmp_path):
    """Expert in two scenes, a policy that never moves in the others: the table must say exactly that."""
    from teleop.experts import ExpertChunkPolicy, make_expert

    task = get_task("clean_table")
    good = {task.train_scenes[0].scene_id, task.unseen_scenes[3].scene_id}

    def factory(twin, rng):
        if twin.task_scene.scene_id in good:
            return ExpertChunkPolicy(make_expert(task, twin, rng))
        return HoldPolicy()

    config = EvalConfig(task="clean_table", trials=4, trials_per_scene=2, max_seconds=8.0, cameras=())
    results = Evaluation(config, factory, out=tmp_path, policy_name="fake").run()
    assert len(results) == 8
    by_scene = {}
    for r in results:
        by_scene.setdefault(r.scene_id, []).append(r.success)
    assert by_scene == {
        task.train_scenes[0].scene_id: [True, True],
        task.train_scenes[7].scene_id: [False, False],
        task.unseen_scenes[0].scene_id: [False, False],
        task.unseen_scenes[3].scene_id: [True, True],
    }
    # the hold trials ran to the time limit; the expert's ended once the ball had stayed in the bin
    assert all(r.ticks == 120 for r in results if not r.success)
    assert all(r.ticks < 120 for r in results if r.success)
    lo, hi = wilson_interval(2, 4)
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["setting"], r["successes"], r["trials"]) for r in rows] == [
        ("in_domain", "2", "4"),
        ("in_the_wild", "2", "4"),
    ]
    assert float(rows[0]["ci95_low"]) == pytest.approx(lo, abs=1e-4)
    assert float(rows[1]["ci95_high"]) == pytest.approx(hi, abs=1e-4)
    md = (tmp_path / "results.md").read_text()
    assert "| Clean Table | fake | 50% (2/4) [15, 85] | 50% (2/4) [15, 85] |" in md
    trials = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert len(trials) == 8
    with open(tmp_path / "trials.csv") as f:
        assert len(list(csv.DictReader(f))) == 8
    # every recorded placement is what the trial's seed draws (the run can be reproduced trial by trial)
    from robot.sim import TwinConfig

    spec = plan_trials(task, config)[5]
    with task.make_twin(task.scene(spec.scene_id), TwinConfig(width=64, height=36)) as twin:
        again = task.place(twin, task.scene(spec.scene_id), spec.rng())
    assert json.loads(trials[5]["placement"]) == json.loads(json.dumps(again))
    assert trials[5]["seed"] == spec.seed


def test_fp3_eval_command(tmp_path, capsys):
    from fp3.commands.eval import Config, main

    out = tmp_path / "ev"
    rc = main(
        Config(
            policy="hold",
            trials=1,
            trials_per_scene=1,
            max_seconds=1.0,
            settings=("in_domain",),
            out=str(out),
        )
    )
    assert rc == 0
    with open(out / "results.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert (row["successes"], row["trials"], row["policy"]) == ("0", "1", "hold")
    assert "In-domain" in capsys.readouterr().out
    assert main(Config(checkpoint=str(tmp_path / "missing"))) == 2
    assert main(Config(task="juggle", policy="hold")) == 2
    assert main(Config(policy="checkpoint")) == 2


@pytest.mark.parametrize("where", ["terminal", "pipe", "no-progress"])
def test_fp3_eval_progress(where, tmp_path, capsys, monkeypatch):
    from fp3.commands.eval import Config, main

    term = FakeTerminal() if where != "pipe" else io.StringIO()
    monkeypatch.setattr(sys, "stderr", term)
    config = Config(
        policy="hold",
        trials=2,
        trials_per_scene=1,
        max_seconds=0.5,
        settings=("in_domain",),
        out=str(tmp_path / "ev"),
        progress=where != "no-progress",
    )
    assert main(config) == 0
    drawn = [x.strip() for x in term.getvalue().split("\r") if x.strip()]
    out = capsys.readouterr().out
    assert "[eval]   1/2 in_domain" in out and "[eval]   2/2 in_domain" in out  # the results, on stdout
    if where == "terminal":
        status = [x for x in drawn if x.startswith("[eval] 1/2 trials 50% | ")]
        assert status and ", ETA " in status[0] and status[0].endswith("| 0 succeeded")
        assert drawn[-1].startswith("[eval] 0/2 trials succeeded, ")
    elif where == "pipe":
        (line,) = [x for x in term.getvalue().splitlines() if x.startswith("[eval]")]  # log lines aside
        assert line.startswith("[eval] 0/2 trials succeeded, ") and "\r" not in term.getvalue()
    else:
        assert "[eval]" not in term.getvalue()


@pytest.mark.slow
def test_a_slow_chunk_scores_as_a_fast_one(tmp_path):
    """In sync mode the twin waits for each chunk: a first chunk that takes longer than a real robot's 2 s
    bound (a loaded machine, ``large`` on a CPU) changes nothing of the trial. Was: the chunk was discarded as
    late and the arm held, so the score depended on the machine."""
    import time

    from teleop.experts import ExpertChunkPolicy, make_expert

    task = get_task("clean_table")
    config = EvalConfig(
        task="clean_table", trials=1, trials_per_scene=1, settings=("in_domain",), max_seconds=8.0, cameras=()
    )

    class SlowFirstChunk(ExpertChunkPolicy):
        def predict_chunk(self, history, instruction):
            if not getattr(self, "_slowed", False):
                self._slowed = True
                time.sleep(2.5)
            return super().predict_chunk(history, instruction)

    def run(policy_class):
        def factory(twin, rng):
            return policy_class(make_expert(task, twin, rng))

        (result,) = Evaluation(config, factory).run()
        return result

    fast, slow = run(ExpertChunkPolicy), run(SlowFirstChunk)
    assert fast.success and fast.ticks < 120 and fast.holds == slow.holds == 0
    assert (slow.success, slow.ticks, slow.placement, slow.end_state) == (
        fast.success,
        fast.ticks,
        fast.placement,
        fast.end_state,
    )
