"""Killing ``fp3 collect`` mid-demo loses nothing saved; the killed demo is recoverable; a rerun resumes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fp3.data.raw import RawEpisode
from robot.episode import find_episodes, incomplete_episodes, recover_episode
from teleop.plan import load_plan
from teleop.session import AutoUI, CollectionSession, ScriptedPick, SessionConfig, TwinBackend, count_episodes

PLAN = """
task = "pick_ball"
instruction = "pick up the ball"
demos_per_scene = 2
max_seconds = 15

[[scenes]]
scene_id = "only"
object_id = "red_ball"
"""


def _read_all(path: Path) -> int:
    with RawEpisode(path) as ep:
        for role in ("third_person", "wrist"):
            for t in range(ep.length):
                assert ep.frame(role, t).rgb.shape == (72, 128, 3)
        return ep.length


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_kill_mid_demo_keeps_saved_episodes_and_resume_finishes(tmp_path, sig):
    plan_file = tmp_path / "plan.toml"
    plan_file.write_text(PLAN)
    root = tmp_path / "data"
    log = open(tmp_path / "collect.log", "w")
    cmd = [
        sys.executable,
        "-m",
        "fp3.cli",
        "collect",
        "--robot",
        "sim",
        "--teleop",
        "scripted",
        "--plan",
        str(plan_file),
        "--root",
        str(root),
        "--width",
        "128",
        "--height",
        "72",
        "--scripted-speed",
        "2",
        "--operator",
        "Test Operator",
    ]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, MUJOCO_GL="egl"))
    try:
        deadline = time.monotonic() + 240
        # wait for the first saved episode and the second demo to be under way
        while time.monotonic() < deadline and proc.poll() is None:
            if find_episodes(root, include_failure=True) and incomplete_episodes(root):
                break
            time.sleep(0.05)
        assert proc.poll() is None, (tmp_path / "collect.log").read_text()
        time.sleep(0.8)  # a few steps into the second demo
        proc.send_signal(sig)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    output = (tmp_path / "collect.log").read_text()
    if sig == signal.SIGINT:
        assert proc.returncode == 130, output
        assert "every saved episode is intact" in output
    saved = find_episodes(root, include_failure=True)
    assert len(saved) == 1, output
    assert "success" in saved[0].parts
    assert _read_all(saved[0]) > 10  # the saved episode is whole
    left = incomplete_episodes(root)
    # the killed demo never looks finished: it is still in .incomplete (killed 0.8 s into a 5 s demo)
    assert len(left) == 1, output
    n = 0
    if left:
        # it opens and recovers into a failure with the steps flushed before the kill
        copy = tmp_path / "copy" / ".incomplete" / left[0].name
        copy.parent.mkdir(parents=True)
        import shutil

        shutil.copytree(left[0], copy)
        dest, n = recover_episode(copy, success=False)
        assert "failure" in dest.parts
        print(f"recovered {n} steps after {signal.Signals(sig).name}")
        if n:
            assert _read_all(dest) == n

    if sig != signal.SIGKILL:
        return  # the resume below is the same after either signal; run it once
    # a rerun recovers the interrupted demo as a failure (not counted) and records the one still missing
    plan = load_plan(plan_file)
    backend = TwinBackend(width=128, height=72)
    ui = AutoUI()
    results = CollectionSession(
        plan,
        backend=backend,
        agent=ScriptedPick(backend, speed=2.0),
        ui=ui,
        config=SessionConfig(root=root, operator="Test Operator"),
    ).run()
    assert [r.success for r in results] == [True]
    assert incomplete_episodes(root) == []
    successes, failures = count_episodes(root, "pick_ball")["only"]
    assert successes == 2 and failures == (1 if n else 0)
    if n:
        recovered = [p for p in find_episodes(root, include_failure=True) if "failure" in p.parts]
        with RawEpisode(recovered[0]) as ep:
            assert bool(ep.attrs["fp3_recovered"]) and not ep.success
