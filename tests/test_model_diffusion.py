"""The DDIM sampler against diffusers' own DDIMScheduler.step, and the K-noise training loss."""

from __future__ import annotations

import pytest
import torch

from fp3.model import FP3Model, get_config
from fp3.model.diffusion import DDIMSampler, make_scheduler

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
@pytest.mark.parametrize("steps", [10, 16])
def test_sampler_steps_equal_diffusers_ddim(steps, prediction_type):
    cfg = get_config("tiny").replace(prediction_type=prediction_type)
    ours = DDIMSampler(make_scheduler(cfg), steps, prediction_type=prediction_type)
    ref = make_scheduler(cfg)
    assert ref.config.prediction_type == prediction_type
    ref.set_timesteps(steps)
    assert ours.timesteps == [int(t) for t in ref.timesteps]
    assert ours.timesteps[0] == (steps - 1) * (100 // steps) and ours.timesteps[-1] == 0
    g = torch.Generator().manual_seed(0)
    x_ours = x_ref = torch.randn(3, 16, 10, generator=g)
    for i, t in enumerate(ref.timesteps):
        # large predictions exercise the x0 clipping (of the noise's x0, or of the predicted x0 itself)
        out = torch.randn(3, 16, 10, generator=g) * 2
        x_ref = ref.step(out, t, x_ref).prev_sample
        x_ours = ours.step(i, out, x_ours)
        torch.testing.assert_close(x_ours, x_ref, atol=2e-6, rtol=1e-5)
    assert x_ours.abs().max() <= 1.0 + 1e-6


def test_loss_shares_one_timestep_and_condition_across_k_noises(monkeypatch):
    torch.manual_seed(0)
    model = FP3Model(get_config("tiny")).eval()
    B, K = 3, 5
    obs = {
        "point_clouds": torch.rand(B, 2, 2, 200, 6),
        "proprio": torch.rand(B, 2, 7),
        "lang": torch.randn(B, 1024),
    }
    batch = dict(obs, actions=torch.rand(B, 16, 10) * 2 - 1)
    seen = {}
    real = model.denoiser.forward

    def spy(sample, timestep, tokens):
        seen.update(sample=sample, t=timestep, tokens=tokens)
        return real(sample, timestep, tokens)

    monkeypatch.setattr(model.denoiser, "forward", spy)
    encode_calls = []
    real_encode = model.encode_obs
    monkeypatch.setattr(model, "encode_obs", lambda o: encode_calls.append(1) or real_encode(o))
    loss = model.loss(batch, k_noise=K, generator=torch.Generator().manual_seed(1))
    assert len(encode_calls) == 1  # the observation is encoded once per item
    assert seen["sample"].shape == (K * B, 16, 10)
    t = seen["t"].view(K, B)
    assert torch.equal(t, t[:1].expand(K, B))  # one timestep per item, shared by its K copies
    tok = seen["tokens"].view(K, B, 7, -1)
    assert torch.equal(tok, tok[:1].expand_as(tok))
    # ground truth: re-noise with the same draws and compare the MSE
    g = torch.Generator().manual_seed(1)
    noise = torch.randn((K, B, 16, 10), generator=g)
    t_draw = torch.randint(0, 100, (B,), generator=g)
    assert torch.equal(t_draw, t[0])
    sched = make_scheduler(model.cfg)
    noisy = torch.cat([sched.add_noise(batch["actions"], noise[i], t_draw) for i in range(K)])
    torch.testing.assert_close(seen["sample"], noisy)
    with torch.no_grad():
        pred = real(noisy, t_draw.repeat(K), seen["tokens"])
    torch.testing.assert_close(loss, ((pred - noise.view(K * B, 16, 10)) ** 2).mean())


def test_sample_prediction_trains_towards_the_clean_chunk():
    """Under prediction_type "sample" the loss is the MSE to the clean chunk, and a denoiser that returns the
    clean chunk has zero loss and samples exactly that chunk (epsilon taken from the predicted x0)."""
    torch.manual_seed(0)
    model = FP3Model(get_config("tiny").replace(prediction_type="sample")).eval()
    B, K = 2, 3
    obs = {
        "point_clouds": torch.rand(B, 2, 2, 200, 6),
        "proprio": torch.rand(B, 2, 7),
        "lang": torch.randn(B, 1024),
    }
    actions = torch.rand(B, 16, 10) * 1.6 - 0.8
    g = torch.Generator().manual_seed(1)
    noise = torch.randn((K, B, 16, 10), generator=g)
    t = torch.randint(0, 100, (B,), generator=g)
    with torch.no_grad():
        loss = model.loss(dict(obs, actions=actions), noise=noise, timesteps=t)
        sched = make_scheduler(model.cfg)
        noisy = torch.cat([sched.add_noise(actions, noise[i], t) for i in range(K)])
        pred = model.denoiser(noisy, t.repeat(K), model.encode_obs(obs).repeat(K, 1, 1))
    torch.testing.assert_close(loss, ((pred - actions.repeat(K, 1, 1)) ** 2).mean())
    # an oracle denoiser: whatever the noisy input, it answers item b's clean chunk
    oracle = lambda x, tt: actions  # noqa: E731
    x = model.sampler(10).run(oracle, torch.randn(B, 16, 10, generator=g))
    torch.testing.assert_close(x, actions, atol=1e-5, rtol=1e-5)
    # the same oracle read as noise does not give the chunk: the switch changes the step
    eps_model = FP3Model(get_config("tiny")).eval()
    assert (
        eps_model.sampler(10).run(oracle, torch.randn(B, 16, 10, generator=g)) - actions
    ).abs().max() > 0.1
