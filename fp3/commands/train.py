"""fp3 train: pre-train FP3 (or train it from scratch) on a manifest of processed episodes.

Defaults are the paper's: AdamW, lr 1e-4, cosine schedule with warm-up, weight decay 0.1 (not on norms and
biases), gradient clipping 1.0, global batch 128 (gradient accumulation makes it up when it does not fit), K = 8
noise samples per item, bf16 autocast on GPU and fp32 on CPU. One GPU: ``fp3 train --manifest M --out RUN``.
Many GPUs or machines: ``torchrun --nproc-per-node 8 -m fp3.cli train ...`` (add torchrun's ``--nnodes`` and
rendezvous flags across machines); the global batch stays 128 whatever the world size. ``--resume`` continues
from the newest checkpoint in ``--out``. See docs/training.md.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys

import tyro

from fp3.training.config import LoRAConfig, TrainConfig


@dataclasses.dataclass(frozen=True)
class Config(TrainConfig):
    lora: tyro.conf.Suppress[LoRAConfig | None] = None
    """(fp3 finetune sets this)"""
    base: str = ""
    """start from these weights (our checkpoint folder or the released .pth) and train every parameter"""
    allow_pickle: bool = False
    """allow a fully pickled released checkpoint (only for a file you trust)"""


def train_config(config: TrainConfig) -> TrainConfig:
    """The plain :class:`TrainConfig` of a command's config (the command-only fields dropped)."""
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{k: getattr(config, k) for k in names})


def run(config, *, command: str) -> int:
    from fp3.data.errors import DataError
    from fp3.model.checkpoint import CheckpointError
    from fp3.model.config import ConfigError
    from fp3.training.errors import TrainingError
    from fp3.training.loop import run_training

    try:
        result = run_training(train_config(config), base=config.base, allow_pickle=config.allow_pickle)
    except (TrainingError, DataError, CheckpointError, ConfigError, ValueError) as e:
        # the CLI's exit status for a refusal with a one-line reason (fp3.cli)
        print(f"fp3 {command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"fp3 {command}: interrupted; the last complete checkpoint in {config.out}/checkpoints is intact "
            "(continue with --resume)",
            file=sys.stderr,
        )
        return 130
    if result.losses and os.environ.get("RANK", "0") == "0":
        logging.getLogger("fp3.train").info(
            "done: step %d, last loss %.4f, %.1f samples/s, checkpoint %s",
            result.step,
            result.losses[-1],
            result.samples_per_s,
            result.checkpoint,
        )
    return 0


def main(config: Config) -> int:
    return run(config, command="train")
