"""torchrun integration: the process group, the config agreement check, DDP and FSDP wrapping.

Start a run on N GPUs of one machine with ``torchrun --nproc-per-node N -m fp3.cli train ...`` and on several
machines with torchrun's usual ``--nnodes/--node-rank/--rdzv-*`` flags; torchrun sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK`` and the rendezvous, and this module only reads them (no process management of our own).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from fp3.training.errors import ConfigMismatchError


@dataclasses.dataclass
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialised_here: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_env(cls, *, backend: str | None = None, timeout_s: float = 3600.0) -> DistContext:
        """Join the process group torchrun describes in the environment (nothing to do for one process)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        ctx = cls(rank=rank, world_size=world, local_rank=local)
        if world > 1 and not dist.is_initialized():
            if backend is None:
                backend = "nccl" if torch.cuda.is_available() else "gloo"
            if backend == "nccl":
                torch.cuda.set_device(local)
            # the release waits an hour for slow ranks (InitProcessGroupKwargs(timeout=3600 s))
            dist.init_process_group(backend=backend, timeout=timedelta(seconds=timeout_s))
            ctx.initialised_here = True
        return ctx

    def close(self) -> None:
        if self.initialised_here and dist.is_initialized():
            dist.destroy_process_group()

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def all_gather_object(self, obj: Any) -> list[Any]:
        if not self.active:
            return [obj]
        out: list[Any] = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def mean(self, value: torch.Tensor) -> torch.Tensor:
        """The mean of a scalar tensor over the ranks (the value itself for one process)."""
        if not self.active:
            return value
        v = value.detach().clone().float()
        dist.all_reduce(v, op=dist.ReduceOp.SUM)
        return v / self.world_size


def config_digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def check_config_agreement(ctx: DistContext, config: dict[str, Any]) -> None:
    """Raise :class:`ConfigMismatchError` on every rank if the ranks' configs differ (names the fields)."""
    if not ctx.active:
        return
    gathered = ctx.all_gather_object(config)
    ref = gathered[0]
    bad = [r for r, c in enumerate(gathered) if config_digest(c) != config_digest(ref)]
    if bad:
        r = bad[0]
        fields = sorted(k for k in set(ref) | set(gathered[r]) if ref.get(k) != gathered[r].get(k))
        detail = ", ".join(
            f"{k}: rank 0 {ref.get(k)!r} vs rank {r} {gathered[r].get(k)!r}" for k in fields[:6]
        )
        raise ConfigMismatchError(
            f"ranks {bad} were started with a config different from rank 0's ({detail}); start every rank with the same arguments"
        )


def shard_fsdp(module: nn.Module, *, mesh: Any = None) -> nn.Module:
    """FSDP2 (``fully_shard``): one unit per transformer block (timm, fusion encoder, decoder), then the root.

    Units are modules whose ``forward`` is called (FSDP gathers parameters in forward hooks); the small rest
    (mini-PointNets, embeddings, heads) is gathered with the root.
    """
    from timm.models.eva import EvaBlock
    from torch.distributed.fsdp import fully_shard

    from fp3.model.transformer import Block

    for m in module.modules():
        if isinstance(m, (Block, EvaBlock)):
            fully_shard(m, mesh=mesh)
    fully_shard(module, mesh=mesh)
    return module
