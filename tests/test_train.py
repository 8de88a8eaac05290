"""Training: schedule and parameter groups, the sampler, the loss, the loss falling, exact resume, clear errors."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from fakes.terminal import FakeTerminal

from fp3.training.config import OptimConfig, TrainConfig, accumulation_steps
from fp3.training.optim import lr_factor, param_groups
from fp3.training.sampler import GlobalBatchSampler

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    from fp3.training.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(
        tmp_path_factory.mktemp("data"), n_train=4, n_val=1, length=16, n_points=64
    )


def small_config(manifest, out, **kw) -> TrainConfig:
    base = {
        "manifest": str(manifest),
        "out": str(out),
        "model": "tiny",
        "steps": 4,
        "global_batch": 4,
        "micro_batch": 2,
        "noise_samples": 4,
        "optim": OptimConfig(lr=1e-3, warmup_steps=2),
        "num_workers": 0,
        "save_every": 2,
        "log_every": 1,
        "val_every": 0,
        "progress": False,
        "tensorboard": False,
    }
    base.update(kw)
    return TrainConfig(**base)


# ------------------------------------------------------------------------------------------------ pieces
def test_paper_defaults():
    c = TrainConfig()
    assert (c.optim.lr, c.optim.weight_decay, c.optim.grad_clip, c.global_batch, c.optim.schedule) == (
        1e-4,
        0.1,
        1.0,
        128,
        "cosine",
    )


def test_lr_warmup_then_cosine_by_hand():
    def f(s):
        return lr_factor(s, total_steps=110, warmup_steps=10)

    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(10) == pytest.approx(1.0)
    assert f(60) == pytest.approx(0.5)  # half way through the cosine: (1 + cos(pi/2)) / 2
    assert f(35) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.25)))
    assert f(110) == pytest.approx(0.0, abs=1e-12)


def test_wsd_holds_the_peak_then_decays_over_its_last_steps_by_hand():
    def f(s, total=110):
        return lr_factor(s, total_steps=total, warmup_steps=10, schedule="wsd", decay_steps=40)

    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(10) == f(69) == 1.0  # stable until the decay's 40 steps
    assert f(70) == pytest.approx(1.0) and f(90) == pytest.approx(0.5)  # half way through the decay
    assert f(80) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.25)))
    assert f(110) == pytest.approx(0.0, abs=1e-12)
    # lengthened on a resume: the stable part grows, the decay moves to the new end
    assert f(90, total=200) == 1.0 and f(180, total=200) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="decay_steps"):
        OptimConfig(schedule="wsd")


def test_no_weight_decay_on_norms_and_biases():
    from fp3.model import FP3Model, get_config

    model = FP3Model(get_config("tiny"))
    decay, no_decay = param_groups(model, 0.1)
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    nd = set(no_decay["names"])
    d = set(decay["names"])
    assert "denoiser.encoder.blocks.0.ln_1.weight" in nd  # LayerNorm
    assert "point_encoders.wrist.encoder.first_conv.1.weight" in nd  # BatchNorm
    assert "denoiser.encoder.blocks.0.attn.key.bias" in nd
    assert "point_encoders.wrist.cls_pos" in nd
    assert "denoiser.encoder.blocks.0.attn.key.weight" in d
    assert "point_encoders.wrist.encoder.first_conv.0.weight" in d  # conv kernel
    assert d.isdisjoint(nd) and len(d) + len(nd) == len(list(model.parameters()))


def test_accumulation_makes_up_the_global_batch():
    assert accumulation_steps(128, 8, 0) == (16, 1)
    assert accumulation_steps(128, 8, 4) == (4, 4)
    assert accumulation_steps(128, 1, 16) == (16, 8)
    with pytest.raises(ValueError, match="micro_batch"):
        accumulation_steps(128, 8, 3)


def test_sampler_gives_the_same_global_batch_on_any_world_size():
    one = GlobalBatchSampler(10, global_batch=4, world_size=1, seed=3, total_steps=7)
    two = [
        GlobalBatchSampler(10, global_batch=4, rank=r, world_size=2, seed=3, total_steps=7) for r in range(2)
    ]
    for s in range(7):
        assert one.indices_for_step(s) == two[0].indices_for_step(s) + two[1].indices_for_step(s)
    stream = list(one)
    assert sorted(stream[:10]) == list(range(10)) and sorted(stream[10:20]) == list(
        range(10)
    )  # epochs are permutations
    resumed = GlobalBatchSampler(10, global_batch=4, world_size=1, seed=3, start_step=3, total_steps=7)
    assert list(resumed) == stream[12:]


def test_explicit_noise_loss_is_the_hand_computed_epsilon_mse():
    """FP3Model.loss(noise=, timesteps=) (what the training loop calls) against the DDPM forward process by hand,
    x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps, and against its own generator path with the same draws."""
    from fp3.model import FP3Model, get_config
    from fp3.training.loss import LossModule, item_noise

    torch.manual_seed(0)
    model = FP3Model(get_config("tiny")).eval()
    B, K = 3, 2
    batch = {
        "point_clouds": torch.rand(B, 2, 2, 64, 6),
        "proprio": torch.rand(B, 2, 7),
        "lang": torch.randn(B, 1024),
        "actions": torch.rand(B, 16, 10) * 2 - 1,
    }
    noise, t = item_noise([4, 9, 2], seed=1, k=K, pred_horizon=16, action_dim=10, num_train_timesteps=100)
    got = LossModule(model)(batch, noise, t).detach()
    with torch.no_grad():
        abar = model.scheduler.alphas_cumprod.double()[t].view(B, 1, 1)
        x0 = batch["actions"].double()
        tokens = model.encode_obs(batch)
        total = 0.0
        for k in range(K):
            xt = (abar.sqrt() * x0 + (1 - abar).sqrt() * noise[k].double()).float()
            pred = model.denoiser(xt, t, tokens)
            total += float(((pred.double() - noise[k].double()) ** 2).mean())
    assert float(got) == pytest.approx(total / K, rel=1e-5)
    # the generator path draws noise then timesteps; given the same draws it is the same loss
    ref = model.loss(batch, k_noise=K, generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    noise2 = torch.randn((K, B, 16, 10), generator=g)
    t2 = torch.randint(0, 100, (B,), generator=g)
    assert torch.allclose(model.loss(batch, noise=noise2, timesteps=t2), ref, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="noise must be"):
        model.loss(batch, noise=noise2[:, :2], timesteps=t2)
    with pytest.raises(ValueError, match="timesteps must lie"):
        model.loss(batch, noise=noise2, timesteps=t2 + 100)


# ------------------------------------------------------------------------------------------------ training
@pytest.mark.slow
def test_training_loss_falls_below_half(manifest, tmp_path):
    from fp3.training.loop import run_training

    cfg = small_config(
        manifest,
        tmp_path / "run",
        steps=20,
        micro_batch=4,
        save_every=20,
        val_every=10,
        val_batches=1,
        action_eval_every=20,
        action_eval_items=4,
        tensorboard=True,
    )
    r = run_training(cfg)
    assert len(r.losses) == 20 and all(math.isfinite(x) for x in r.losses)
    start, end = np.mean(r.losses[:2]), np.mean(r.losses[-4:])
    assert start > 0.8  # epsilon-MSE of an untrained net is about 1 (unit-variance noise)
    assert end < 0.5 * start, r.losses
    assert r.val[0]["val/loss"] > r.val[-1]["val/loss"]
    assert {"val/action_pos_err_mm", "val/action_gripper_err"} <= set(r.val[-1])
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if "train/loss" in x] == list(range(1, 21))
    assert any((tmp_path / "run" / "tensorboard").iterdir())
    # the end checkpoint is a plain checkpoint of our format
    from fp3.model.checkpoint import load_checkpoint

    model, stats, extra = load_checkpoint(r.checkpoint)
    assert extra["step"] == 20 and stats is not None and model.cfg.name == "tiny"


@pytest.mark.slow
def test_resume_is_bit_for_bit(manifest, tmp_path):
    from safetensors.torch import load_file

    from fp3.training.loop import run_training
    from fp3.training.state import latest_checkpoint

    # one thread in every run: --threads 0 follows the machine's load, and another thread count rounds the
    # floats of a step differently (CI: the weights differed after a resume on a loaded machine)
    cfg = small_config(manifest, tmp_path / "a", ema=True, threads=1)
    full = run_training(cfg)
    b = dataclasses.replace(cfg, out=str(tmp_path / "b"))
    first = run_training(b, stop_after=2)
    # a run killed while writing its next checkpoint leaves a half-written temporary folder behind
    junk = tmp_path / "b" / "checkpoints" / ".tmp-step_00000003-99999"
    junk.mkdir()
    (junk / "model.safetensors").write_bytes(b"half")
    assert latest_checkpoint(tmp_path / "b").name == "step_00000002"
    second = run_training(dataclasses.replace(b, resume=True))
    assert first.losses + second.losses == full.losses  # exact equality, not a tolerance
    logged = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [x["train/loss"] for x in logged] == full.losses  # one curve, no repeated steps
    wa = load_file(str(full.checkpoint / "model.safetensors"))
    wb = load_file(str(second.checkpoint / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    ea = load_file(str(full.checkpoint / "ema.safetensors"))
    eb = load_file(str(second.checkpoint / "ema.safetensors"))
    assert all(torch.equal(ea[k], eb[k]) for k in ea)
    assert not junk.exists()  # cleaned up by the next save

    # fp3 export --use-ema writes the averaged weights as a plain checkpoint
    from fp3.cli import main
    from fp3.model.checkpoint import load_checkpoint

    assert (
        main(["export", "--checkpoint", str(tmp_path / "a"), "--out", str(tmp_path / "ema"), "--use-ema"])
        == 0
    )
    exported, _, _ = load_checkpoint(tmp_path / "ema")
    params = dict(exported.named_parameters())
    assert all(torch.equal(params[k], v) for k, v in ea.items())
    assert any(not torch.equal(ea[k], wa[k]) for k in ea)  # the average is not the last weights


@pytest.mark.slow
def test_max_minutes_stops_with_a_checkpoint_that_resumes_to_the_same_run(manifest, tmp_path, monkeypatch):
    """A budget stop saves the step it stopped on, and --resume continues to exactly the run without one."""
    from safetensors.torch import load_file

    import fp3.training.loop as loop
    from fp3.training.state import latest_checkpoint

    cfg = small_config(manifest, tmp_path / "a", ema=True, threads=1, save_every=100)
    full = loop.run_training(cfg)
    # a clock that passes a minute per call to perf_counter: the 2.5-minute budget runs out after 3 steps
    clock = iter(range(10_000))
    monkeypatch.setattr(loop.time, "perf_counter", lambda: 60.0 * next(clock) / 2)
    b = dataclasses.replace(cfg, out=str(tmp_path / "b"), max_minutes=2.5)
    first = loop.run_training(b)
    monkeypatch.undo()
    assert first.budget_stop and 0 < first.step < cfg.steps
    assert latest_checkpoint(tmp_path / "b").name == f"step_{first.step:08d}"  # not on a save_every step
    second = loop.run_training(dataclasses.replace(b, resume=True, max_minutes=0))
    assert not second.budget_stop and second.step == cfg.steps
    assert first.losses + second.losses == full.losses
    wa = load_file(str(full.checkpoint / "ema.safetensors"))
    wb = load_file(str(second.checkpoint / "ema.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.slow
def test_resume_knows_its_data_by_content_not_by_the_path_typed(manifest, tmp_path, monkeypatch):
    """The same manifest named absolutely, or relatively from another folder, resumes; another manifest under
    the same relative path is refused; the closing decay's length may change."""
    import shutil

    from fp3.training.errors import CheckpointStateError
    from fp3.training.loop import run_training
    from fp3.training.synthetic import write_synthetic_dataset

    here = tmp_path / "here"
    shutil.copytree(manifest.parent, here / "data")
    monkeypatch.chdir(here)
    optim = OptimConfig(lr=1e-3, warmup_steps=1, schedule="wsd", decay_steps=2)
    cfg = small_config("data/" + manifest.name, tmp_path / "run", steps=6, optim=optim)
    run_training(cfg, stop_after=2)
    absolute = dataclasses.replace(cfg, manifest=str(here / "data" / manifest.name), resume=True)
    assert run_training(absolute, stop_after=1).step == 3
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(here / "data", elsewhere / "data")  # the same data, moved: still this run's
    monkeypatch.chdir(elsewhere)
    longer_decay = dataclasses.replace(cfg, resume=True, optim=dataclasses.replace(optim, decay_steps=3))
    assert run_training(longer_decay, stop_after=1).step == 4
    other = tmp_path / "other"
    write_synthetic_dataset(other / "data", n_train=4, n_val=1, length=16, n_points=64, seed=7)
    monkeypatch.chdir(other)  # "data/manifest.json" now names other data
    with pytest.raises(CheckpointStateError, match="manifest"):
        run_training(dataclasses.replace(cfg, resume=True))


