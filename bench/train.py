"""Benchmark of an FP3 training step: samples per second, peak memory, and the paper's run time extrapolated.

Run: python bench/train.py [--quick]; python bench/train.py --recipe [--quick] for the clean_table recipe, whole
(data loading included), before and after issue 14, idle and beside a CPU-bound process.

A "sample" is one dataset window (To = 2 frames of two 4000-point clouds, a 16-step chunk) noised K = 8 times,
as in pre-training. Each row times the whole optimiser step the loop runs (per-item noise, forward, backward,
gradient clipping, AdamW) on in-memory batches, so data loading is not included. Rows:

* ``tiny`` on this CPU in fp32, and the baseline measured in the same run: ``FP3Model.loss`` + ``backward`` +
  AdamW alone (the ratio is the loop's overhead);
* with a CUDA GPU: ``base`` and ``large`` in bf16 autocast (and ``large`` in fp32 as the baseline), per GPU, with
  the peak memory, and the hours the paper's 3M steps at batch 128 would take on 8 such GPUs (perfect scaling
  assumed, so a lower bound), printed beside the paper's 48 h on 8 A800s.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np
import torch
from _common import print_table

PAPER_STEPS = 3_000_000
PAPER_BATCH = 128
PAPER_GPUS = 8
PAPER_HOURS = 48.0
N_POINTS = 4000
K = 8


def make_batch(cfg, B: int, device: torch.device) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(B, cfg.obs_horizon, len(cfg.views), N_POINTS, 3, generator=g) * 2 - 1
    rgb = torch.rand(B, cfg.obs_horizon, len(cfg.views), N_POINTS, 3, generator=g)
    return {
        "point_clouds": torch.cat([xyz, rgb], -1).to(device),
        "proprio": torch.rand(B, cfg.obs_horizon, cfg.proprio_dim, generator=g).to(device),
        "lang": torch.randn(B, cfg.lang_dim, generator=g).to(device),
        "actions": (torch.rand(B, cfg.pred_horizon, cfg.action_dim, generator=g) * 2 - 1).to(device),
    }


def time_steps(steps, sync, *, repeats: int, warmup: int) -> list[float]:
    """Median seconds of each step function, timed in alternation (so load changes hit all of them alike)."""
    for _ in range(warmup):
        for step in steps:
            step()
    sync()
    times: list[list[float]] = [[] for _ in steps]
    for _ in range(repeats):
        for i, step in enumerate(steps):
            t = time.perf_counter()
            step()
            sync()
            times[i].append(time.perf_counter() - t)
    return [float(np.median(t)) for t in times]


def bench(
    name: str, device: torch.device, *, micro: int, precision: str, repeats: int, baseline: bool = False
):
    """(samples/s of the loop's step, samples/s of the baseline or None, peak GiB or None) for ``micro`` items."""
    from fp3.model import FP3Model, get_config
    from fp3.training.config import OptimConfig
    from fp3.training.loss import LossModule, item_noise
    from fp3.training.optim import build_optimizer

    cfg = get_config(name)
    torch.manual_seed(0)
    model = FP3Model(cfg).to(device).train()
    lm = LossModule(model)
    opt = build_optimizer(model, OptimConfig())
    params = [p for p in model.parameters() if p.requires_grad]
    batch = make_batch(cfg, micro, device)
    cast = (
        (lambda: torch.autocast("cuda", dtype=torch.bfloat16))
        if precision == "bf16"
        else __import__("contextlib").nullcontext
    )
    pos = [0]

    def ours() -> None:
        noise, t = item_noise(
            range(pos[0], pos[0] + micro),
            seed=1,
            k=K,
            pred_horizon=cfg.pred_horizon,
            action_dim=cfg.action_dim,
            num_train_timesteps=cfg.num_train_timesteps,
        )
        pos[0] += micro
        opt.zero_grad(set_to_none=True)
        with cast():
            loss = lm(batch, noise.to(device), t.to(device))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()

    def plain() -> None:
        opt.zero_grad(set_to_none=True)
        with cast():
            loss = model.loss(batch, k_noise=K)
        loss.backward()
        opt.step()

    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    dts = time_steps([ours, plain] if baseline else [ours], sync, repeats=repeats, warmup=2)
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    return micro / dts[0], (micro / dts[1] if baseline else None), peak


def conv1d_patch_forward(net, groups: torch.Tensor) -> torch.Tensor:
    """Point-BERT's / Uni3D's own MiniPointNet forward: kernel-1 Conv1d on (B*G, C, M), the baseline."""
    B, G, M, C = groups.shape
    f = net.first_conv(groups.reshape(B * G, M, C).transpose(1, 2))
    g = f.max(dim=2, keepdim=True).values
    f = net.second_conv(torch.cat([g.expand(-1, -1, M), f], dim=1))
    return f.max(dim=2).values.reshape(B, G, net.out_dim)


def bench_patch_encoder(*, repeats: int) -> tuple[float, float, float]:
    """(ms ours, ms Conv1d baseline, max |difference|): forward + backward of tiny's mini-PointNet on one
    micro-batch of 16 items (16 x 2 frames x 2 views = 64 clouds of 64 groups x 16 points), train mode."""
    from fp3.model import get_config
    from fp3.model.uni3d import MiniPointNet

    pe = get_config("tiny").point_encoder
    torch.manual_seed(0)
    net = MiniPointNet(pe.pointnet_dims).train()
    groups = torch.randn(64, pe.num_group, pe.group_size, 6)
    diff = (net(groups) - conv1d_patch_forward(net, groups)).abs().max().item()

    def ours() -> None:
        net.zero_grad(set_to_none=True)
        net(groups).square().mean().backward()

    def conv() -> None:
        net.zero_grad(set_to_none=True)
        conv1d_patch_forward(net, groups).square().mean().backward()

    t_ours, t_conv = time_steps([ours, conv], lambda: None, repeats=repeats, warmup=2)
    return 1000 * t_ours, 1000 * t_conv, diff


def fit_micro(name: str, device: torch.device, precision: str, sizes=(32, 16, 8, 4, 2)):
    for m in sizes:
        try:
            sps, _, peak = bench(name, device, micro=m, precision=precision, repeats=5)
            result = (sps, peak)
        except torch.OutOfMemoryError:
            result = None
        torch.cuda.empty_cache()  # the model of that try is gone once bench() returned
        if result is not None:
            return m, result
    raise RuntimeError(f"{name}: even micro-batch {sizes[-1]} does not fit")


def hours_for_paper(samples_per_s_per_gpu: float) -> float:
    return PAPER_STEPS * PAPER_BATCH / (PAPER_GPUS * samples_per_s_per_gpu) / 3600.0


def main() -> None:
    quick = "--quick" in sys.argv
    rows = []
    cpu = torch.device("cpu")
    reps = 3 if quick else 7
    ours, plain, _ = bench("tiny", cpu, micro=4, precision="fp32", repeats=reps, baseline=True)
    rows.append(("tiny", "cpu", "fp32", "4", f"{ours:.2f}", f"{ours / plain:.2f}", "-", "-"))
    rows.append(
        ("tiny (baseline: FP3Model.loss + AdamW)", "cpu", "fp32", "4", f"{plain:.2f}", "1.00", "-", "-")
    )
    headline = f"tiny on CPU: {ours:.2f} samples/s per training step (fp32, micro-batch 4, K {K}); no CUDA GPU, base/large not measured"
    if torch.cuda.is_available():
        gpu = torch.device("cuda", 0)
        gname = torch.cuda.get_device_name(0)
        results = {}
        for name, prec in (("base", "bf16"), ("large", "bf16"), ("large", "fp32")):
            micro, (sps, peak) = fit_micro(name, gpu, prec)
            results[(name, prec)] = sps
            rows.append(
                (
                    name,
                    gname,
                    prec,
                    str(micro),
                    f"{sps:.1f}",
                    "",
                    f"{peak:.1f}",
                    f"{hours_for_paper(sps):.0f}",
                )
            )
        base_fp32 = results[("large", "fp32")]
        rows = [
            r if r[0] not in ("base", "large") else (*r[:5], f"{float(r[4]) / base_fp32:.2f}", *r[6:])
            for r in rows
        ]
        h = hours_for_paper(results[("large", "bf16")])
        headline = (
            f"large bf16 on {gname}: {results[('large', 'bf16')]:.1f} samples/s per GPU -> the paper's 3M steps x "
            f"batch 128 on 8 such GPUs: {h:.0f} h (paper: {PAPER_HOURS:.0f} h on 8 A800)"
        )
    print_table(
        rows,
        ("model", "device", "precision", "micro", "samples/s", "ratio", "peak GiB", "h for 3M x 128 on 8"),
    )
    print("ratio: tiny vs the baseline in the same run; GPU rows vs large fp32 in the same run")
    print(headline)
    t_ours, t_conv, diff = bench_patch_encoder(repeats=reps)
    print()
    print_table(
        [("matmul on (rows, channels) (ours)", f"{t_ours:.1f}", f"{t_conv / t_ours:.2f}"),
         ("kernel-1 Conv1d (Point-BERT, baseline)", f"{t_conv:.1f}", "1.00")],
        ("tiny mini-PointNet, forward + backward, 64 clouds", "ms", "speed-up"),
    )
    print(f"same outputs: max |difference| {diff:.1e}")


# ------------------------------------------------------------------------------------------ the recipe, whole
#: the clean_table recipe before issue 14 (checkpoint README of clean_table_tiny, first version): 4000-point
#: clouds that the model thinned to 1024, K = 8, micro-batch 32, torch's default threads (one per core)
RECIPE_BEFORE = {"n_points": 4000, "noise_samples": 8, "micro_batch": 32, "threads": "cores"}
#: the recipe now: clouds converted at the 1024 points tiny encodes, K = 4, one micro-batch, threads from the load
RECIPE_NOW = {"n_points": 1024, "noise_samples": 4, "micro_batch": 64, "threads": "auto"}


def _burn(stop) -> None:  # pragma: no cover - runs in a child process
    x = 0
    while not stop.is_set():
        x = (x * 1103515245 + 12345) % 2**31


def recipe_samples_per_s(recipe: dict, manifest: Path, out: Path, *, steps: int) -> float:
    """Median samples/s of the logged windows after the first of a real ``fp3 train`` run (data loading,
    per-item noise, forward, backward, AdamW, EMA), in a fresh process so the thread setting takes effect."""
    import json
    import os
    import subprocess

    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)
    if recipe["threads"] == "cores":
        env["OMP_NUM_THREADS"] = str(len(os.sched_getaffinity(0)))
    cmd = [
        sys.executable, "-m", "fp3.cli", "train", "--manifest", str(manifest), "--out", str(out),
        "--model", "tiny", "--model-overrides",
        json.dumps({"proprio_angles": "sincos", "point_encoder": {"patch_dropout": 0.25}}),
        "--noise-samples", str(recipe["noise_samples"]), "--steps", str(steps), "--global-batch", "64",
        "--micro-batch", str(recipe["micro_batch"]), "--num-workers", "1", "--ema", "--log-every", "3",
        "--val-every", "0", "--action-eval-every", "0", "--save-every", str(steps), "--no-progress",
        "--no-tensorboard",
    ]  # fmt: skip
    subprocess.run(cmd, check=True, env=env, capture_output=True)
    rates = [json.loads(x)["train/samples_per_s"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    return float(np.median(rates[1:]))


def bench_recipe(*, steps: int) -> None:
    """The clean_table recipe before and now, side by side, on an idle machine and with one CPU-bound process
    beside it (what a shared machine does), alternating so that load changes hit both alike."""
    import multiprocessing as mp
    import tempfile

    from fp3.training.synthetic import write_synthetic_dataset

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        manifests = {
            n: write_synthetic_dataset(root / f"data{n}", n_train=8, n_val=0, length=40, n_points=n, seed=0)
            for n in (RECIPE_BEFORE["n_points"], RECIPE_NOW["n_points"])
        }
        for load in ("idle", "one CPU-bound process beside it"):
            stop = mp.Event()
            burner = mp.Process(target=_burn, args=(stop,), daemon=True) if load != "idle" else None
            if burner is not None:
                burner.start()
            try:
                got: dict[str, list[float]] = {"before": [], "now": []}
                for rep in range(2):
                    for name, recipe in (("before", RECIPE_BEFORE), ("now", RECIPE_NOW)):
                        out = root / f"run-{name}-{rep}-{len(rows)}"
                        got[name].append(
                            recipe_samples_per_s(recipe, manifests[recipe["n_points"]], out, steps=steps)
                        )
            finally:
                if burner is not None:
                    stop.set()
                    burner.join()
            before, now = float(np.median(got["before"])), float(np.median(got["now"]))
            rows.append((load, "before (4000 pts, K 8, micro 32, threads = cores)", f"{before:.1f}", "1.00"))
            rows.append((load, "now (1024 pts, K 4, micro 64, threads from load)", f"{now:.1f}", f"{now / before:.2f}"))
    print()
    print_table(rows, ("machine", "clean_table recipe, whole fp3 train step", "samples/s", "ratio"))


if __name__ == "__main__":
    if "--recipe" in sys.argv:
        bench_recipe(steps=7 if "--quick" in sys.argv else 13)
    else:
        main()
