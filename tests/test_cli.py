"""The ``fp3`` console script: every subcommand exists, and the demo runs the twin to completion."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from fp3.cli import COMMANDS, main

REQUIRED = {"demo", "collect", "calibrate", "convert", "train", "finetune", "run", "eval", "check-hardware"}


def test_all_required_subcommands_exist():
    assert REQUIRED <= set(COMMANDS)


def test_top_level_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_each_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([name, "--help"])
    assert exit_info.value.code == 0
    assert f"fp3 {name}" in capsys.readouterr().out


def test_unknown_command_is_a_usage_error(capsys):
    assert main(["fly"]) == 2
    assert "unknown command 'fly'" in capsys.readouterr().err


def test_pending_message_is_plain(capsys):
    from fp3.commands._pending import NOT_IMPLEMENTED, not_implemented

    assert not_implemented("thing", issue=99, missing="The thing is not built.") == NOT_IMPLEMENTED
    err = capsys.readouterr().err
    assert "not implemented yet" in err and "#99" in err and "nothing was done" in err


@pytest.mark.slow
def test_demo_runs_the_shipped_checkpoint_headless_and_counts_successes():
    env = dict(os.environ, MUJOCO_GL="egl")
    proc = subprocess.run(
        [sys.executable, "-m", "fp3.cli", "demo", "--headless", "--episodes", "1"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "policy FP3 clean_table_twin, async chunks" in proc.stdout
    assert re.search(r"episode 1/1 clean_table_train_01 / \w+: (SUCCESS|failure), \d+ ticks", proc.stdout), (
        proc.stdout
    )
    assert re.search(r"success: [01]/1 episodes", proc.stdout), proc.stdout
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_demo_with_the_viewer_serves_on_loopback_and_finishes():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, MUJOCO_GL="egl")
    # the scripted expert keeps this about the viewer path, not about the network's success rate
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "fp3.cli",
            "demo",
            "--policy",
            "expert",
            "--episodes",
            "1",
            "--wait-for-browser",
            "0",
            "--linger",
            "0",
            "--port",
            str(port),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "viewer: http://127.0.0.1:" in proc.stdout
    assert "success: 1/1 episodes" in proc.stdout


def test_demo_refuses_a_missing_checkpoint(tmp_path):
    from fp3.commands import demo

    assert demo.main(demo.Config(headless=True, checkpoint=str(tmp_path / "nothing"))) == 2


def test_top_level_help_says_what_demo_and_eval_run():
    # demo runs the shipped trained checkpoint (it once ran a scripted motion, and the help said so)
    demo = COMMANDS["demo"][1]
    assert "shipped trained checkpoint" in demo and "scripted" not in demo
    from fp3.commands import demo as demo_cmd
    from fp3.commands import eval as eval_cmd

    assert "shipped FP3 checkpoint" in demo_cmd.__doc__.splitlines()[0]
    assert demo_cmd.Config().policy == "checkpoint" and demo_cmd.TASK in demo
    # eval scores the expert and the hold floor too
    assert all(p in COMMANDS["eval"][1] for p in ("checkpoint", "expert", "hold"))
    import typing

    hints = typing.get_type_hints(eval_cmd.Config)
    assert set(typing.get_args(hints["policy"])) == {"checkpoint", "expert", "hold"}
