"""LoRA: the release's targets and size, frozen base, small checkpoints that load on their base, merging."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest
import torch
from torch import nn

from fp3.training.config import LoRAConfig, OptimConfig, TrainConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _obs(B=2, N=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "point_clouds": torch.rand(B, 2, 2, N, 6, generator=g),
        "proprio": torch.rand(B, 2, 7, generator=g),
        "lang": torch.randn(B, 1024, generator=g),
    }


@pytest.mark.slow
def test_large_lora_is_the_released_61M_on_every_linear():
    """reference/fp3-architecture.md 6.2: ~30.8M (denoiser) + ~30.4M (obs encoder) = ~61.2M, 4.7% of 1.30B."""
    from fp3.model import FP3Model, get_config
    from fp3.training.lora import apply_lora

    with torch.device("meta"):
        model = FP3Model(get_config("large"))
        n_linear = sum(isinstance(m, nn.Linear) for m in model.modules())
        total = sum(p.numel() for p in model.parameters())
        targets = apply_lora(model, LoRAConfig())
    assert len(targets) == n_linear  # every Linear: both Uni3D trunks, the glue, the denoiser
    trainable = {n: p.numel() for n, p in model.named_parameters() if p.requires_grad}
    assert all(".lora_A." in n or ".lora_B." in n for n in trainable)
    n_train = sum(trainable.values())
    assert abs(n_train - 61.2e6) < 0.2e6
    assert 0.045 < n_train / total < 0.049
    # by hand for one Linear: r * (in + out) = 32 * (1024 + 1024) on a Uni3D-L q projection
    assert trainable["point_encoders.wrist.visual_blocks.0.attn.q_proj.lora_A.default.weight"] == 32 * 1024


def test_merged_equals_unmerged_including_the_tiny_trunks_attention():
    from fp3.model import FP3Model, get_config
    from fp3.training.lora import apply_lora, merge_lora

    torch.manual_seed(0)
    model = FP3Model(get_config("tiny"))
    base_out = None
    with torch.no_grad():
        model.eval()
        noise = torch.randn(2, 16, 10, generator=torch.Generator().manual_seed(1))
        base_out = model.sample(_obs(), noise=noise)
        targets = apply_lora(model, LoRAConfig())
        # the tiny (EVA02-Ti) trunk is built with separate q/k/v, so each projection is a wrapped Linear
        qkv = [f"point_encoders.wrist.visual_blocks.0.attn.{x}_proj" for x in "qkv"]
        assert set(qkv) <= set(targets)
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.05)
        # adapters on the q/k/v projections alone must change the output (they are in the forward path)
        only_qkv = {n: p.clone() for n, p in model.named_parameters() if "lora_B" in n}
        for n, p in model.named_parameters():
            if "lora_B" in n and not any(f".attn.{x}_proj." in n for x in "qkv"):
                p.zero_()
        qkv_out = model.sample(_obs(), noise=noise)
        assert (qkv_out - base_out).abs().max() > 1e-4
        for n, p in model.named_parameters():
            if n in only_qkv:
                p.copy_(only_qkv[n])
        unmerged = model.sample(_obs(), noise=noise)
        assert (unmerged - base_out).abs().max() > 1e-3
        merge_lora(model)
        assert not any("lora" in k or "base_layer" in k for k in model.state_dict())
        merged = model.sample(_obs(), noise=noise)
    assert torch.allclose(merged, unmerged, atol=2e-5), (merged - unmerged).abs().max()


@pytest.mark.slow
def test_finetune_trains_only_adapters_and_exports(tmp_path):
    import h5py

    from fp3.cli import main
    from fp3.data.processed import ATTR_SETTINGS
    from fp3.model import FP3Model, get_config
    from fp3.model.checkpoint import load_checkpoint, save_checkpoint
    from fp3.perception import PerceptionConfig
    from fp3.runner.policies import checkpoint_perception
    from fp3.training.errors import CheckpointStateError
    from fp3.training.loop import run_training
    from fp3.training.lora import ADAPTER_META, ADAPTER_WEIGHTS, load_lora_checkpoint, state_dict_hash
    from fp3.training.synthetic import write_synthetic_dataset

    manifest = write_synthetic_dataset(tmp_path / "data", n_train=3, n_val=1, length=12, n_points=64)
    # the data's perception settings, as fp3 convert records them, must reach the adapter and its export
    perception = dataclasses.asdict(PerceptionConfig(n_points=64, crop_min=(-1.0, -1.0, 0.01)))
    for path in (tmp_path / "data").glob("*/trajectory_pcd.h5"):
        with h5py.File(path, "a") as f:
            f.attrs[ATTR_SETTINGS] = json.dumps({"perception": perception})
    torch.manual_seed(3)
    base_model = FP3Model(get_config("tiny"))
    base_dir = save_checkpoint(tmp_path / "base", base_model)
    base_sd = {k: v.clone() for k, v in base_model.state_dict().items()}

    cfg = TrainConfig(
        manifest=str(manifest),
        out=str(tmp_path / "ft"),
        model="tiny",
        steps=3,
        global_batch=2,
        micro_batch=2,
        noise_samples=2,
        optim=OptimConfig(lr=1e-3, warmup_steps=1),
        num_workers=0,
        save_every=3,
        val_every=0,
        progress=False,
        tensorboard=False,
        lora=LoRAConfig(),
    )
    r = run_training(cfg, base=str(base_dir))
    ck = r.checkpoint
    meta = json.loads((ck / ADAPTER_META).read_text())
    assert meta["base_sha256"] == state_dict_hash(base_sd)
    assert not (ck / "model.safetensors").exists()
    assert os.path.getsize(ck / ADAPTER_WEIGHTS) < 0.4 * os.path.getsize(base_dir / "model.safetensors")

    # the fine-tuned model: every base parameter bit-identical, the adapters moved
    model, stats, _ = load_lora_checkpoint(ck)
    assert stats is not None
    sd = model.state_dict()
    bn_buffers = ("running_mean", "running_var", "num_batches_tracked")
    for k, v in base_sd.items():
        key = k if k in sd else k.rsplit(".", 1)[0] + ".base_layer." + k.rsplit(".", 1)[1]
        if k.endswith(bn_buffers):
            continue  # BatchNorm statistics update in train mode, as released; they are saved with the adapters
        assert torch.equal(sd[key], v), k
    assert checkpoint_perception(ck) == PerceptionConfig(n_points=64, crop_min=(-1.0, -1.0, 0.01))
    lora_b = [v for k, v in sd.items() if ".lora_B." in k]
    assert lora_b and all(v.abs().max() > 0 for v in lora_b)  # B starts at 0 (Gaussian init), so it trained

    # the base moves: the recorded path is a hint, the hash decides
    moved = tmp_path / "moved_base"
    (tmp_path / "base").rename(moved)
    with pytest.raises(CheckpointStateError, match="--base"):
        load_lora_checkpoint(ck)
    other = save_checkpoint(tmp_path / "other", FP3Model(get_config("tiny")))
    with pytest.raises(CheckpointStateError, match="not the same weights"):
        load_lora_checkpoint(ck, base=other)
    model, _, _ = load_lora_checkpoint(ck, base=moved)

    # fp3 export --merge-lora: a plain checkpoint whose outputs equal the unmerged model's
    assert (
        main(
            [
                "export",
                "--checkpoint",
                str(tmp_path / "ft"),
                "--out",
                str(tmp_path / "merged"),
                "--merge-lora",
                "--base",
                str(moved),
            ]
        )
        == 0
    )
    merged, _, extra = load_checkpoint(tmp_path / "merged")
    assert extra["base_sha256"] == meta["base_sha256"] and extra["perception"] == json.loads(
        json.dumps(perception)
    )
    noise = torch.randn(2, 16, 10, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        a = model.sample(_obs(), noise=noise)
        b = merged.sample(_obs(), noise=noise)
    assert torch.allclose(a, b, atol=2e-5), (a - b).abs().max()
    assert main(["export", "--checkpoint", str(ck), "--out", str(tmp_path / "x")]) == 2  # needs --merge-lora


@pytest.mark.slow
def test_cli_finetune_from_uni3d_initialised_encoders(tmp_path):
    """No FP3 base: the Uni3D-initialised model is written to <out>/base and the adapters name it by hash."""
    from fp3.cli import main
    from fp3.model import FP3Model, get_config
    from fp3.model.checkpoint import load_checkpoint
    from fp3.training.lora import ADAPTER_META, state_dict_hash
    from fp3.training.state import latest_checkpoint
    from fp3.training.synthetic import write_synthetic_dataset

    manifest = write_synthetic_dataset(tmp_path / "data", n_train=2, n_val=1, length=8, n_points=64)
    torch.manual_seed(11)
    donor = FP3Model(get_config("tiny")).point_encoders["wrist"]
    # Uni3D's key layout (DeepSpeed "module"): point_encoder.<ours>, with visual_* as point_encoder.visual.*
    uni = {
        "point_encoder." + (("visual." + k[len("visual_") :]) if k.startswith("visual_") else k): v.clone()
        for k, v in donor.state_dict().items()
    }
    torch.save({"module": uni}, tmp_path / "uni3d.pt")
    args = ["--manifest", str(manifest), "--out", str(tmp_path / "ft"), "--model", "tiny", "--steps", "1"]
    args += ["--global-batch", "2", "--noise-samples", "2", "--num-workers", "0", "--val-every", "0"]
    args += ["--no-progress", "--no-tensorboard", "--init-uni3d", str(tmp_path / "uni3d.pt")]
    assert main(["finetune", *args]) == 0
    base, _, _ = load_checkpoint(tmp_path / "ft" / "base")
    for view in ("wrist", "third_person"):
        enc = base.point_encoders[view].state_dict()
        assert all(torch.equal(enc[k], v) for k, v in donor.state_dict().items())
    meta = json.loads((latest_checkpoint(tmp_path / "ft") / ADAPTER_META).read_text())
    assert meta["base_sha256"] == state_dict_hash(base)


def test_content_hash_does_not_depend_on_the_file_layout(tmp_path):
    """The same weights in our folder and in the released .pth layout hash the same; other weights do not."""
    from fp3.model import FP3Model, get_config
    from fp3.model.checkpoint import save_checkpoint, save_release_checkpoint
    from fp3.training.lora import load_base, state_dict_hash

    torch.manual_seed(4)
    model = FP3Model(get_config("tiny"))
    ours, _, layout_ours = load_base(save_checkpoint(tmp_path / "ours", model))
    save_release_checkpoint(tmp_path / "released.pth", model)
    released, _, layout_rel = load_base(tmp_path / "released.pth", config=get_config("tiny"))
    assert (layout_ours, layout_rel) == ("ours", "release")
    assert state_dict_hash(ours) == state_dict_hash(released) == state_dict_hash(model)
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] += 1e-6
    assert state_dict_hash(model) != state_dict_hash(ours)


def test_checkpoint_loaders_read_a_lora_folders_stats_and_config(tmp_path):
    """fp3.model.checkpoint.load_stats / load_config take a LoRA folder (no model.safetensors) too."""
    from fp3.data.normalize import NormStats
    from fp3.model import FP3Model, get_config
    from fp3.model.checkpoint import CheckpointError, load_checkpoint, load_config, load_stats
    from fp3.training.lora import AdapterMeta, apply_lora, save_adapter

    model = FP3Model(get_config("tiny"))
    targets = apply_lora(model, LoRAConfig())
    stats = NormStats(action_min=[-1.0] * 9 + [0.0], action_max=[1.0] * 9 + [0.5])
    meta = AdapterMeta(base_sha256="0" * 64, base_hint="", base_layout="ours", lora={}, targets=targets)
    save_adapter(tmp_path / "ft", model, meta, stats=stats)
    assert not (tmp_path / "ft" / "model.safetensors").exists()
    assert load_stats(tmp_path / "ft") == stats
    assert load_stats(tmp_path / "ft" / "adapter.safetensors") == stats
    assert load_config(tmp_path / "ft") == model.cfg
    with pytest.raises(CheckpointError, match="missing model.safetensors"):
        load_checkpoint(tmp_path / "ft")
    save_adapter(tmp_path / "bare", model, meta)
    assert load_stats(tmp_path / "bare") is None
