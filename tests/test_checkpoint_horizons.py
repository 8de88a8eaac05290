"""Issue 24 item 6: ``fp3 eval``, ``fp3 demo`` and ``fp3 run`` run a checkpoint at the horizons it was trained
with (here obs horizon 1, action horizon 4; the runner's defaults are 2 and 8), and refuse a contradicting
``--action-horizon`` in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def short_checkpoint(tmp_path_factory) -> Path:
    """A random ``twin`` network with To 1 and Ta 4, its targets kept in a box in front of the robot."""
    import torch

    from fp3.model.checkpoint import save_checkpoint
    from fp3.model.config import get_config
    from fp3.model.model import FP3Model
    from fp3.model.normalization import NormStats

    torch.manual_seed(0)
    cfg = get_config("twin").replace(obs_horizon=1, action_horizon=4)
    stats = NormStats(
        action_min=(0.4, -0.1, 0.3, -1, -1, -1, -1, -1, -1, 0.0),
        action_max=(0.5, 0.1, 0.4, 1, 1, 1, 1, 1, 1, 1.0),
    )
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "short", FP3Model(cfg), stats)


def test_the_policy_reports_the_horizons_it_was_trained_with(short_checkpoint):
    from fp3.runner import RunnerConfig
    from fp3.runner.policies import FP3ChunkPolicy, runner_horizons
    from robot.errors import ConfigError

    policy = FP3ChunkPolicy.from_checkpoint(short_checkpoint, device="cpu", zero_language=True)
    assert runner_horizons(policy) == {"obs_horizon": 1, "pred_horizon": 16, "action_horizon": 4}
    assert runner_horizons(policy, action_horizon=2)["action_horizon"] == 2
    with pytest.raises(ConfigError, match="trained to execute 4"):
        runner_horizons(policy, action_horizon=5)
    # a policy that names no horizons (the scripted ones) keeps the runner's defaults
    assert RunnerConfig(**runner_horizons(object())) == RunnerConfig()


@pytest.mark.slow
def test_eval_runs_the_checkpoints_horizons(short_checkpoint, tmp_path, capsys):
    from fp3.cli import main

    out = tmp_path / "ev"
    argv = ["eval", "--checkpoint", str(short_checkpoint), "--trials", "1", "--settings", "in_domain"]
    argv += ["--max-seconds", "2", "--zero-language", "--device", "cpu", "--out", str(out), "--no-progress"]
    assert main(argv) == 0, capsys.readouterr().err
    (trial,) = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
    # 30 ticks at To 1, Ta 4: a chunk every 4 ticks (with To 2 the policy refused its input after 2 ticks)
    assert trial["ticks"] == 30 and trial["end_state"] == "done" and trial["holds"] == 0
    assert trial["chunks"] == 8
    capsys.readouterr()
    rc = main([*argv[:-3], "--out", str(tmp_path / "ev2"), "--action-horizon", "6", "--no-progress"])
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("fp3 eval: ")]
    assert rc == 2 and len(lines) == 1 and "--action-horizon 6" in lines[0] and "4" in lines[0], err
    assert "Traceback" not in err


@pytest.mark.slow
def test_run_executes_the_checkpoints_action_horizon(short_checkpoint, tmp_path, capsys):
    from fp3.commands.run import Config, main
    from fp3.runner import read_rollout

    config = Config(
        checkpoint=str(short_checkpoint),
        max_steps=12,
        viewer=False,
        realtime=False,
        width=96,
        height=54,
        record_dir=str(tmp_path / "rec"),
        record_frames=False,
        device="cpu",
        zero_language=True,
        inference_timeout_s=30.0,
        progress=False,
    )
    assert main(config) == 0, capsys.readouterr().err
    (folder,) = (tmp_path / "rec" / "failure").glob("*/*")
    # To 1: the chunk's index 0 is the current tick; Ta 4: indices 0..3, then a new chunk
    np.testing.assert_array_equal(read_rollout(folder)["policy/chunk_index"], [0, 1, 2, 3] * 3)
    capsys.readouterr()
    assert main(Config(checkpoint=str(short_checkpoint), action_horizon=9, viewer=False, device="cpu")) == 2
    err = capsys.readouterr().err
    assert "fp3 run: --action-horizon 9 contradicts the checkpoint" in err and "Traceback" not in err
