"""Per-chunk latency of FP3 (tiny, base, large) on this machine: `python bench/inference.py`.

One chunk = both point encoders on the two frames (2 views x 2 frames of 4000 points), the fusion encoder,
and the DDIM loop (10 steps as released) of the causal decoder; batch 1, as at robot time. Weights are random
(latency does not depend on them). Reported: the median of repeated runs, and

* on the CPU: fp32 for each config; the gain from running the encoders once per chunk, against the release's
  per-step fusion encoder and against recomputing the point encoders too at every step;
* on a CUDA GPU: ``large`` in bf16 eagerly and with the whole chunk captured in a CUDA graph (FP3Policy's
  ``cuda_graph=True``), plus fp32 eager as the baseline.

Options: ``--skip-large-cpu`` (large on CPU takes tens of seconds per chunk on 2 cores), ``--repeats N``,
``--threads N`` (default 1, see below), ``--cpu-only`` / ``--gpu-only``.
The last line is the headline figure.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fp3.model import FP3Model, get_config
from fp3.model.normalization import NormStats
from fp3.model.policy import FP3Policy

NORM_WEIGHTS = ("norm1.weight", "norm2.weight", "ln_1.weight", "ln_2.weight", "ln.weight", "norm.weight")
NORM_WEIGHTS += ("fc_norm.weight", "first_conv.1.weight", "second_conv.1.weight")


def build(name: str, device: str) -> FP3Model:
    """A model with random weights, built on the meta device and filled in place (fast even for large)."""
    cfg = get_config(name)
    with torch.device("meta"):
        model = FP3Model(cfg)
    model = model.to_empty(device=device)
    model.materialize_nonpersistent_buffers(device)
    g = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        for n, p in model.named_parameters():
            if n.endswith(NORM_WEIGHTS):
                p.fill_(1.0)
            else:
                p.normal_(0.0, 0.02, generator=g)
        for n, b in model.named_buffers():
            if n.endswith("running_var"):
                b.fill_(1.0)
            elif n.endswith(("running_mean", "k_bias", "num_batches_tracked")):
                b.zero_()
    return model.eval()


def inputs(seed: int = 0, n: int = 4000):
    rng = np.random.default_rng(seed)
    pcs = {
        v: np.concatenate([rng.uniform(-0.8, 0.8, (2, n, 3)), rng.uniform(0, 1, (2, n, 3))], -1).astype(
            np.float32
        )
        for v in ("wrist", "third_person")
    }
    return pcs, rng.uniform(-1, 1, (2, 7)), rng.standard_normal(1024).astype(np.float32)


def stats() -> NormStats:
    return NormStats(action_min=(-1.0,) * 10, action_max=(1.0,) * 10)


def timed(fn, repeats: int, warmup: int = 1, sync: bool = False) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        if sync:
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if sync:
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1000.0


def interleaved(cases: dict, repeats: int, warmup: bool = True) -> dict[str, float]:
    """Medians (ms) of cases timed in alternating rounds, so that drifting machine load hits them alike."""
    for fn in cases.values() if warmup else ():
        fn()
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for k, fn in cases.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) * 1000.0 for k, v in times.items()}


def naive_per_step(model: FP3Model, obs: dict, noise: torch.Tensor) -> torch.Tensor:
    """Point encoders and fusion encoder recomputed at every denoising step (what we avoid)."""
    return model.sampler().run(lambda x, t: model.denoiser(x, t, model.encode_obs(obs)), noise)


def obs_tensors(device: str) -> dict:
    pcs, proprio, lang = inputs()
    pc = torch.from_numpy(np.stack([pcs["wrist"], pcs["third_person"]], axis=1)[None]).to(device)
    return {
        "point_clouds": pc,
        "proprio": torch.from_numpy(proprio.astype(np.float32)[None]).to(device),
        "lang": torch.from_numpy(lang[None]).to(device),
    }


def bench_cpu(name: str, reps: int, show) -> float:
    """One config on the CPU: the chunk via FP3Policy, then encoders once vs per step. Returns the chunk ms."""
    pcs, proprio, lang = inputs()
    model = build(name, "cpu")
    pol = FP3Policy(model, stats(), device="cpu")
    ms = timed(
        lambda: pol.predict(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0),
        reps,
        warmup=int(name == "tiny"),
    )
    show(f"{name} chunk fp32 (encoders once)", "cpu", ms)
    if name == "large":
        return ms
    obs = obs_tensors("cpu")
    noise = torch.randn(1, 16, 10)
    cases = {
        "once": lambda: model.sample(obs, noise=noise),
        "release": lambda: model.sample(obs, noise=noise, reencode_each_step=True),
    }
    if name == "tiny":  # all encoders per step costs ~10x a chunk: only where that is cheap
        cases["naive"] = lambda: naive_per_step(model, obs, noise)
        # the fast path (fp3.model.fast) on the CPU, against the eager chunk ("once") in the same rounds
        from fp3.model.fast import ChunkRunner, InferenceConfig

        pc, pr, la = obs["point_clouds"], obs["proprio"], obs["lang"]
        for dt in ("fp32", "bf16"):
            runner = ChunkRunner(model, config=InferenceConfig(dtype=dt), num_inference_steps=10)
            cases[f"fast {dt}"] = lambda r=runner: r(pc, pr, la, noise=noise)
    med = interleaved(cases, reps if name == "tiny" else 1, warmup=name == "tiny")
    show(
        f"{name} fusion encoder per step (release)",
        "cpu",
        med["release"],
        f"x{med['release'] / med['once']:.2f} vs once ({med['once']:.1f} ms)",
    )
    for dt in ("fp32", "bf16"):
        if f"fast {dt}" in med:
            show(
                f"{name} fast path {dt} (fp3.model.fast)",
                "cpu",
                med[f"fast {dt}"],
                f"x{med['once'] / med[f'fast {dt}']:.2f} vs eager fp32 ({med['once']:.1f} ms)",
            )
    if "naive" in med:
        show(
            f"{name} all encoders per step (naive)",
            "cpu",
            med["naive"],
            f"x{med['naive'] / med['once']:.2f} vs once",
        )
    return ms


def bench_gpu(name: str, reps: int, show) -> tuple[float, float, float]:
    """One config on the GPU: fp32 eager, bf16 eager, bf16 CUDA graph. Returns their ms."""
    pcs, proprio, lang = inputs()
    model = build(name, "cuda")
    fp32 = FP3Policy(model, stats(), device="cuda", bf16=False)
    eager = FP3Policy(model, stats(), device="cuda", bf16=True)
    graph = FP3Policy(model, stats(), device="cuda", bf16=True, cuda_graph=True)

    def run(p: FP3Policy):
        return p.predict(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0)

    t32 = timed(lambda: run(fp32), reps, warmup=2, sync=True)
    tbf = timed(lambda: run(eager), reps, warmup=2, sync=True)
    tg = timed(lambda: run(graph), reps, warmup=2, sync=True)
    diff = np.abs(run(eager).normalized - run(graph).normalized).max()
    show(f"{name} chunk fp32 eager", "cuda", t32)
    show(f"{name} chunk bf16 eager", "cuda", tbf, f"x{t32 / tbf:.2f} vs fp32")
    show(
        f"{name} chunk bf16 CUDA graph", "cuda", tg, f"x{t32 / tg:.2f} vs fp32, max |graph-eager| {diff:.1e}"
    )
    if name == "large":
        obs = obs_tensors("cuda")
        noise = torch.randn(1, 16, 10, device="cuda")
        with torch.autocast("cuda", dtype=torch.bfloat16):
            once = timed(lambda: model.sample(obs, noise=noise), reps, sync=True)
            release = timed(lambda: model.sample(obs, noise=noise, reencode_each_step=True), reps, sync=True)
        show(
            "large fusion encoder per step (release) bf16",
            "cuda",
            release,
            f"x{release / once:.2f} vs once ({once:.1f} ms)",
        )
    return t32, tbf, tg


def main() -> int:
    import os

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-large-cpu", action="store_true")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--cpu-only", action="store_true")
    ap.add_argument("--gpu-only", action="store_true")
    # one thread by default: the 2 cores here are shared, and with 2 OpenMP threads a chunk's time swings 10x
    # whenever another job holds a core; one thread gives stable medians (0: torch's default)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    def show(name: str, where: str, ms: float, note: str = "") -> None:
        print(f"  {name:<44} {where:<10} {ms:>10.1f} ms  {note}", flush=True)

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else None
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, load average {load:.1f} on "
        f"{os.cpu_count()} cores" + (f", GPU {gpu}" if gpu else ", no GPU")
    )
    print(f"  {'case':<44} {'device':<10} {'median':>13}")
    headline = "no CPU run"
    with torch.no_grad():
        if not args.gpu_only:
            cpu_tiny = bench_cpu("tiny", args.repeats, show)
            bench_cpu("base", 2, show)
            if not args.skip_large_cpu:
                bench_cpu("large", 1, show)
            headline = f"tiny chunk on this CPU: {cpu_tiny:.1f} ms (fp32, median)"
        if gpu and not args.cpu_only:
            for name in ("tiny", "base", "large"):
                t32, tbf, tg = bench_gpu(name, args.repeats * 3, show)
                torch.cuda.empty_cache()
            headline = f"large bf16 + CUDA graph on {gpu}: {tg:.1f} ms per chunk (bf16 eager {tbf:.1f}, fp32 {t32:.1f})"
    print(headline)
    return 0


if __name__ == "__main__":
    sys.exit(main())
