"""The FP3 network on the tiny config: grouping, shapes, token order, causal mask, determinism, switches."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from fp3.model import FP3Model, get_config
from fp3.model.uni3d import farthest_point_sample, group_points

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny() -> FP3Model:
    torch.manual_seed(0)
    return FP3Model(get_config("tiny")).eval()


def _obs(B: int = 2, N: int = 300, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    pcs = torch.rand(B, 2, 2, N, 6, generator=g)
    pcs[..., :3] = pcs[..., :3] * 2 - 1
    return {
        "point_clouds": pcs,
        "proprio": torch.rand(B, 2, 7, generator=g),
        "lang": torch.randn(B, 1024, generator=g),
    }


def _fps_reference(xyz: np.ndarray, n: int, *, skip_near_origin: bool = True) -> list[int]:
    """Plain farthest-point sampling from index 0, points near the origin skipped if asked (pointnet2's kernel)."""
    valid = (xyz**2).sum(-1) > (1e-3 if skip_near_origin else -1.0)
    picks = [0]
    d = np.full(len(xyz), np.inf)
    for _ in range(n - 1):
        d = np.minimum(d, ((xyz - xyz[picks[-1]]) ** 2).sum(-1))
        dd = np.where(valid, d, -1.0)
        picks.append(int(np.argmax(dd)))
    return picks


def test_fps_matches_a_plain_reference_and_skips_zeroed_points_when_asked():
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-1, 1, (2, 400, 3)).astype(np.float32)
    xyz[:, 50:120] = 0.0  # zero-filled invalid points
    idx = farthest_point_sample(torch.from_numpy(xyz), 64, skip_near_origin=True).numpy()
    for b in range(2):
        assert idx[b].tolist() == _fps_reference(xyz[b].astype(np.float64), 64)
        assert not np.any((idx[b][1:] >= 50) & (idx[b][1:] < 120))


def test_fps_by_default_can_pick_an_origin_point_as_the_release_does():
    """The release's FPS (openpoints) has the near-origin skip commented out: a point at the origin is an
    ordinary point, picked when it is the farthest (here the only point far from a small blob)."""
    assert get_config("large").point_encoder.fps_skip_near_origin is False
    rng = np.random.default_rng(4)
    xyz = rng.uniform(0.5, 0.6, (1, 100, 3)).astype(np.float32)
    xyz[0, 40] = 0.0
    idx = farthest_point_sample(torch.from_numpy(xyz), 8).numpy()[0]
    ref = _fps_reference(xyz[0].astype(np.float64), 8, skip_near_origin=False)
    assert idx[1] == 40 and idx.tolist() == ref


def test_groups_are_the_knn_of_each_centre_relative_xyz_absolute_rgb():
    rng = np.random.default_rng(2)
    pc = rng.uniform(0.1, 1, (1, 500, 6)).astype(np.float32)
    centre, groups = group_points(torch.from_numpy(pc), 32, 8)
    centre, groups = centre.numpy()[0], groups.numpy()[0]
    tree = cKDTree(pc[0, :, :3])
    for g in range(32):
        _, nn_idx = tree.query(centre[g], k=8)
        want = pc[0, nn_idx]
        got = groups[g].copy()
        got[:, :3] += centre[g]
        order_w = np.lexsort(want.T)
        order_g = np.lexsort(got.T)
        np.testing.assert_allclose(got[order_g], want[order_w], atol=1e-5)


def test_shapes_through_every_stage(tiny):
    cfg = tiny.cfg
    obs = _obs(B=3)
    with torch.no_grad():
        cams = tiny.encode_points(obs["point_clouds"])
        tokens = tiny.encode_obs(obs)
        ctx = tiny.context(obs)
        eps = tiny.denoiser.denoise(torch.randn(3, 16, 10), torch.tensor([5, 50, 99]), ctx)
        enc = tiny.point_encoders["wrist"](obs["point_clouds"][:, 0, 0])
    assert enc.shape == (3, cfg.point_encoder.embed_dim)
    assert cams.shape == (3, 4, cfg.width)
    assert tokens.shape == (3, 7, cfg.width)
    assert ctx.shape == (3, 1, cfg.width)
    assert eps.shape == (3, 16, 10)
    # a dict of views gives the same as the stacked tensor
    d = {v: obs["point_clouds"][:, :, i] for i, v in enumerate(cfg.views)}
    with torch.no_grad():
        assert torch.equal(tiny.encode_obs(dict(obs, point_clouds=d)), tokens)


