"""Benchmark of an FP3 training step: samples per second, peak memory, and the paper's run time extrapolated.

Run: python bench/train.py [--quick]; python bench/train.py --recipe [--quick] for the clean_table recipe, whole
(data loading included): before issue 14 on the code before it, and now, as the machine is and beside a
CPU-bound process; python bench/train.py --twin [--quick]: the twin recipe (issue 24) against the
clean_table_tiny recipe, whole steps, side by side.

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
    """Point-BERT's / Uni3D's own MiniPointNet forward: kernel-1 Conv1d on (B*G, C, M), the first baseline."""
    B, G, M, C = groups.shape
    f = net.first_conv(groups.reshape(B * G, M, C).transpose(1, 2))
    g = f.max(dim=2, keepdim=True).values
    f = net.second_conv(torch.cat([g.expand(-1, -1, M), f], dim=1))
    return f.max(dim=2).values.reshape(B, G, net.out_dim)


def concat_patch_forward(net, groups: torch.Tensor) -> torch.Tensor:
    """Our forward before the split of ``second_conv``'s first layer: matmuls on (rows, channels), with the
    group's max concatenated to every point (the second baseline)."""
    from fp3.model.uni3d import _pointwise

    B, G, M, C = groups.shape
    f = _pointwise(net.first_conv, groups.reshape(B * G * M, C)).reshape(B * G, M, -1)
    g = f.max(dim=1, keepdim=True).values
    f = torch.cat([g.expand(-1, M, -1), f], dim=2).reshape(B * G * M, -1)
    f = _pointwise(net.second_conv, f).reshape(B * G, M, net.out_dim)
    return f.max(dim=1).values.reshape(B, G, net.out_dim)


def bench_patch_encoder(*, repeats: int) -> tuple[dict[str, float], float]:
    """({variant: ms}, max |difference| to the Conv1d forward): forward + backward of tiny's mini-PointNet on
    one micro-batch of 64 items (64 x 2 frames x 2 views = 256 clouds of 64 groups x 16 points), train mode."""
    from fp3.model import get_config
    from fp3.model.uni3d import MiniPointNet

    pe = get_config("tiny").point_encoder
    torch.manual_seed(0)
    net = MiniPointNet(pe.pointnet_dims).train()
    groups = torch.randn(256, pe.num_group, pe.group_size, 6)
    variants = {
        "ours": net,
        "concat": lambda x: concat_patch_forward(net, x),
        "conv1d": lambda x: conv1d_patch_forward(net, x),
    }
    diff = max((f(groups) - conv1d_patch_forward(net, groups)).abs().max().item() for f in variants.values())

    def step(forward):
        def run() -> None:
            net.zero_grad(set_to_none=True)
            forward(groups).square().mean().backward()

        return run

    ms = time_steps([step(f) for f in variants.values()], lambda: None, repeats=repeats, warmup=1)
    return {k: 1000 * t for k, t in zip(variants, ms)}, diff


def bench_fps(*, repeats: int) -> tuple[float, float]:
    """(ms ours, ms the linalg.vector_norm loop before): FPS of tiny's 64 centres in one micro-batch's 256
    clouds of 1024 points, and checks that both pick the same points."""
    from fp3.model.uni3d import farthest_point_sample

    def norm_fps(xyz: torch.Tensor, n: int) -> torch.Tensor:
        B, N, _ = xyz.shape
        dist = torch.full((B, N), 1e10)
        farthest = torch.zeros(B, 1, 1, dtype=torch.long)
        picks = []
        for _ in range(n):
            picks.append(farthest)
            centre = torch.gather(xyz, 1, farthest.expand(B, 1, 3))
            torch.minimum(dist, torch.linalg.vector_norm(xyz - centre, dim=-1), out=dist)
            farthest = dist.argmax(-1).view(B, 1, 1)
        return torch.cat(picks, dim=1).view(B, n)

    xyz = torch.rand(256, 1024, 3, generator=torch.Generator().manual_seed(0))
    if not torch.equal(farthest_point_sample(xyz, 64), norm_fps(xyz, 64)):
        raise AssertionError("farthest_point_sample picks other points than the vector_norm loop")
    t_ours, t_norm = time_steps(
        [lambda: farthest_point_sample(xyz, 64), lambda: norm_fps(xyz, 64)],
        lambda: None,
        repeats=repeats,
        warmup=1,
    )
    return 1000 * t_ours, 1000 * t_norm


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
    ms, diff = bench_patch_encoder(repeats=reps)
    print()
    print_table(
        [
            ("(rows, channels) matmuls, global half once per group (ours)", f"{ms['ours']:.0f}", "1.00"),
            (
                "(rows, channels) matmuls, max concatenated per point (before)",
                f"{ms['concat']:.0f}",
                f"{ms['concat'] / ms['ours']:.2f}",
            ),
            ("kernel-1 Conv1d (Point-BERT)", f"{ms['conv1d']:.0f}", f"{ms['conv1d'] / ms['ours']:.2f}"),
        ],
        ("tiny mini-PointNet, forward + backward, 256 clouds", "ms", "x ours"),
    )
    print(f"same outputs: max |difference| {diff:.1e}")
    t_fps, t_norm = bench_fps(repeats=reps)
    print()
    print_table(
        [
            ("squared distances on (B, 3, N) (ours)", f"{t_fps:.0f}", "1.00"),
            ("linalg.vector_norm on (B, N, 3) (before)", f"{t_norm:.0f}", f"{t_norm / t_fps:.2f}"),
        ],
        ("FPS, 64 of 1024 points, 256 clouds", "ms", "x ours"),
    )
    print("same picks")


