"""Weights on disk: our format, the released FP3 layout (plain and LoRA) and Uni3D's model.pt."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fp3.model import FP3Model, get_config
from fp3.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_release_checkpoint,
    load_uni3d_into,
    save_checkpoint,
    save_release_checkpoint,
)
from fp3.model.normalization import NormStats
from fp3.model.release_layout import KeyMapError, from_release, merge_lora, to_release

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny() -> FP3Model:
    torch.manual_seed(0)
    m = FP3Model(get_config("tiny")).eval()
    # non-trivial BatchNorm statistics, so the buffers are checked too
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.running_mean.uniform_(-1, 1)
            mod.running_var.uniform_(0.5, 2)
            mod.num_batches_tracked.fill_(17)
    return m


@pytest.fixture(scope="module")
def obs() -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        "point_clouds": torch.rand(2, 2, 2, 200, 6, generator=g),
        "proprio": torch.rand(2, 2, 7, generator=g),
        "lang": torch.randn(2, 1024, generator=g),
    }


@pytest.fixture(scope="module")
def stats() -> NormStats:
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (500, 10))
    a[:, 9] = 0.25  # a constant dimension: left unscaled
    return NormStats.from_data(a, rng.uniform(0, 1, (500, 7)))


def test_our_checkpoint_round_trips_exactly(tmp_path, tiny, obs, stats):
    save_checkpoint(tmp_path / "ck", tiny, stats, extra={"step": 12})
    model, s2, extra = load_checkpoint(tmp_path / "ck")
    assert s2 == stats and extra == {"step": 12}
    assert model.cfg == tiny.cfg
    sd1, sd2 = tiny.state_dict(), model.state_dict()
    assert sd1.keys() == sd2.keys() and all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    noise = torch.randn(2, 16, 10)
    assert torch.equal(model.sample(obs, noise=noise), tiny.sample(obs, noise=noise))
    cfg = json.loads((tmp_path / "ck" / "config.json").read_text())
    assert cfg["name"] == "tiny" and cfg["point_encoder"]["num_group"] == 64


def test_our_checkpoint_mismatch_lists_the_keys(tmp_path, tiny):
    from safetensors.torch import load_file, save_file

    d = save_checkpoint(tmp_path / "ck", tiny)
    sd = load_file(str(d / "model.safetensors"))
    sd.pop("lang_emb.bias")
    sd["stray.weight"] = torch.zeros(2)
    save_file(sd, str(d / "model.safetensors"))
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(d)
    assert "lang_emb.bias" in str(e.value) and "stray.weight" in str(e.value)


def test_normalisation_matches_robomimic_and_inverts(stats):
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (20, 10))
    x[:, 9] = 0.25
    n = stats.normalize_action(x)
    assert np.all(np.abs(n[:, :9]) <= 1.0)
    np.testing.assert_allclose(n[:, 9], 0.0, atol=1e-12)  # unscaled dim: x - min
    np.testing.assert_allclose(stats.unnormalize_action(n), x, atol=1e-12)
    # robomimic's formula by hand for dimension 0
    lo, hi = stats.action_min[0], stats.action_max[0]
    scale = (hi - lo) / (2 * 0.999999)
    offset = lo + scale * 0.999999
    np.testing.assert_allclose(n[:, 0], (x[:, 0] - offset) / scale)
    back = NormStats.from_release(stats.to_release())
    np.testing.assert_allclose(back.normalize_action(x), n, atol=1e-5)


def test_release_layout_round_trip_gives_identical_outputs(tmp_path, tiny, obs, stats):
    rel = to_release(tiny)
    assert all(k.startswith(("policy.obs_encoder.nets.obs.", "policy.noise_pred_net.")) for k in rel)
    assert "policy.noise_pred_net.decoder.blocks.1.adaLN_zero.modulation.1.weight" in rel
    assert (
        "policy.obs_encoder.nets.obs.obs_nets.camera/pointcloud/hand_camera_left_pcd_4000.visual_blocks.0.attn.q_proj.weight"
        in rel
    )
    path = save_release_checkpoint(tmp_path / "fp3.pth", tiny, stats)
    model, s2, _ = load_release_checkpoint(path, config=tiny.cfg)
    noise = torch.randn(2, 16, 10)
    assert torch.equal(model.sample(obs, noise=noise), tiny.sample(obs, noise=noise))
    x = np.random.default_rng(2).uniform(-1, 1, (4, 10))
    np.testing.assert_allclose(s2.normalize_action(x), stats.normalize_action(x), atol=1e-5)


def test_release_layout_mismatch_lists_everything(tiny):
    rel = to_release(tiny)
    k_missing = "policy.noise_pred_net.action_emb.bias"
    rel.pop(k_missing)
    rel["policy.noise_pred_net.extra.weight"] = torch.zeros(3)
    k_shape = "policy.obs_encoder.nets.obs.lang_emb.weight"
    rel[k_shape] = torch.zeros(5, 5)
    with pytest.raises(KeyMapError) as e:
        from_release(tiny, rel)
    msg = str(e.value)
    assert k_missing in msg and "extra.weight" in msg and k_shape in msg and "(5, 5)" in msg


def test_lora_checkpoint_merges_like_peft(tiny, obs):
    """Wrap the denoiser with peft as the release does, then compare our merge with peft's own merge."""
    import copy

    from peft import LoraConfig, get_peft_model

    den = copy.deepcopy(tiny.denoiser)
    names = [n for n, m in den.named_modules() if isinstance(m, torch.nn.Linear)]
    peft_den = get_peft_model(
        den,
        LoraConfig(r=32, lora_alpha=16, lora_dropout=0.0, target_modules=names, init_lora_weights="gaussian"),
    )
    torch.manual_seed(5)
    for n, p in peft_den.named_parameters():
        if "lora_B" in n:
            p.data.normal_(0, 0.02)  # peft starts B at zero; a trained adapter is not
    lora_sd = {"policy.noise_pred_net." + k: v for k, v in peft_den.state_dict().items()}
    assert any(".base_layer." in k for k in lora_sd) and any(".lora_A.default." in k for k in lora_sd)
    rel = {k: v for k, v in to_release(tiny).items() if not k.startswith("policy.noise_pred_net.")}
    rel.update(lora_sd)
    ours = from_release(tiny, rel)
    want = peft_den.merge_and_unload().state_dict()
    for k, v in want.items():
        torch.testing.assert_close(ours["denoiser." + k], v, atol=1e-6, rtol=1e-5)
    # and the merged model predicts what the peft model predicts
    model = FP3Model(tiny.cfg).eval()
    model.load_state_dict(ours)
    with torch.no_grad():
        ctx = tiny.context(obs)
        x, t = torch.randn(2, 16, 10), torch.tensor([3, 70])
        torch.testing.assert_close(
            model.denoiser.denoise(x, t, ctx), peft_den.denoise(x, t, ctx), atol=1e-5, rtol=1e-4
        )
    with pytest.raises(KeyMapError, match="partner"):
        merge_lora({"a.lora_A.default.weight": torch.zeros(2, 3), "a.base_layer.weight": torch.zeros(4, 3)})