@pytest.mark.slow
def test_resume_refuses_a_changed_config(manifest, tmp_path):
    from fp3.training.errors import CheckpointStateError
    from fp3.training.loop import run_training

    cfg = small_config(manifest, tmp_path / "run", steps=2)
    run_training(cfg, stop_after=2)
    with pytest.raises(CheckpointStateError, match="global_batch"):
        run_training(dataclasses.replace(cfg, resume=True, global_batch=2, micro_batch=1, steps=4))


# ------------------------------------------------------------------------------------------------ errors
def test_cli_reports_an_empty_manifest_without_a_traceback(tmp_path, capsys):
    from fp3.cli import main

    m = tmp_path / "manifest.json"
    m.write_text("[]")
    assert main(["train", "--manifest", str(m), "--out", str(tmp_path / "run"), "--model", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "lists no episodes" in err and "Traceback" not in err
    m.write_text(json.dumps([{"path": "gone/trajectory_pcd.h5", "lang": "x", "train": True}]))
    assert main(["train", "--manifest", str(m), "--out", str(tmp_path / "run"), "--model", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "missing: " in err and "gone/trajectory_pcd.h5" in err and "Traceback" not in err


def test_action_outside_the_normalisation_range_names_file_and_step(manifest):
    from fp3.data.dataset import FP3Dataset
    from fp3.data.normalize import NormStats
    from fp3.training.data import check_action_range
    from fp3.training.errors import ActionRangeError

    ds = FP3Dataset(manifest, split="train")
    check_action_range(ds)  # its own stats cover it
    acts = np.concatenate(ds.actions)
    narrow = NormStats(
        action_min=acts.min(0), action_max=acts.max(0) - np.r_[0.01, np.zeros(9)]
    )  # x max 1 cm short
    ds2 = FP3Dataset(manifest, split="train", stats=narrow)
    with pytest.raises(ActionRangeError, match=r"trajectory_pcd\.h5: action dimension 0 at step \d+"):
        check_action_range(ds2)


@pytest.mark.slow
def test_nan_loss_stops_saves_and_names_the_batch(manifest, tmp_path, monkeypatch):
    from fp3.training import loop
    from fp3.training.errors import NonFiniteLossError

    real = loop.LossModule.forward
    calls = {"n": 0}

    def poisoned(self, batch, noise, timesteps, *, sample=False):
        calls["n"] += 1
        out = real(self, batch, noise, timesteps, sample=sample)
        return out * float("nan") if calls["n"] >= 3 else out  # step 2 (two micro-batches a step)

    monkeypatch.setattr(loop.LossModule, "forward", poisoned)
    cfg = small_config(manifest, tmp_path / "run", steps=4, save_every=1)
    with pytest.raises(NonFiniteLossError, match=r"step 2: the loss is nan.*trajectory_pcd\.h5@\d+") as e:
        loop.run_training(cfg)
    dbg = tmp_path / "run" / "debug" / "nonfinite_step_00000002"
    assert (dbg / "batch_rank0.pt").is_file() and (dbg / "weights" / "model.safetensors").is_file()
    assert str(dbg) in str(e.value)
    from fp3.training.state import latest_checkpoint

    assert latest_checkpoint(tmp_path / "run").name == "step_00000001"  # the last good one is intact


def test_progress_shows_steps_eta_and_loss_then_a_summary(manifest, tmp_path, monkeypatch):
    import sys

    from fp3.training.loop import run_training

    term = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", term)
    cfg = small_config(manifest, tmp_path / "a", steps=3, progress=True)
    result = run_training(cfg)
    drawn = [x.strip() for x in term.text.split("\r") if x.strip().startswith("[train]")]
    assert drawn[0].startswith("[train] 1/3 steps 33% | ") and ", ETA " in drawn[0]
    assert f"| loss {result.losses[0]:.4f}, lr " in drawn[0] and drawn[0].endswith(" samples/s")
    assert drawn[-1].startswith(f"[train] 3 steps (at 3/3), last loss {result.losses[-1]:.4f}, ")
    # resumed: counts on from where it was; --no-progress: nothing
    term.text = ""
    run_training(dataclasses.replace(cfg, steps=4, resume=True))
    drawn = [x.strip() for x in term.text.split("\r") if x.strip().startswith("[train]")]
    assert drawn[0].startswith("[train] 4/4 steps 100% | ") and drawn[-1].startswith(
        "[train] 1 step (at 4/4)"
    )
    term.text = ""
    run_training(dataclasses.replace(cfg, out=str(tmp_path / "b"), progress=False))
    assert "[train]" not in term.text


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tiny", "twin"])  # epsilon with obs horizon 2; the clean chunk with 1
def test_validation_logs_chunk_quality_beside_the_demos(manifest, tmp_path, caplog, name):
    """Every validation logs the chunk-quality figures (metrics.jsonl, TensorBoard, the log line), each beside
    the demos' value, which is computed here by hand from the recorded actions. Validation changes no step:
    the losses are those of a run without it, and the action error is the same with or without the figures."""
    import logging

    from fp3.data.dataset import DatasetConfig, FP3Dataset, window_indices
    from fp3.model import get_config
    from fp3.training.chunk_quality import FIGURES, held_out_windows
    from fp3.training.loop import run_training

    mc = get_config(name)
    kw = {
        "model": name,
        "steps": 2,
        "threads": 1,
        "val_every": 1,
        "action_eval_every": 2,
        "action_eval_items": 3,
    }
    cfg = small_config(manifest, tmp_path / "a", chunk_seeds=2, tensorboard=True, **kw)
    with caplog.at_level(logging.INFO, logger="fp3.training.loop"):
        r = run_training(cfg)
    lines = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    logged = [x for x in lines if "val/loss" in x]
    assert [x["step"] for x in logged] == [1, 2] == [v["step"] for v in r.val]
    keys = {f"val/{f}{s}" for f in FIGURES for s in ("", "_demos")}
    for v in logged:
        assert keys <= set(v) and all(math.isfinite(v[k]) for k in keys)
        assert (
            v["val/chunk_jerk_mm"] > 0 and v["val/chunk_seed_spread_mm"] > 0 and v["val/chunk_pos_err_mm"] > 0
        )
    assert "val/action_pos_err_mm" not in logged[0] and "val/action_pos_err_mm" in logged[1]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "a" / "tensorboard"))
    acc.Reload()
    assert keys <= set(acc.Tags()["scalars"])
    said = [m.getMessage() for m in caplog.records if m.getMessage().startswith("step 2: ")]
    v = logged[1]
    for f in FIGURES:
        assert f"val/{f} {v[f'val/{f}']:.4g} (demos {v[f'val/{f}_demos']:.4g})" in said[0], said

    # the demos' own figures, by hand: the recorded (raw) action windows of the same held-out windows
    val = FP3Dataset(manifest, split="val", config=DatasetConfig(obs_horizon=mc.obs_horizon))
    jerks, crossings = [], []
    for i in held_out_windows(len(val), 3):
        item = val[i]
        _, act = window_indices(
            item["step"], len(val.actions[item["episode"]]), obs_horizon=mc.obs_horizon, pred_horizon=16
        )
        a = val.actions[item["episode"]][act]
        jerks.append(
            np.mean([np.linalg.norm(a[t + 1, :3] - 2 * a[t, :3] + a[t - 1, :3]) for t in range(1, 15)])
        )
        crossings.append(sum((a[t, 9] >= 0.5) != (a[t - 1, 9] >= 0.5) for t in range(1, 16)))
    assert v["val/chunk_jerk_mm_demos"] == pytest.approx(1000 * np.mean(jerks), rel=1e-4)
    assert v["val/chunk_gripper_crossings_demos"] == pytest.approx(np.mean(crossings))
    assert v["val/chunk_seed_spread_mm_demos"] == v["val/chunk_pos_err_mm_demos"] == 0.0

    # without the figures: the same action error (it is seed 0 of theirs); without validation: the same losses
    plain = run_training(small_config(manifest, tmp_path / "b", chunk_seeds=0, **kw))
    assert plain.losses == r.losses
    assert not any(k.startswith("val/chunk_") for k in plain.val[1])
    assert {k: x for k, x in plain.val[1].items() if "action" in k} == {
        k: x for k, x in r.val[1].items() if "action" in k
    }
    blind = run_training(small_config(manifest, tmp_path / "c", **{**kw, "val_every": 0}))
    assert blind.losses == r.losses and not blind.val


@pytest.mark.slow
def test_a_run_saved_before_chunk_seeds_existed_resumes(manifest, tmp_path):
    """``chunk_seeds`` (the chunk-quality noise seeds) came after runs that are still going: their saved config
    lacks it, and it changes no step, so a resume takes them (and may set it)."""
    from fp3.training.loop import run_training
    from fp3.training.state import STATE_FILE, latest_checkpoint

    cfg = small_config(manifest, tmp_path / "run", steps=2, save_every=1)
    run_training(cfg, stop_after=1)
    f = latest_checkpoint(tmp_path / "run") / STATE_FILE
    state = torch.load(f, weights_only=True)
    saved = json.loads(state["train_config"])
    del saved["chunk_seeds"]
    state["train_config"] = json.dumps(saved, sort_keys=True)
    torch.save(state, f)
    r = run_training(dataclasses.replace(cfg, resume=True, chunk_seeds=2))
    assert r.step == 2 and len(r.losses) == 1
