"""Per-item diffusion noise for the training loss, and the module DDP/FSDP wrap.

:meth:`fp3.model.FP3Model.loss` draws the K noises and the timesteps for the whole batch from one generator,
so they would depend on how the batch is split. For a run whose loss curve must not depend on the world size
or the micro-batch size, each item's K noises and its timestep come from a generator seeded by the item's
position in the sample stream (:mod:`fp3.training.sampler`, :func:`item_noise`) and are passed to
:meth:`FP3Model.loss` (``noise=``, ``timesteps=``), which does the maths: the observation encoded once per
item, its tokens repeated K times, the K copies sharing one timestep, epsilon-MSE over all of them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from fp3.model.model import FP3Model


def item_noise(
    positions: Sequence[int] | np.ndarray,
    *,
    seed: int,
    k: int,
    pred_horizon: int,
    action_dim: int,
    num_train_timesteps: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(noise (K, B, Tp, A), timesteps (B,)) on CPU, item b's drawn from a generator seeded by (seed, position b)."""
    noises, ts = [], []
    for pos in positions:
        s = int(np.random.SeedSequence([int(seed), int(pos)]).generate_state(1, dtype=np.uint64)[0] >> 1)
        g = torch.Generator().manual_seed(s)
        noises.append(torch.randn((k, pred_horizon, action_dim), generator=g))
        ts.append(torch.randint(0, num_train_timesteps, (1,), generator=g))
    return torch.stack(noises, dim=1), torch.cat(ts)


class LossModule(nn.Module):
    """``forward(batch, noise, timesteps) -> loss``: what DDP/FSDP wrap (their hooks need a forward call).

    ``forward(obs, noise, None, sample=True)`` runs DDIM sampling from ``noise`` (B, Tp, A) instead, so an
    FSDP-sharded model can sample inside its root forward.
    """

    def __init__(self, model: FP3Model) -> None:
        super().__init__()
        self.model = model

    def forward(  # type: ignore[override]
        self,
        batch: Mapping[str, torch.Tensor],
        noise: torch.Tensor,
        timesteps: torch.Tensor | None,
        *,
        sample: bool = False,
    ) -> torch.Tensor:
        if sample:
            return self.model.sample(batch, noise=noise)
        if timesteps is None:
            raise ValueError("LossModule: the loss needs the timesteps (None is only for sample=True)")
        return self.model.loss(batch, noise=noise, timesteps=timesteps)