def _uni3d_file(tmp_path, enc, *, extra: dict | None = None, drop: str | None = None):
    """A Uni3D model.pt as DeepSpeed writes it: {'module': state dict}, fp16, keys from the documented names."""
    sd = {}
    for k, v in enc.state_dict().items():
        name = "point_encoder." + (k.replace("visual_", "visual.", 1) if k.startswith("visual_") else k)
        sd[name] = v.half() if v.is_floating_point() else v
    W = enc.cfg.width
    sd["point_encoder.visual.patch_embed.proj.weight"] = torch.zeros(W, 3, 14, 14, dtype=torch.half)
    sd["point_encoder.visual.pos_embed"] = torch.zeros(1, 257, W, dtype=torch.half)
    sd["point_encoder.visual.cls_token"] = torch.zeros(1, 1, W, dtype=torch.half)
    sd["point_encoder.visual.head.weight"] = torch.zeros(1000, W, dtype=torch.half)
    sd["logit_scale"] = torch.tensor(2.0)
    sd.update(extra or {})
    if drop:
        sd.pop(drop)
    p = tmp_path / "model.pt"
    torch.save({"module": sd, "ds_version": "0.10.3"}, p)
    return p


def test_uni3d_model_pt_loads_strictly_into_every_view(tmp_path, tiny):
    torch.manual_seed(11)
    donor = FP3Model(tiny.cfg).point_encoders["wrist"]
    path = _uni3d_file(tmp_path, donor)
    torch.manual_seed(12)
    model = FP3Model(tiny.cfg)
    ignored = load_uni3d_into(model, path)
    assert "logit_scale" in ignored and "point_encoder.visual.head.weight" in ignored
    want = donor.state_dict()
    for view in model.cfg.views:
        got = model.point_encoders[view].state_dict()
        for k, v in want.items():
            assert got[k].dtype == v.dtype  # fp16 in the file, fp32 in the model
            torch.testing.assert_close(got[k], v.half().to(v.dtype) if v.is_floating_point() else v)


