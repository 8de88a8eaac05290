"""Training configs as frozen dataclasses; defaults are the FP3 paper's values where it gives them.

The paper (pre-training on 60k DROID episodes, 8 A800 GPUs, about 48 h): AdamW, lr 1e-4, cosine schedule,
weight decay 0.1, gradient clipping 1.0, global batch 128. The released code leaves all of this to a DeepSpeed
file it does not ship (shared/reference/fp3-architecture.md section 6.1), so the values below that the paper does
not state are marked "our choice" in their docstrings. Post-training: LoRA r 32, alpha 16, dropout 0, Gaussian
init on every Linear of both point encoders, the observation glue and the denoiser (section 6.2).

This module imports nothing heavy: the CLI builds these before torch is loaded.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Literal


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW and its learning-rate schedule (per optimiser step, not per micro-batch)."""

    lr: float = 1e-4
    """peak learning rate (paper: 1e-4 for pre-training)"""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas (not in the paper: PyTorch's defaults, our choice)"""
    eps: float = 1e-8
    """AdamW epsilon"""
    weight_decay: float = 0.1
    """decoupled weight decay (paper 0.1); never applied to norms, biases, or other 1-D/scalar parameters"""
    grad_clip: float = 1.0
    """clip the global gradient L2 norm to this (paper 1.0); 0 turns clipping off"""
    schedule: Literal["cosine", "constant", "wsd"] = "cosine"
    """learning-rate schedule after the warm-up (paper: cosine). "wsd" (warm-up, stable, decay) holds the peak
    lr and decays it by a cosine over the last ``decay_steps`` steps only, so a run whose length is not known
    in advance can be lengthened (``--steps`` on ``--resume``) while it is still stable, and a branch of it
    decayed for a release (docs/training.md, "A run longer than a session")"""
    decay_steps: int = 0
    """"wsd": the steps of the closing cosine decay (ignored by the other schedules)"""
    warmup_steps: int = 2000
    """linear warm-up from 0 to ``lr`` over this many optimiser steps (the paper gives no number: our choice)"""
    min_lr_ratio: float = 0.0
    """the cosine decays to ``lr * min_lr_ratio`` at the last step"""

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"optim.lr must be > 0, got {self.lr}")
        if self.weight_decay < 0 or self.grad_clip < 0 or self.warmup_steps < 0 or self.decay_steps < 0:
            raise ValueError(
                "optim.weight_decay, optim.grad_clip, optim.warmup_steps and optim.decay_steps must be >= 0"
            )
        if self.schedule == "wsd" and self.decay_steps < 1:
            raise ValueError("optim.schedule 'wsd' needs optim.decay_steps >= 1 (the closing decay)")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"optim.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """LoRA as the release applies it (peft): every Linear of the point encoders, the glue and the denoiser."""

    rank: int = 32
    """LoRA rank r (release 32)"""
    alpha: float = 16.0
    """LoRA alpha (release 16; the update is scaled by alpha / r = 0.5)"""
    dropout: float = 0.0
    """dropout on the LoRA branch (release 0)"""
    init: Literal["gaussian", "default"] = "gaussian"
    """peft ``init_lora_weights``: A ~ N(0, 1/r) and B = 0 (release "gaussian")"""
    targets: tuple[str, ...] = ("point_encoders", "state_emb", "camera_emb", "lang_emb", "denoiser")
    """module prefixes whose every nn.Linear gets an adapter (the release: obs encoder + noise_pred_net = all)"""
    train_modules: tuple[str, ...] = ()
    """module names trained in full besides the adapters (e.g. ``denoiser.action_pred``); none as released"""
    freeze_batchnorm_stats: bool = False
    """keep the mini-PointNet BatchNorm running stats fixed (the release lets them update in train mode)"""

    def __post_init__(self) -> None:
        if self.rank < 1:
            raise ValueError(f"lora.rank must be >= 1, got {self.rank}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"lora.dropout must be in [0, 1), got {self.dropout}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run (pre-training, training from scratch, or fine-tuning when ``lora`` is set)."""

    manifest: str = ""
    """manifest JSON of processed episodes (``fp3 convert`` writes it); entries with train false are held out"""
    out: str = "runs/fp3"
    """run folder: checkpoints/, tensorboard/, metrics.jsonl"""
    model: str = "large"
    """model config: a name (large, base, tiny) or a config.json path; a base checkpoint's config wins"""
    model_overrides: str = ""
    """JSON object of ModelConfig field changes, e.g. '{"noise_samples": 4}' (applied after ``model``)"""
    steps: int = 3_000_000
    """optimiser steps in all"""
    global_batch: int = 128
    """items per optimiser step over all processes (paper 128), the same whatever the world size"""
    micro_batch: int = 0
    """items per forward pass per process; 0 = global_batch / world_size (no accumulation). Gradient
    accumulation makes up the rest: accumulation = global_batch / (world_size * micro_batch)"""
    noise_samples: int = 0
    """K, noise draws per item sharing its condition; 0 = the model config's (release 8)"""
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    """optimiser and schedule"""
    lora: LoRAConfig | None = None
    """LoRA post-training when set (``fp3 finetune`` sets it); None trains every parameter"""
    ema: bool = False
    """keep an exponential moving average of the trained weights (release template: off)"""
    ema_power: float = 0.75
    """EMA warm-up power: decay = 1 - (1 + step) ** -power (diffusers EMAModel, release 0.75)"""
    ema_max_decay: float = 0.9999
    """upper bound of the EMA decay"""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """auto: bf16 autocast on CUDA, fp32 on CPU (bf16 is refused on CPU)"""
    device: str = "auto"
    """auto: cuda:<LOCAL_RANK> when CUDA is there, else cpu"""
    distributed: Literal["ddp", "fsdp"] = "ddp"
    """under torchrun: DDP, or FSDP (parameters, gradients and optimiser state sharded) to save memory"""
    seed: int = 1
    """seed of initialisation, shuffling, the diffusion noise and the augmentation (release 1)"""
    num_workers: int = 8
    """DataLoader worker processes per process (release 8); 0 loads in the main process"""
    threads: int = 0
    """CPU threads of each training process; 0 picks them from the machine's load (fp3.training.threads), so a
    run on a shared machine does not oversubscribe its cores. Ignored on GPU"""
    save_every: int = 5000
    """write a checkpoint every this many steps (and always at the end)"""
    keep_last: int = 3
    """checkpoints kept (older ones are deleted after a new one is complete); 0 keeps all"""
    log_every: int = 10
    """scalars to TensorBoard / metrics.jsonl every this many steps"""
    val_every: int = 2500
    """held-out loss every this many steps (0: never); needs manifest entries with train false"""
    val_batches: int = 4
    """micro-batches of held-out items in each validation (fixed items and noise, so curves are comparable)"""
    action_eval_every: int = 25000
    """action-prediction error on held-out episodes every this many steps (0: never)"""
    action_eval_items: int = 16
    """held-out windows sampled (DDIM) for the action-prediction error and the chunk quality"""
    chunk_seeds: int = 3
    """noise seeds sampled per held-out window for the chunk-quality figures at every validation (jerk, spread
    across seeds, position / rotation error, gripper crossings, each beside the demos'; docs/training.md);
    the spread needs 2 or more; 0: none"""
    resume: bool = False
    """continue from the newest complete checkpoint in ``out`` (bit-for-bit on CPU at the same ``threads``)"""
    overwrite: bool = False
    """start a new run in an ``out`` that holds an earlier one, deleting its checkpoints and metrics (without
    this or ``resume``, such an ``out`` is refused)"""
    stats: Literal["data", "base"] = "data"
    """action normalisation: min-max of this run's training data (as released), or the base checkpoint's
    (then an action outside its range is an error)"""
    init_uni3d: str = ""
    """Uni3D ``model.pt`` to initialise both point encoders from (pre-training, as the release does)"""
    tensorboard: bool = True
    """write TensorBoard scalars (needs the tensorboard package)"""
    wandb_project: str = ""
    """also log to this Weights & Biases project (needs wandb); empty: off"""
    progress: bool = True
    """rank 0: a status line on stderr (steps, ETA, loss) on a terminal, and a summary line at the end"""
    max_grad_norm_warn: float = 0.0
    """if > 0, warn when the pre-clip gradient norm exceeds this"""
    max_minutes: float = 0.0
    """stop cleanly after this many minutes of this invocation (wall time), with a resumable checkpoint at
    the step it stopped on; 0: no budget. ``--resume`` continues from there"""

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if self.global_batch < 1 or self.micro_batch < 0:
            raise ValueError("global_batch must be >= 1 and micro_batch >= 0")
        if self.save_every < 1:
            raise ValueError(f"save_every must be >= 1, got {self.save_every}")
        if self.resume and self.overwrite:
            raise ValueError("give --resume (continue the run in out) or --overwrite (replace it), not both")
        for name in (
            "keep_last",
            "num_workers",
            "val_every",
            "val_batches",
            "action_eval_every",
            "chunk_seeds",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.log_every < 1:
            raise ValueError(f"log_every must be >= 1, got {self.log_every}")
        if self.noise_samples < 0:
            raise ValueError(f"noise_samples must be >= 0 (0: the model config's), got {self.noise_samples}")
        if self.max_minutes < 0:
            raise ValueError(f"max_minutes must be >= 0 (0: no budget), got {self.max_minutes}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def identity(self) -> dict[str, Any]:
        """The settings that must agree across ranks and across a resume (bookkeeping fields dropped)."""
        d = self.to_dict()
        for k in (
            "resume",
            "overwrite",
            "progress",
            "num_workers",
            "threads",
            "tensorboard",
            "wandb_project",
            "device",
            "out",
            "keep_last",
            "max_minutes",
        ):
            d.pop(k, None)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["optim"] = OptimConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in d.get("optim", {}).items()}
        )
        if d.get("lora") is not None:
            d["lora"] = LoRAConfig(
                **{k: tuple(v) if isinstance(v, list) else v for k, v in d["lora"].items()}
            )
        return cls(**d)


def accumulation_steps(global_batch: int, world_size: int, micro_batch: int) -> tuple[int, int]:
    """(micro batch, accumulation steps) so that world_size * micro * accumulation == global_batch, or an error."""
    if global_batch % world_size:
        raise ValueError(f"global_batch {global_batch} is not divisible by the world size {world_size}")
    per_rank = global_batch // world_size
    micro = micro_batch or per_rank
    if per_rank % micro:
        raise ValueError(
            f"global_batch {global_batch} / world size {world_size} = {per_rank} items per process, which "
            f"micro_batch {micro} does not divide; pick a micro_batch that divides {per_rank}"
        )
    return micro, per_rank // micro