def test_token_order_is_lang_states_then_views_time_major(tiny):
    obs = _obs(B=1)
    with torch.no_grad():
        tokens = tiny.encode_obs(obs)
        lang = tiny.lang_emb(obs["lang"])
        states = tiny.state_emb(obs["proprio"])[0]
        pcs = obs["point_clouds"]
        cam = {
            (t, i): tiny.camera_emb(torch.relu(tiny.point_encoders[v](pcs[:, t, i])))[0]
            for t in range(2)
            for i, v in enumerate(tiny.cfg.views)
        }
    expected = [lang[0], states[0], states[1], cam[0, 0], cam[0, 1], cam[1, 0], cam[1, 1]]
    for k, e in enumerate(expected):
        torch.testing.assert_close(tokens[0, k], e, atol=1e-5, rtol=1e-5)


def test_decoder_is_causal(tiny):
    ctx = torch.randn(1, 1, tiny.cfg.width)
    x = torch.randn(1, 16, 10)
    t = torch.tensor([40])
    with torch.no_grad():
        base = tiny.denoiser.denoise(x, t, ctx)
        for j in (0, 5, 15):
            x2 = x.clone()
            x2[0, j] += 3.0
            out = tiny.denoiser.denoise(x2, t, ctx)
            assert torch.equal(out[0, :j], base[0, :j]), f"a change at action {j} leaked into earlier outputs"
            assert (out[0, j:] - base[0, j:]).abs().amax(-1).min() > 0, "later outputs must see the change"


def test_adaln_modulation_is_shift_plus_ln_times_scale():
    from fp3.model.transformer import ConditionedBlock

    cfg = get_config("tiny")
    torch.manual_seed(3)
    blk = ConditionedBlock(cfg).eval()
    x, c = torch.randn(2, 16, cfg.width), torch.randn(2, 1, cfg.width)
    m = blk.adaLN_zero.modulation[1](torch.nn.functional.silu(c))
    s1, sc1, g1, s2, sc2, g2 = m.chunk(6, -1)

    def ln(v, w):
        return torch.nn.functional.layer_norm(v, (cfg.width,), w, None, 1e-5)

    h = x + g1 * blk.attn(s1 + ln(x, blk.ln_1.weight) * sc1)
    want = h + g2 * blk.mlp(s2 + ln(h, blk.ln_2.weight) * sc2)
    torch.testing.assert_close(blk(x, c), want)
    assert blk.adaLN_zero.modulation[1].weight.abs().sum() > 0  # not zero-initialised, as released


def test_sampling_is_seeded_finite_and_in_range(tiny):
    obs = _obs(B=2)
    a = tiny.sample(obs, generator=torch.Generator().manual_seed(7))
    b = tiny.sample(obs, generator=torch.Generator().manual_seed(7))
    c = tiny.sample(obs, generator=torch.Generator().manual_seed(8))
    assert a.shape == (2, 16, 10)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert torch.isfinite(a).all() and a.abs().max() <= 1.0


def test_encoders_once_per_chunk_equals_reencoding_each_step(tiny):
    obs = _obs(B=2)
    noise = torch.randn(2, 16, 10)
    once = tiny.sample(obs, noise=noise)
    every = tiny.sample(obs, noise=noise, reencode_each_step=True)
    assert torch.equal(once, every)


def test_augmentation_only_in_training_unless_switched_on():
    torch.manual_seed(0)
    cfg = get_config("tiny")
    ours = FP3Model(cfg).eval()
    pc = _obs(B=1)["point_clouds"][:, 0, 0]
    enc = ours.point_encoders["wrist"]
    with torch.no_grad():
        assert torch.equal(enc(pc), enc(pc))  # eval: deterministic
        enc.train()
        assert not torch.equal(enc(pc), enc(pc))  # training: point + patch dropout
        enc.eval()
    released = FP3Model(cfg.replace(augment_at_inference=True)).eval()
    released.load_state_dict(ours.state_dict())
    enc2 = released.point_encoders["wrist"]
    with torch.no_grad():
        assert not torch.equal(enc2(pc), enc2(pc))  # as released: stochastic even in eval mode


def test_nan_points_are_zeroed_like_the_release(tiny):
    obs = _obs(B=1)
    bad = obs["point_clouds"].clone()
    bad[0, 0, 0, :10] = float("nan")
    zero = obs["point_clouds"].clone()
    zero[0, 0, 0, :10] = 0.0
    with torch.no_grad():
        assert torch.equal(
            tiny.encode_obs(dict(obs, point_clouds=bad)), tiny.encode_obs(dict(obs, point_clouds=zero))
        )


