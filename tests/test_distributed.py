"""torchrun on CPU (gloo, 127.0.0.1): 2 processes give the 1-process loss curve at the same global batch."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest
import torch

ARGS = [
    "--model",
    "tiny",
    "--steps",
    "3",
    "--global-batch",
    "4",
    "--micro-batch",
    "2",
    "--noise-samples",
    "4",
    "--optim.lr",
    "1e-3",
    "--optim.warmup-steps",
    "1",
    "--optim.schedule",
    "constant",
    "--num-workers",
    "0",
    "--save-every",
    "3",
    "--log-every",
    "1",
    "--val-every",
    "0",
    "--no-progress",
    "--no-tensorboard",
    # the point/patch dropout draws from each process's RNG; off, so the curves can be compared exactly
    "--model-overrides",
    json.dumps({"point_encoder": {"patch_dropout": 0.0, "point_dropout_max": 0.0}}),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", GLOO_SOCKET_IFNAME="lo", MASTER_ADDR="127.0.0.1")


def _torchrun(nproc: int, target: list[str], *, timeout: int = 240) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes",
        "1",
        "--nproc-per-node",
        str(nproc),
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(_free_port()),
        *target,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=_env(), check=False)


def _losses(run_dir) -> list[float]:
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [x["train/loss"] for x in lines if "train/loss" in x]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The data and the 1-process run (micro-batch 2, two accumulation steps: the global batch 4)."""
    from fp3.training.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("dist")
    manifest = write_synthetic_dataset(root / "data", n_train=3, n_val=1, length=12, n_points=64)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "fp3.cli",
            "train",
            *ARGS,
            "--manifest",
            str(manifest),
            "--out",
            str(root / "one"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        env=_env(),
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return manifest, root, _losses(root / "one")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["ddp", "fsdp"])
def test_two_processes_match_one(reference, mode):
    manifest, root, one = reference
    out = root / f"two_{mode}"
    cmd = [
        "-m",
        "fp3.cli",
        "train",
        *ARGS,
        "--manifest",
        str(manifest),
        "--out",
        str(out),
        "--distributed",
        mode,
    ]
    if mode == "fsdp":
        # stopped after step 2 and resumed: the sharded optimiser state goes through the checkpoint
        # (constant lr after warm-up, so changing --steps on resume changes nothing else)
        first = _torchrun(2, [*cmd, "--steps", "2", "--save-every", "2"])
        assert first.returncode == 0, first.stderr[-4000:]
        cmd += ["--resume"]
    proc = _torchrun(2, cmd)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    if mode == "fsdp":
        assert "resumed from" in proc.stderr and "step_00000002" in proc.stderr
    two = _losses(out)
    assert len(one) == len(two) == 3
    assert one[0] > one[-1]  # it trained
    assert two == pytest.approx(one, rel=1e-5, abs=1e-6)
    # rank 0 alone logs and saves: one metrics file, one line per step, one checkpoint
    assert (out / "checkpoints" / "step_00000003" / "model.safetensors").is_file()
    assert proc.stderr.count("INFO fp3.train: done") == 1
    from safetensors.torch import load_file

    w1 = load_file(str(root / "one" / "checkpoints" / "step_00000003" / "model.safetensors"))
    w2 = load_file(str(out / "checkpoints" / "step_00000003" / "model.safetensors"))
    # parameters agree; BatchNorm running statistics do not have to (each process sees its own micro-batches)
    # nor do the biases of the convolutions right before a BatchNorm: the BatchNorm removes them, so their exact
    # gradient is zero and what they get is rounding noise, which AdamW scales up to full steps
    params = [
        k
        for k in w1
        if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
        and not k.endswith(("first_conv.0.bias", "second_conv.0.bias"))
    ]
    assert len(params) > 100
    assert max(float((w1[k] - w2[k]).abs().max()) for k in params) < 1e-5


MISMATCH_SCRIPT = """
import os, sys
from fp3.training.config import TrainConfig
from fp3.training.distributed import DistContext, check_config_agreement
from fp3.training.errors import ConfigMismatchError
ctx = DistContext.from_env()
cfg = TrainConfig(seed=int(os.environ["RANK"]))  # each rank a different seed: a launch mistake
try:
    check_config_agreement(ctx, cfg.identity())
except ConfigMismatchError as e:
    print(f"rank {ctx.rank}: {e}", flush=True)
    sys.exit(7)
finally:
    ctx.close()
"""


@pytest.mark.slow
def test_ranks_with_different_configs_fail_clearly(tmp_path):
    script = tmp_path / "mismatch.py"
    script.write_text(MISMATCH_SCRIPT)
    proc = _torchrun(2, [str(script)], timeout=120)
    assert proc.returncode != 0
    assert "were started with a config different from rank 0's (seed: rank 0 0 vs rank 1 1)" in proc.stdout


def test_world_size_one_needs_no_process_group():
    from fp3.training.distributed import DistContext

    ctx = DistContext.from_env()
    assert (ctx.world_size, ctx.rank, ctx.active) == (int(os.environ.get("WORLD_SIZE", "1")), 0, False)
    assert float(ctx.mean(torch.tensor(2.5))) == 2.5
