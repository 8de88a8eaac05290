"""The training loss with per-item diffusion noise, and the module DDP/FSDP wrap.

:meth:`fp3.model.FP3Model.loss` draws the K noises and the timesteps for the whole batch from one generator,
so they depend on how the batch is split. For a run whose loss curve must not depend on the world size or the
micro-batch size, each item's K noises and its timestep here come from a generator seeded by the item's
position in the sample stream (:mod:`fp3.training.sampler`). The maths is :meth:`FP3Model.loss`'s exactly
(the test checks it against that method with the same draws): the observation is encoded once per item, its
tokens repeated K times, the K copies share one timestep, epsilon-MSE over all of them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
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


def diffusion_loss(
    model: FP3Model, batch: Mapping[str, torch.Tensor], noise: torch.Tensor, timesteps: torch.Tensor
) -> torch.Tensor:
    """Epsilon-MSE of ``batch`` with the given noise (K, B, Tp, A) and timesteps (B,), as :meth:`FP3Model.loss`."""
    actions = torch.nan_to_num(torch.as_tensor(batch["actions"]).float(), nan=0.0, posinf=0.0, neginf=0.0)
    K, B = noise.shape[:2]
    if actions.shape != noise.shape[1:]:
        raise ValueError(f"actions {tuple(actions.shape)} do not match noise {tuple(noise.shape)}")
    tokens = model.encode_obs(batch)
    noisy = torch.cat([model.scheduler.add_noise(actions, noise[i], timesteps) for i in range(K)], dim=0)
    pred = model.denoiser(noisy, timesteps.repeat(K), tokens.repeat(K, 1, 1))
    return F.mse_loss(pred.float(), noise.reshape(K * B, *actions.shape[1:]))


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
        assert timesteps is not None
        return diffusion_loss(self.model, batch, noise, timesteps)