# ------------------------------------------------------------------------------------------ the recipe, whole
#: the clean_table recipe before issue 14 (checkpoint README of clean_table_tiny, first version): 4000-point
#: clouds that the model thinned to 1024, K = 8, micro-batch 32, torch's default threads (one per core)
RECIPE_BEFORE = {"n_points": 4000, "noise_samples": 8, "micro_batch": 32, "threads": "cores"}
_TINY_OVERRIDES = {"proprio_angles": "sincos", "point_encoder": {"patch_dropout": 0.25}}
#: the clean_table_tiny recipe (issue 14): clouds converted at the 1024 points tiny encodes, K = 4, one
#: micro-batch, threads from the load
RECIPE_TINY = {"n_points": 1024, "noise_samples": 4, "micro_batch": 64, "threads": "auto"}
#: the twin recipe (issue 24): the twin config (256 points and 32 groups per view, one ViT block, To 1, the
#: clean chunk as target; its own K 4 and overrides), the rest as the tiny recipe
RECIPE_TWIN = {"n_points": 256, "noise_samples": 4, "micro_batch": 64, "threads": "auto", "model": "twin"}
#: the code before issue 14 (the parent of its first commit): "today's code" of the issue, the baseline
CODE_BEFORE = "d8b4b52"


def _burn(stop) -> None:  # pragma: no cover - runs in a child process
    x = 0
    while not stop.is_set():
        x = (x * 1103515245 + 12345) % 2**31