def test_uni3d_unknown_or_missing_keys_are_listed(tmp_path, tiny):
    enc = tiny.point_encoders["wrist"]
    model = FP3Model(tiny.cfg)
    with pytest.raises(CheckpointError, match="point_encoder.visual.blocks.0.attn.mystery"):
        load_uni3d_into(
            model,
            _uni3d_file(tmp_path, enc, extra={"point_encoder.visual.blocks.0.attn.mystery": torch.zeros(2)}),
        )
    with pytest.raises(CheckpointError, match="trans2embed.bias"):
        load_uni3d_into(model, _uni3d_file(tmp_path, enc, drop="point_encoder.trans2embed.bias"))


def test_convert_checkpoint_command(tmp_path, tiny, obs, stats):
    from fp3.commands.convert_checkpoint import Config, main

    rel = save_release_checkpoint(tmp_path / "fp3.pth", tiny, stats)
    assert main(Config(input=str(rel), output=str(tmp_path / "out"), model="tiny")) == 0
    model, s2, extra = load_checkpoint(tmp_path / "out")
    assert extra["layout"] == "release" and s2 is not None
    noise = torch.randn(2, 16, 10)
    assert torch.equal(model.sample(obs, noise=noise), tiny.sample(obs, noise=noise))
    uni = _uni3d_file(tmp_path, tiny.point_encoders["wrist"])
    assert main(Config(input=str(uni), output=str(tmp_path / "out2"), model="tiny")) == 0
    _, s3, extra2 = load_checkpoint(tmp_path / "out2")
    assert s3 is None and extra2["layout"] == "uni3d"
    assert main(Config(input=str(tmp_path / "nope.pth"), output=str(tmp_path / "x"), model="tiny")) == 2


def test_fused_qkv_uni3d_checkpoint_loads_with_timms_outputs(tmp_path, tiny):
    """A Uni3D-Ti/S model.pt saved from timm's fused-qkv EVA loads into our separate q/k/v encoder, which then
    computes what timm's fused attention computes (timm itself is the reference)."""
    import timm

    pe = tiny.cfg.point_encoder
    torch.manual_seed(13)
    fused = timm.create_model(pe.timm_model, pretrained=False, depth=pe.depth, drop_path_rate=0.0)
    assert fused.blocks[0].attn.qkv is not None  # timm's default layout for this model is fused
    donor = FP3Model(tiny.cfg).point_encoders["wrist"]
    donor.visual_blocks = fused.blocks
    with torch.no_grad():
        for blk in fused.blocks:  # non-zero q/v biases, so their placement is checked too
            blk.attn.q_bias.normal_()
            blk.attn.v_bias.normal_()
        for p in donor.parameters():  # the file is fp16: compare against the fp16-rounded weights
            p.copy_(p.half().float())
    path = _uni3d_file(tmp_path, donor)
    model = FP3Model(tiny.cfg).eval()
    load_uni3d_into(model, path)
    assert model.point_encoders["wrist"].visual_blocks[0].attn.qkv is None
    pc = torch.rand(2, 300, 6, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        torch.testing.assert_close(model.point_encoders["wrist"](pc), donor.eval()(pc), atol=1e-5, rtol=1e-4)
