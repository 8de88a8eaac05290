"""AdamW with the paper's values, parameter groups without decay on norms and biases, cosine (or warm-up, stable, decay) + warm-up."""

from __future__ import annotations

import math

import torch
from torch import nn

from fp3.training.config import OptimConfig

#: module types whose parameters are never decayed (their weights are scales, not projections)
_NORMS = (nn.LayerNorm, nn.GroupNorm, nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.InstanceNorm1d)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Two AdamW groups of the trainable parameters: decayed (matrices, conv kernels) and not decayed.

    Not decayed: every parameter of a normalisation layer (LayerNorm, BatchNorm, timm's RMS/LayerNorm
    variants), every bias, and any other parameter with fewer than 2 dimensions (CLS token and position,
    timm's q/v biases, layer scales).
    """
    norm_params: set[int] = set()
    for mod in model.modules():
        if isinstance(mod, _NORMS) or "norm" in type(mod).__name__.lower():
            norm_params.update(id(p) for p in mod.parameters(recurse=False))
    decay, no_decay = [], []
    decay_names, no_decay_names = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        leaf = name.rsplit(".", 1)[-1]
        if id(p) in norm_params or leaf.endswith("bias") or p.ndim < 2 or leaf in ("cls_token", "cls_pos"):
            no_decay.append(p)
            no_decay_names.append(name)
        else:
            decay.append(p)
            decay_names.append(name)
    if not decay and not no_decay:
        raise ValueError("the model has no trainable parameters")
    return [
        {"params": decay, "weight_decay": weight_decay, "names": decay_names},
        {"params": no_decay, "weight_decay": 0.0, "names": no_decay_names},
    ]


def build_optimizer(model: nn.Module, cfg: OptimConfig) -> torch.optim.AdamW:
    groups = param_groups(model, cfg.weight_decay)
    groups = [{k: v for k, v in g.items() if k != "names"} for g in groups if g["params"]]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps)


def lr_factor(
    step: int,
    *,
    total_steps: int,
    warmup_steps: int,
    schedule: str = "cosine",
    min_ratio: float = 0.0,
    decay_steps: int = 0,
) -> float:
    """The multiplier of the peak lr at optimiser step ``step`` (0-based): linear warm-up, then cosine to
    ``min_ratio`` over the rest ("cosine"), or 1 ("constant"), or 1 until the last ``decay_steps`` steps and a
    cosine to ``min_ratio`` over those ("wsd")."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    if schedule == "constant":
        return 1.0
    if schedule == "wsd":
        decay_start = max(warmup_steps, total_steps - decay_steps)
    elif schedule == "cosine":
        decay_start = warmup_steps
    else:
        raise ValueError(f"unknown lr schedule {schedule!r} (cosine, constant, wsd)")
    if step < decay_start:
        return 1.0
    span = max(1, total_steps - decay_start)
    progress = min(1.0, (step - decay_start) / span)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_scheduler(
    optimizer: torch.optim.Optimizer, cfg: OptimConfig, total_steps: int
) -> torch.optim.lr_scheduler.LambdaLR:
    warm = min(cfg.warmup_steps, max(0, total_steps - 1))
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer,
        lambda s: lr_factor(
            s,
            total_steps=total_steps,
            warmup_steps=warm,
            schedule=cfg.schedule,
            min_ratio=cfg.min_lr_ratio,
            decay_steps=cfg.decay_steps,
        ),
    )


class EMA:
    """Exponential moving average of the trainable parameters (diffusers ``EMAModel`` decay rule, power 0.75).

    ``decay(step) = min(max_decay, 1 - (1 + step) ** -power)``; the shadow weights live in fp32 on the
    parameters' device and are saved with every checkpoint.
    """

    def __init__(self, model: nn.Module, *, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.power = power
        self.max_decay = max_decay
        self.shadow = {n: p.detach().float().clone() for n, p in model.named_parameters() if p.requires_grad}
        self.updates = 0

    def decay(self) -> float:
        return min(self.max_decay, 1.0 - (1.0 + self.updates) ** -self.power)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        for n, p in model.named_parameters():
            if n in self.shadow:
                self.shadow[n].mul_(d).add_(p.detach().float(), alpha=1.0 - d)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"shadow": {k: v.cpu() for k, v in self.shadow.items()}, "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        missing = sorted(set(self.shadow) - set(state["shadow"]))
        if missing:
            raise KeyError(f"EMA state lacks {len(missing)} parameter(s), e.g. {missing[:3]}")
        for k in self.shadow:
            self.shadow[k].copy_(state["shadow"][k])
        self.updates = int(state["updates"])

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Overwrite the model's trainable parameters with the averages."""
        for n, p in model.named_parameters():
            if n in self.shadow:
                p.copy_(self.shadow[n].to(p.dtype))
