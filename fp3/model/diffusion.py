"""Diffusion as released: diffusers' DDIM (100 training steps, ``squaredcos_cap_v2``, epsilon, clipped x0).

The release's denoiser predicts the noise (``prediction_type = "epsilon"``). ``"sample"`` (a documented
departure, DP3's choice) predicts the clean chunk; each DDIM step then takes epsilon from the predicted x0.

Training noises with :meth:`diffusers.DDIMScheduler.add_noise`. Sampling uses the scheduler's own timesteps and
``alphas_cumprod``, folded into per-step coefficients (:class:`DDIMSampler`), so the loop is a fixed sequence of
tensor ops that ``torch.compile`` or a CUDA graph can take whole. With eta = 0 each step is exactly
``DDIMScheduler.step`` (tests/test_model_diffusion.py checks this against diffusers itself):

    x0 = clip((x_t - sqrt(1 - a_t) * eps) / sqrt(a_t), -1, 1)
    x_prev = sqrt(a_prev) * x0 + sqrt(1 - a_prev) * eps

and under "sample", where the network's output is x0, as ``DDIMScheduler.step`` does it:

    eps = (x_t - sqrt(a_t) * x0) / sqrt(1 - a_t);  x0 = clip(x0, -1, 1)
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from fp3.model.config import PREDICTION_TYPES, ModelConfig


def make_scheduler(cfg: ModelConfig):
    """The diffusers DDIM scheduler with the release's settings (``mdt.json``)."""
    from diffusers import DDIMScheduler

    return DDIMScheduler(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_schedule=cfg.beta_schedule,
        clip_sample=cfg.clip_sample,
        set_alpha_to_one=cfg.set_alpha_to_one,
        steps_offset=cfg.steps_offset,
        prediction_type=cfg.prediction_type,
    )


class DDIMSampler:
    """Deterministic (eta = 0) DDIM steps of a diffusers scheduler as precomputed coefficients."""

    def __init__(
        self,
        scheduler,
        num_inference_steps: int,
        *,
        clip_sample: bool = True,
        prediction_type: str = "epsilon",
    ) -> None:
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")
        scheduler.set_timesteps(num_inference_steps)
        self.timesteps = [int(t) for t in scheduler.timesteps]
        ratio = scheduler.config.num_train_timesteps // num_inference_steps
        ac = scheduler.alphas_cumprod.double()
        final = float(scheduler.final_alpha_cumprod)
        self.coefs: list[tuple[float, float, float, float]] = []
        for t in self.timesteps:
            prev = t - ratio
            a_t = float(ac[t])
            a_prev = float(ac[prev]) if prev >= 0 else final
            self.coefs.append((a_t**0.5, (1 - a_t) ** 0.5, a_prev**0.5, (1 - a_prev) ** 0.5))
        self.clip_sample = clip_sample
        self.prediction_type = prediction_type

    def step(self, i: int, pred: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The sample after step ``i`` (0-based) from ``x`` and the network's output ``pred``: the noise
        (``"epsilon"``) or the clean sample (``"sample"``)."""
        sa, s1a, sp, s1p = self.coefs[i]
        if self.prediction_type == "sample":
            x0 = pred
            eps = (x - sa * x0) / s1a
        else:
            eps = pred
            x0 = (x - s1a * eps) / sa
        if self.clip_sample:
            x0 = x0.clamp(-1.0, 1.0)
        return sp * x0 + s1p * eps

    def run(
        self, denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x: torch.Tensor
    ) -> torch.Tensor:
        """Denoise ``x`` (pure noise) to a clean sample; ``denoise(x, t)`` returns the network's output."""
        for i, t in enumerate(self.timesteps):
            tt = torch.full((x.shape[0],), t, device=x.device, dtype=torch.long)
            x = self.step(i, denoise(x, tt).to(x.dtype), x)
        return x
