"""Chunk quality (fp3.training.chunk_quality): each figure on hand-made chunks whose value is known, the demos'
figures, batched calls against per-item ones, and scripts/chunk_quality.py on a run's checkpoints."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from fp3.training import chunk_quality as cq

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TP = 16


def chunk(pos=None, rot=None, grip=None, tp: int = TP) -> np.ndarray:
    """A (Tp, 10) chunk in robot units: positions (m), rotations (3x3 each, stored as their first two rows),
    gripper; defaults: at rest at the origin, identity rotation, gripper open."""
    c = np.zeros((tp, 10))
    c[:, :3] = 0.0 if pos is None else pos
    R = np.tile(np.eye(3), (tp, 1, 1)) if rot is None else rot
    c[:, 3:9] = R[:, :2, :].reshape(tp, 6)
    c[:, 9] = 0.0 if grip is None else grip
    return c


# ------------------------------------------------------------------------------------------------ per figure
def test_jerk_of_a_constant_acceleration_and_of_a_spike_by_hand():
    t = np.arange(TP)[:, None]
    accel = chunk(pos=0.5 * 0.002 * t**2 * np.array([[0.6, 0.8, 0.0]]))  # second difference 2 mm every step
    spike = np.zeros((TP, 3))
    spike[5, 1] = 0.003  # one step 3 mm aside: second differences 3, -6, 3 mm at steps 4, 5, 6
    straight = chunk(pos=0.01 * t * np.array([[1.0, 0.0, 0.0]]))  # constant velocity: no jerk
    got = cq.jerk_mm(np.stack([accel, chunk(pos=spike), straight]))
    assert got == pytest.approx([2.0, 12.0 / (TP - 2), 0.0], abs=1e-9)


def test_gripper_crossings_by_hand():
    g = np.zeros(TP)
    g[4:9] = 1.0  # closes at 4, opens at 9
    dither = np.where(np.arange(TP) % 2, 0.51, 0.49)  # crosses at every step
    at_half = np.r_[np.full(8, 0.5), np.full(8, 0.7)]  # 0.5 counts as closed: never crosses
    late = np.r_[np.zeros(12), np.ones(4)]
    got = cq.gripper_crossings(np.stack([chunk(grip=x) for x in (g, dither, at_half, late)]))
    assert got.tolist() == [2.0, TP - 1.0, 0.0, 1.0]


@pytest.mark.parametrize("obs_horizon, action_horizon", [(2, 8), (1, 4), (1, 16)])
def test_errors_count_only_the_executed_steps(obs_horizon, action_horizon):
    rng = np.random.default_rng(0)
    R = Rotation.random(TP, random_state=1).as_matrix()
    ex = np.zeros(TP, dtype=bool)
    ex[obs_horizon - 1 : obs_horizon - 1 + action_horizon] = True
    turn = Rotation.from_euler("z", np.where(ex, 10.0, 90.0)[:, None], degrees=True).as_matrix()
    truth = chunk(pos=rng.uniform(-0.5, 0.5, (TP, 3)), rot=R)
    # 5 mm and 10 degrees off on the executed steps; 300 mm and 90 degrees elsewhere, which must not count
    pred = chunk(
        pos=truth[:, :3] + np.where(ex[:, None], [0.003, -0.004, 0.0], [0.3, 0.0, 0.0]), rot=R @ turn
    )
    steps = cq.executed_steps(obs_horizon, action_horizon)
    assert cq.position_error_mm(pred, truth, steps) == pytest.approx(5.0, abs=1e-9)
    assert cq.rotation_error_deg(pred, truth, steps) == pytest.approx(10.0, abs=1e-6)
    figures = cq.chunk_quality(
        pred[None], truth[None], obs_horizon=obs_horizon, action_horizon=action_horizon
    )
    assert figures["chunk_pos_err_mm"] == pytest.approx(5.0) and figures[
        "chunk_rot_err_deg"
    ] == pytest.approx(10.0)
    assert figures["chunk_pos_err_mm_demos"] == figures["chunk_rot_err_deg_demos"] == 0.0


def test_rotation_error_agrees_with_fast_chunk_errors():
    """The angle is chunk_errors' (fp3.model.fast: 6D -> rotation by robot.geometry, the relative angle), whose
    figure is the largest over the chunk."""
    from fp3.model.fast import chunk_errors

    class Identity:  # chunk_errors un-normalises with its stats; these chunks are in robot units already
        @staticmethod
        def unnormalize_action(a):
            return np.asarray(a, dtype=np.float64)

    a = chunk(rot=Rotation.random(TP, random_state=2).as_matrix())
    b = chunk(rot=Rotation.random(TP, random_state=3).as_matrix())
    per_step = [cq.rotation_error_deg(a[t : t + 1], b[t : t + 1]) for t in range(TP)]
    _, largest = chunk_errors(a, b, stats=Identity())
    assert max(per_step) == pytest.approx(largest, abs=1e-6)
    assert cq.rotation_error_deg(a, b) == pytest.approx(np.mean(per_step))


def test_spread_is_the_mean_distance_between_seeds():
    base = chunk(pos=np.random.default_rng(4).uniform(-0.5, 0.5, (TP, 3)))
    seeds = np.stack([base + np.r_[s * 0.002, 0, 0, np.zeros(7)] for s in range(3)])  # 0, 2, 4 mm along x
    assert cq.seed_spread_mm(seeds) == pytest.approx((2.0 + 4.0 + 2.0) / 3)
    with pytest.raises(ValueError, match="2 seeds"):
        cq.seed_spread_mm(seeds[:1])


def test_the_figures_beside_the_demos_and_batched_against_per_item():
    """Two windows, three seeds: every figure of the batch is the mean of the per-window calls, and the demos'
    jerk and crossings are those of the recorded windows."""
    rng = np.random.default_rng(5)
    t = np.arange(TP)[:, None]
    demos = np.stack(
        [
            chunk(pos=0.5 * 0.001 * t**2 * np.array([[1.0, 0, 0]]), grip=(t[:, 0] >= 10).astype(float)),
            chunk(pos=0.01 * t * np.array([[0, 1.0, 0]])),
        ]
    )
    pred = demos[None] + 0.002 * rng.normal(size=(3, 2, TP, 10)) * np.r_[np.ones(3), np.zeros(7)]
    pred[..., 9] = rng.uniform(0, 1, (3, 2, TP))
    got = cq.chunk_quality(pred, demos, obs_horizon=2, action_horizon=8)
    assert list(got) == [f + s for f in cq.FIGURES for s in ("", "_demos")]
    assert got["chunk_jerk_mm_demos"] == pytest.approx((1.0 + 0.0) / 2)  # 1 mm and 0 mm
    assert got["chunk_gripper_crossings_demos"] == pytest.approx(0.5)  # one crossing, then none
    assert got["chunk_seed_spread_mm_demos"] == 0.0
    per_item = [
        cq.chunk_quality(pred[:, b : b + 1], demos[b : b + 1], obs_horizon=2, action_horizon=8)
        for b in range(2)
    ]
    for k, v in got.items():
        assert v == pytest.approx(np.mean([p[k] for p in per_item]), rel=1e-12, abs=1e-12), k
    # by hand, independently: the predicted chunks' jerk and crossings, with loops
    jerks, cross = [], []
    for s in range(3):
        for b in range(2):
            p = pred[s, b]
            jerks.append(
                np.mean(
                    [np.linalg.norm(p[i + 1, :3] - 2 * p[i, :3] + p[i - 1, :3]) for i in range(1, TP - 1)]
                )
            )
            cross.append(sum((p[i, 9] >= 0.5) != (p[i - 1, 9] >= 0.5) for i in range(1, TP)))
    assert got["chunk_jerk_mm"] == pytest.approx(1000 * np.mean(jerks))
    assert got["chunk_gripper_crossings"] == pytest.approx(np.mean(cross))
    one_seed = cq.chunk_quality(pred[0], demos, obs_horizon=2, action_horizon=8)
    assert "chunk_seed_spread_mm" not in one_seed
    with pytest.raises(ValueError, match="same windows"):
        cq.chunk_quality(pred[:, :1], demos, obs_horizon=2, action_horizon=8)
    line = cq.describe({f"val/{k}": v for k, v in got.items()} | {"val/loss": 0.5}, prefix="val/")
    assert f"jerk_mm {got['chunk_jerk_mm']:.4g} (demos {got['chunk_jerk_mm_demos']:.4g})" in line
    assert "loss 0.5" in line and "_demos" not in line


# ------------------------------------------------------------------------------------------------ sampling
@pytest.mark.parametrize("name", ["tiny", "twin"])
def test_held_out_chunks_batched_equal_per_window(tmp_path, name):
    """The sampled chunks of a batch of windows are each window's own (noise sliced out of the batch's)."""
    from fp3.data.dataset import DatasetConfig, FP3Dataset
    from fp3.model import FP3Model, get_config
    from fp3.training.data import make_collate
    from fp3.training.synthetic import write_synthetic_dataset

    manifest = write_synthetic_dataset(tmp_path, n_train=1, n_val=2, length=12, n_points=64)
    mc = get_config(name)
    torch.manual_seed(0)
    model = FP3Model(mc).eval()
    ds = FP3Dataset(
        manifest,
        split="val",
        config=DatasetConfig(obs_horizon=mc.obs_horizon, pred_horizon=mc.pred_horizon, roles=tuple(mc.views)),
    )
    collate = make_collate(mc.views)
    kw = {"pred_horizon": mc.pred_horizon, "action_dim": mc.action_dim, "seed": 1, "collate": collate}
    pred, gt = cq.held_out_chunks(lambda b, n: model.sample(b, noise=n), ds, items=3, seeds=2, **kw)
    idx = cq.held_out_windows(len(ds), 3)
    assert pred.shape == (2, 3, mc.pred_horizon, mc.action_dim) and len(idx) == 3
    noise = cq.seed_noise(1, 2, (3, mc.pred_horizon, mc.action_dim))
    for j, i in enumerate(idx):
        one = collate([ds[i]])
        assert np.array_equal(gt[j], one["actions"][0].numpy())
        for s in range(2):
            alone = model.sample(one, noise=noise[s, j : j + 1])[0].numpy()
            np.testing.assert_allclose(pred[s, j], alone, atol=2e-5)
    assert not np.allclose(pred[0], pred[1])  # the seeds differ


# ------------------------------------------------------------------------------------------------ the script
def _script():
    path = Path(__file__).resolve().parents[1] / "scripts" / "chunk_quality.py"
    spec = importlib.util.spec_from_file_location("chunk_quality_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tiny", "twin"])
def test_script_gives_the_training_logs_figures_for_a_runs_checkpoints(tmp_path, capsys, name):
    """Run folder in, one row per checkpoint out; the trained weights (--raw) give the figures the training log
    shows at that step, and by default a run with EMA is measured with its averaged weights."""
    from fp3.training.config import OptimConfig, TrainConfig
    from fp3.training.loop import run_training
    from fp3.training.synthetic import write_synthetic_dataset

    manifest = write_synthetic_dataset(tmp_path / "data", n_train=2, n_val=1, length=12, n_points=64)
    cfg = TrainConfig(
        manifest=str(manifest),
        out=str(tmp_path / "run"),
        model=name,
        steps=2,
        global_batch=2,
        noise_samples=2,
        optim=OptimConfig(lr=1e-3, warmup_steps=1),
        num_workers=0,
        threads=1,
        save_every=1,
        keep_last=0,
        val_every=1,
        action_eval_every=0,
        action_eval_items=3,
        chunk_seeds=2,
        ema=True,
        progress=False,
        tensorboard=False,
    )
    r = run_training(cfg)
    script = _script()
    assert (
        script.main(["--manifest", str(manifest), "--checkpoint", str(tmp_path / "run"), "--raw", "--json"])
        == 0
    )
    rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["step"] for x in rows] == [1, 2] and {x["weights"] for x in rows} == {"raw"}
    for row, logged in zip(rows, r.val):
        assert row["windows"] == 3 and row["seeds"] == 2
        for f in cq.FIGURES:
            for k in (f, f + "_demos"):
                assert row[k] == pytest.approx(logged[f"val/{k}"], rel=1e-9, abs=1e-9), k
    step2 = tmp_path / "run" / "checkpoints" / "step_00000002"
    assert script.main(["--manifest", str(manifest), "--checkpoint", str(step2)]) == 0
    out = capsys.readouterr().out
    row_line = next(x for x in out.splitlines() if "step_00000002" in x)
    assert " ema " in row_line and f"({rows[1]['chunk_jerk_mm_demos']:.3g})" in row_line
    assert "mean distance between seeds" in out
    ema_row = cq.checkpoint_chunk_quality(step2, manifest)
    assert ema_row["weights"] == "ema" and ema_row["chunk_jerk_mm"] != rows[1]["chunk_jerk_mm"]
    assert all(math.isfinite(v) for k, v in ema_row.items() if k.startswith("chunk_"))
    # a folder that is no checkpoint: one line, status 2
    assert script.main(["--manifest", str(manifest), "--checkpoint", str(tmp_path / "data")]) == 2
    assert "chunk_quality: " in capsys.readouterr().err
