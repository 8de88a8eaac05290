"""The scripted experts: success on a handful of seeds per task, through the safety layer; and a collection
session with them writing the paper's plan layout (scene by scene) in DROID's raw format."""

from __future__ import annotations

import numpy as np
import pytest

from robot.sim import TwinConfig
from robot.sim.tasks import get_task
from teleop.experts import ExpertChunkPolicy, make_expert, task_backend_and_expert, task_plan


def _run_expert(task, scene, seeds):
    """Successes of the expert over ``seeds`` in ``scene``, each episode driven through ``RobotEnv.step``."""
    results = []
    with task.make_twin(scene, TwinConfig(width=64, height=36)) as twin, twin.env(roles=()) as env:
        for seed in seeds:
            rng = np.random.default_rng(seed)
            task.place(twin, scene, rng)
            env.reset()
            expert = make_expert(task, twin, rng)
            expert.reset()
            assert not task.success(twin)  # nothing is done before the expert acts
            refused = 0
            for _ in range(int(task.max_seconds * 15)):
                report = env.step(expert.act(env.observe()))
                refused += report.refused is not None
                if expert.episode_end() is not None:
                    break
            assert refused == 0
            # the expert's own label agrees with the independent check of the final state
            assert expert.episode_end() == task.success(twin)
            results.append(bool(expert.episode_end()))
    return results


@pytest.mark.slow
@pytest.mark.parametrize("name", ["clean_table", "stand_up_cup"])
def test_expert_succeeds_on_a_handful_of_seeds(name):
    task = get_task(name)
    # a training scene and an unseen one (another object, table and light)
    results = _run_expert(task, task.train_scenes[3], [101, 102, 103]) + _run_expert(
        task, task.unseen_scenes[2], [201, 202]
    )
    assert all(results), results


def test_unknown_expert_is_a_clear_error():
    from robot.sim.tasks import TaskError

    with pytest.raises(TaskError, match="unknown task"):
        make_expert("fold_towel", None)


def test_expert_chunk_policy_matches_the_agent_path():
    """The chunk policy's actions are the agent's actions tick for tick (index To-1 = the newest tick)."""
    task = get_task("clean_table")
    scene = task.train_scenes[0]
    with task.make_twin(scene, TwinConfig(width=64, height=36)) as twin, twin.env(roles=()) as env:
        task.place(twin, scene, np.random.default_rng(1))
        env.reset()
        agent = make_expert(task, twin, np.random.default_rng(1))
        agent.reset()
        policy = ExpertChunkPolicy(make_expert(task, twin, np.random.default_rng(1)))
        policy.reset()
        obs0 = env.observe()
        chunk = policy.predict_chunk([obs0, obs0], "")
        a0 = agent.act(obs0)
        np.testing.assert_allclose(chunk.T_base_flange[1], a0.T_base_flange, atol=1e-12)
        # step the agent 7 ticks, holding the robot still: its tick-k action is chunk index 1 + k
        for k in range(1, 8):
            a = agent.act(obs0)
            np.testing.assert_allclose(chunk.T_base_flange[1 + k], a.T_base_flange, atol=1e-12)
            assert chunk.gripper[1 + k] == a.gripper_position


@pytest.mark.slow
def test_scripted_collection_writes_the_plan(tmp_path):
    """The experts through ``CollectionSession`` (the same loop, safety layer and raw writer as teleop)."""
    from teleop.plan import CollectionPlan
    from teleop.session import AutoUI, CollectionSession, SessionConfig, count_episodes

    full = task_plan("clean_table")
    assert len(full.scenes) == 8 and full.demos_per_scene == 10 and full.total_demos == 80
    plan = CollectionPlan(
        task=full.task,
        instruction=full.instruction,
        scenes=full.scenes[:2],
        demos_per_scene=1,
        max_seconds=full.max_seconds,
    )
    backend, agent = task_backend_and_expert(plan, width=64, height=36, seed=3)
    session = CollectionSession(
        plan,
        backend=backend,
        agent=agent,
        ui=AutoUI(),
        config=SessionConfig(root=tmp_path, teleop="scripted", max_attempts_per_scene=2),
    )
    results = session.run()
    assert [r.success for r in results] == [True, True]
    counts = count_episodes(tmp_path, "clean_table")
    assert counts == {full.scenes[0].scene_id: (1, 0), full.scenes[1].scene_id: (1, 0)}
    import h5py

    from robot.episode import TRAJECTORY_FILE, find_episodes

    episodes = find_episodes(tmp_path)
    assert len(episodes) == 2
    with h5py.File(episodes[0] / TRAJECTORY_FILE, "r") as f:
        assert f["action/cartesian_position"].shape[0] > 50  # every tick of the demo was written
        assert not np.any(f["action/safety_refused"][()])
    # a plan for a task the twin does not have gets no task backend (collect falls back to its pick)
    from teleop.plan import parse_plan

    assert task_backend_and_expert(parse_plan({"task": "pick_ball", "instruction": "pick"})) is None