@pytest.mark.slow
def test_loss_trains_the_tiny_model():
    torch.manual_seed(0)
    model = FP3Model(get_config("tiny")).train()
    obs = _obs(B=2, N=200)
    actions = torch.linspace(-0.8, 0.8, 16).view(1, 16, 1).expand(2, 16, 10).contiguous()
    batch = dict(obs, actions=actions)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(20):
        loss = model.loss(batch, k_noise=4, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])


def test_bad_inputs_name_the_field(tiny):
    obs = _obs(B=1)
    with pytest.raises(ValueError, match="proprio"):
        tiny.encode_obs(dict(obs, proprio=torch.zeros(1, 2, 6)))
    with pytest.raises(ValueError, match="point_clouds"):
        tiny.encode_obs(dict(obs, point_clouds=torch.zeros(1, 2, 3, 100, 6)))
    with pytest.raises(KeyError, match="third_person"):
        tiny.encode_obs(dict(obs, point_clouds={"wrist": obs["point_clouds"][:, :, 0]}))


def test_patch_encoder_equals_point_berts_conv1d_forward():
    """The mini-PointNet runs its kernel-1 convs as matmuls; outputs, gradients and BatchNorm running
    statistics must equal Point-BERT's Conv1d forward on (B*G, C, M)."""
    import copy

    from fp3.model.uni3d import MiniPointNet

    def conv1d_forward(net, groups):
        B, G, M, C = groups.shape
        f = net.first_conv(groups.reshape(B * G, M, C).transpose(1, 2))
        g = f.max(dim=2, keepdim=True).values
        f = net.second_conv(torch.cat([g.expand(-1, -1, M), f], dim=1))
        return f.max(dim=2).values.reshape(B, G, net.out_dim)

    torch.manual_seed(0)
    ours = MiniPointNet((32, 64, 128, 96)).train()
    ref = copy.deepcopy(ours)
    groups = torch.randn(3, 10, 16, 6)
    a, b = ours(groups), conv1d_forward(ref, groups)
    assert a.shape == (3, 10, 96)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    (a * torch.arange(96.0)).sum().backward()
    (b * torch.arange(96.0)).sum().backward()
    # biases ahead of a BatchNorm have a zero gradient in exact arithmetic, so compare against the largest one
    scale = max(q.grad.abs().max().item() for q in ref.parameters())
    for (name, p), q in zip(ours.named_parameters(), ref.parameters()):
        assert (p.grad - q.grad).abs().max().item() <= 1e-5 * scale, name
    for (name, p), q in zip(ours.named_buffers(), ref.buffers()):
        torch.testing.assert_close(p, q, msg=name)
    ours.eval(), ref.eval()
    torch.testing.assert_close(ours(groups), conv1d_forward(ref, groups), atol=1e-5, rtol=1e-5)


def test_sincos_proprio_sees_the_euler_wrap_as_one_pose():
    """A top-down flange has roll +pi or -pi from one tick to the next (the same pose): with
    ``proprio_angles="sincos"`` the network's state tokens are equal for both, with "raw" (the release) not."""
    from fp3.model import FP3Model, get_config

    torch.manual_seed(0)
    proprio = torch.tensor([[[0.45, -0.05, 0.30, np.pi - 1e-6, 0.01, 0.3, 0.0]] * 2])
    wrapped = proprio.clone()
    wrapped[..., 3] = -np.pi + 1e-6
    turned = proprio.clone()
    turned[..., 5] += 0.5  # another yaw: another pose, which both must tell apart
    lang = torch.zeros(1, 1024)
    for angles, same in (("sincos", True), ("raw", False)):
        cfg = get_config("tiny").replace(proprio_angles=angles)
        model = FP3Model(cfg).eval()
        assert model.state_emb[0].in_features == (10 if angles == "sincos" else 7)
        pc = torch.rand(1, cfg.obs_horizon, len(cfg.views), 256, 6)
        with torch.no_grad():
            a, b, c = (
                model.encode_obs({"point_clouds": pc, "proprio": p, "lang": lang})[:, 1 : 1 + cfg.obs_horizon]
                for p in (proprio, wrapped, turned)
            )
        assert torch.allclose(a, b, atol=1e-5) == same, angles
        assert not torch.allclose(a, c, atol=1e-3), angles
