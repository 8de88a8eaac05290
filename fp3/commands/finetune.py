"""fp3 finetune: LoRA post-training of a pre-trained FP3 on a few demos (the paper: 80 demos, one GPU, ~2 h).

As released: peft LoRA with r 32, alpha 16, dropout 0, Gaussian init on every Linear of both point encoders,
the observation glue and the denoiser; everything else frozen (``--lora.train-modules`` trains named modules in
full). The base is our checkpoint folder or the released FP3 ``.pth`` (``--base``); without one, a fresh model
(``--init-uni3d`` for Uni3D-initialised encoders) becomes the base, saved under ``<out>/base``. A checkpoint
holds only the adapters (and fully trained modules and BatchNorm statistics) and names its base by content
hash; ``fp3 export --merge-lora`` writes a plain checkpoint. ``--no-use-lora`` fine-tunes every parameter.
"""

from __future__ import annotations

import dataclasses

from fp3.commands.train import run
from fp3.training.config import LoRAConfig, OptimConfig, TrainConfig


@dataclasses.dataclass(frozen=True)
class Config(TrainConfig):
    base: str = ""
    """pre-trained checkpoint: our folder or the released FP3 .pth (empty: a fresh or --init-uni3d model)"""
    use_lora: bool = True
    """train LoRA adapters (as released); False fine-tunes every parameter"""
    lora: LoRAConfig = dataclasses.field(default_factory=LoRAConfig)
    """LoRA settings (release values)"""
    out: str = "runs/fp3-finetune"
    """run folder"""
    steps: int = 20_000
    """optimiser steps (the paper gives hours, not steps: our choice, about 2 h of an H100 for large)"""
    optim: OptimConfig = dataclasses.field(default_factory=lambda: OptimConfig(warmup_steps=500))
    """optimiser and schedule (lr 1e-4 as in pre-training; warm-up 500 steps: our choice)"""
    save_every: int = 1000
    """checkpoint every this many steps"""
    val_every: int = 500
    """held-out loss every this many steps"""
    action_eval_every: int = 2000
    """action-prediction error on held-out episodes every this many steps"""
    allow_pickle: bool = False
    """allow a fully pickled released checkpoint (only for a file you trust)"""


def main(config: Config) -> int:
    if not config.use_lora:
        config = dataclasses.replace(config, lora=None)
    elif config.lora is None:
        config = dataclasses.replace(config, lora=LoRAConfig())
    if not config.base:
        import sys

        print(
            "WARNING: fp3 finetune without --base: the adapters are trained on a fresh model"
            + (f" (encoders from {config.init_uni3d})" if config.init_uni3d else ", randomly initialised")
            + ", not on a pre-trained FP3; give --base CHECKPOINT to fine-tune one",
            file=sys.stderr,
        )
    return run(config, command="finetune")
