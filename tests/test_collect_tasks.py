"""`fp3 collect --teleop scripted` on one of the twin's tasks uses that task's scenes and expert."""

from __future__ import annotations

import pytest

from fp3.data.raw import RawEpisode


@pytest.mark.slow
def test_scripted_collect_of_clean_table_records_expert_successes(tmp_path):
    from fp3.cli import main

    plan = tmp_path / "plan.toml"
    plan.write_text(
        'task = "clean_table"\ninstruction = "put the paper ball into the bin"\n'
        "n_scenes = 1\ndemos_per_scene = 1\n"
    )
    root = tmp_path / "raw"
    assert (
        main(["collect", "--robot", "sim", "--teleop", "scripted", "--plan", str(plan), "--root", str(root)])
        == 0
    )
    episodes = [p.parent for p in (root / "success").rglob("trajectory.h5")]
    assert len(episodes) == 1
    assert not list(root.glob("failure/**/trajectory.h5"))
    episode = RawEpisode(episodes[0])
    assert episode.instruction == "put the paper ball into the bin"
    assert episode.success is True
    assert episode.length > 30
    # the expert really carried the ball: the commanded gripper closed at some point and opened again
    gripper = episode.action_gripper_position
    assert gripper.max() > 0.9 and gripper[-1] < 0.1