def checkout_code(ref: str, dest: Path) -> Path | None:
    """The packages of commit ``ref`` of this repository extracted under ``dest`` (``git archive``), or None
    when there is no git history here (a tarball) or no such commit."""
    import subprocess

    repo = Path(__file__).resolve().parent.parent
    try:
        archive = subprocess.run(
            ["git", "-C", str(repo), "archive", ref, "fp3", "robot", "teleop", "calibration", "viewer"],
            check=True,
            capture_output=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    dest.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest


def recipe_samples_per_s(
    recipe: dict, manifest: Path, out: Path, *, steps: int, code: Path | None = None
) -> tuple[float, int]:
    """(median samples/s of the logged steps after the first, CPU threads it ran on) of a real ``fp3 train``
    run (data loading, per-item noise, forward, backward, AdamW, EMA) in a fresh process, so the thread setting
    takes effect; ``code`` runs another version of the packages (put first on PYTHONPATH)."""
    import json
    import os
    import re
    import subprocess

    env = dict(os.environ)
    env.pop("OMP_NUM_THREADS", None)
    cores = len(os.sched_getaffinity(0))
    if recipe["threads"] == "cores":
        env["OMP_NUM_THREADS"] = str(cores)
    if code is not None:
        env["PYTHONPATH"] = str(code)
    cmd = [
        sys.executable, "-m", "fp3.cli", "train", "--manifest", str(manifest), "--out", str(out),
        "--model", recipe.get("model", "tiny"), "--model-overrides",
        json.dumps(_TINY_OVERRIDES if recipe.get("model", "tiny") == "tiny" else {}),
        "--noise-samples", str(recipe["noise_samples"]), "--steps", str(steps), "--global-batch", "64",
        "--micro-batch", str(recipe["micro_batch"]), "--num-workers", "1", "--ema", "--log-every", "1",
        "--val-every", "0", "--action-eval-every", "0", "--save-every", str(steps), "--no-progress",
        "--no-tensorboard",
    ]  # fmt: skip
    run = subprocess.run(cmd, check=True, env=env, capture_output=True, text=True, cwd=code or None)
    rates = [json.loads(x)["train/samples_per_s"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    threads = re.search(r"training on (\d+) CPU thread", run.stderr)
    return float(np.median(rates[1:])), int(threads.group(1)) if threads else cores


def bench_twin_recipe(*, steps: int, repeats: int) -> None:
    """The twin recipe against the clean_table_tiny recipe (the baseline), whole ``fp3 train`` steps in fresh
    processes, alternating, on the machine as it is (its 1-minute load printed)."""
    import os
    import tempfile

    from fp3.training.synthetic import write_synthetic_dataset

    variants = [
        ("tiny recipe (clean_table_tiny): 1024 pts, To 2, 64 groups, 2 blocks, K 4", RECIPE_TINY),
        ("twin recipe: 256 pts, To 1, 32 groups, 1 block, K 4, clean-chunk target", RECIPE_TWIN),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        manifests = {
            r["n_points"]: write_synthetic_dataset(
                root / f"data{r['n_points']}", n_train=8, n_val=0, length=40, n_points=r["n_points"], seed=0
            )
            for _, r in variants
        }
        load = f"load {os.getloadavg()[0]:.1f}"
        got: list[list[float]] = [[] for _ in variants]
        threads: list[set[int]] = [set() for _ in variants]
        for rep in range(repeats):
            for i, (_, recipe) in enumerate(variants):
                rate, n = recipe_samples_per_s(
                    recipe, manifests[recipe["n_points"]], root / f"run-{i}-{rep}", steps=steps
                )
                got[i].append(rate)
                threads[i].add(n)
    base = float(np.median(got[0]))
    rows = [
        (load, name, "/".join(map(str, sorted(ns))), f"{np.median(r):.1f}", f"{np.median(r) / base:.2f}")
        for (name, _), r, ns in zip(variants, got, threads)
    ]
    print()
    print_table(rows, ("machine", "recipe, whole fp3 train step", "threads", "samples/s", "ratio"))
    print(f"medians of {repeats} alternated runs of {steps} steps each; ratio: against the tiny recipe")


def bench_recipe(*, steps: int, repeats: int) -> None:
    """The clean_table recipe before issue 14 on the code before it (the baseline), the same recipe on
    today's code, and the recipe now, side by side: as the machine is and with one CPU-bound process added
    beside it (what a shared machine does), alternating so that load changes hit all alike. Each row prints
    the 1-minute load average before it ran: "nothing added" is an idle machine only when that reads ~0."""
    import multiprocessing as mp
    import os
    import tempfile

    from fp3.training.synthetic import write_synthetic_dataset

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        manifests = {
            n: write_synthetic_dataset(root / f"data{n}", n_train=8, n_val=0, length=40, n_points=n, seed=0)
            for n in (RECIPE_BEFORE["n_points"], RECIPE_TINY["n_points"])
        }
        old = checkout_code(CODE_BEFORE, root / "code-before")
        variants = [
            (f"before: code {CODE_BEFORE}, 4000 pts, K 8, micro 32, threads = cores", RECIPE_BEFORE, old),
            ("before's recipe on today's code", RECIPE_BEFORE, None),
            ("now: today's code, 1024 pts, K 4, micro 64, threads from load", RECIPE_TINY, None),
        ]
        if old is None:
            print(f"no git history with {CODE_BEFORE} here: the baseline row is left out")
            variants = variants[1:]
        for added in ("nothing added", "one CPU-bound process added"):
            load = f"{added} (load {os.getloadavg()[0]:.1f})"
            stop = mp.Event()
            burner = mp.Process(target=_burn, args=(stop,), daemon=True) if added != "nothing added" else None
            if burner is not None:
                burner.start()
            try:
                got: list[list[float]] = [[] for _ in variants]
                threads: list[set[int]] = [set() for _ in variants]
                for rep in range(repeats):
                    for i, (_, recipe, code) in enumerate(variants):
                        out = root / f"run-{i}-{rep}-{len(rows)}"
                        rate, n = recipe_samples_per_s(
                            recipe, manifests[recipe["n_points"]], out, steps=steps, code=code
                        )
                        got[i].append(rate)
                        threads[i].add(n)
            finally:
                if burner is not None:
                    stop.set()
                    burner.join()
            base = float(np.median(got[0]))
            for (name, _, _), rates, ns in zip(variants, got, threads):
                rate = float(np.median(rates))
                rows.append((load, name, "/".join(map(str, sorted(ns))), f"{rate:.1f}", f"{rate / base:.2f}"))
    print()
    print_table(
        rows, ("machine", "clean_table recipe, whole fp3 train step", "threads", "samples/s", "ratio")
    )
    print("ratio: against the first row of the same machine state")


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    if "--twin" in sys.argv:
        bench_twin_recipe(steps=4 if quick else 12, repeats=1 if quick else 3)
    elif "--recipe" in sys.argv:
        bench_recipe(steps=4 if quick else 8, repeats=1 if quick else 2)
    else:
        main()
