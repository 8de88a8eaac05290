"""The one GPU benchmark of FP3 (run by bench/gpu.sh on a machine with a CUDA GPU): prints one table.

Rows, each with its baseline in the same run:

* perception: two synthetic 320x180 RGB-D views of a table scene -> two 4000-point clouds, the CPU path
  (fpsample) against fp3.perception.gpu on the GPU (Triton FPS), p50/p99 ms and the covering radius ratio
  (largest distance from an in-box point to its nearest sample, GPU / CPU; <= 1 is as good or better);
* chunk latency for tiny, base, large: eager fp32 (FP3Policy's reference path), the released-style chunk that
  re-runs the fusion encoder at every DDIM step (fp32, the baseline), the fast path in bf16 without graphs,
  bf16 + torch.compile + one CUDA graph (observation encoders fp32, the default), and the same with the
  encoders in bf16 too (``InferenceConfig.encoder_dtype``: what fp32 encoders cost); p50/p99 over ``--chunks`` chunks after warm-up, peak GPU memory,
  and the bf16 chunks' largest difference from fp32 on the same noise (mm, degrees);
* the closed loop's inference share of a 15 Hz tick (66.7 ms): perception + one chunk on the tick that
  predicts, and amortised over the Ta = 8 ticks a chunk serves.

Checks that fail the run (exit 1): Triton FPS picks != the torch loop's on the GPU (unless only a rounding
tie flipped: same covering radius); graph chunk != eager bf16 chunk beyond 1e-2; targets are printed, not
enforced. Weights are random (latency does not depend on
them). ``--quick``: fewer chunks and tiny only, to try the script.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference import build, inputs

TICK_MS = 1000.0 / 15.0


def pct(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def timed(fn, n: int, warmup: int = 3, sync: bool = True) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        if sync:
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if sync:
            torch.cuda.synchronize()
        out.append(time.perf_counter() - t)
    return out


# ------------------------------------------------------------------------------------------------ perception
def synthetic_view(seed: int, *, wrist: bool, w: int = 320, h: int = 180):
    """A 320x180 depth/rgb of a table plane (z = 0) with three boxes, seen from a pose looking down at it."""
    rng = np.random.default_rng(seed)
    fx = fy = 0.8 * w
    K = np.array([[fx, 0, w / 2], [0, fy, h / 2], [0, 0, 1.0]])
    eye = np.array([0.45, 0.0, 0.45]) if wrist else np.array([0.1, -0.7, 0.6])
    target = np.array([0.55, 0.0, 0.0]) + rng.normal(0, 0.01, 3)
    zc = (target - eye) / np.linalg.norm(target - eye)
    xc = np.cross(zc, [0, 0, 1.0])
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    T = np.eye(4)
    T[:3, :3] = np.stack([xc, yc, zc], axis=1)
    T[:3, 3] = eye
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - w / 2) / fx, (v - h / 2) / fy, np.ones_like(u, dtype=float)], -1) @ T[:3, :3].T
    t_hit = np.full((h, w), np.inf)
    t_plane = -eye[2] / rays[..., 2]
    t_hit = np.where(t_plane > 0, t_plane, t_hit)
    for c, s in (([0.5, 0.05, 0.04], 0.04), ([0.62, -0.1, 0.03], 0.03), ([0.45, -0.15, 0.06], 0.06)):
        lo, hi = np.array(c) - s, np.array(c) + s
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - eye) / rays, (hi - eye) / rays
        tn, tf = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
        t_hit = np.where((tn < tf) & (tn > 0) & (tn < t_hit), tn, t_hit)
    depth = (t_hit * 1.0).astype(np.float32)  # rays have unit z in the camera frame: t is planar depth
    depth[rng.random((h, w)) < 0.03] = np.nan  # dropouts, as a stereo camera has
    rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    return depth, rgb, K, T


def bench_perception(ticks: int, rows: list, checks: list) -> tuple[float, float]:
    from scipy.spatial import cKDTree

    from fp3.model.fps_kernel import fps_torch, fps_triton
    from fp3.perception import PerceptionConfig, backproject, cloud_from_depth, crop_mask, transform_points
    from fp3.perception.gpu import DevicePerception

    # the kernel against the torch loop, compiled for this GPU
    g = torch.Generator(device="cuda").manual_seed(0)
    xyz = torch.rand(4, 4000, 3, device="cuda", generator=g) * 2 - 1
    a, b = fps_triton(xyz, 512), fps_torch(xyz, 512)
    same = float((a == b).float().mean())

    def radius(idx):  # largest distance of a point to its nearest pick, per cloud
        picked = torch.gather(xyz, 1, idx[..., None].expand(-1, -1, 3))
        return torch.cdist(xyz, picked).min(-1).values.max(-1).values

    ratio = float((radius(a) / radius(b)).max())
    # identical picks, or (a rounding tie flipped by the kernel's fused multiply-adds) the same coverage
    checks.append(
        (
            (
                f"Triton FPS == torch loop on the GPU (4 x 4000 -> 512): {100 * same:.1f}% same picks, radius ratio "
                f"{ratio:.6f}"
            ),
            same == 1.0 or abs(ratio - 1) < 1e-3,
        )
    )
    cfg = PerceptionConfig()
    frames = [[synthetic_view(10 * i + j, wrist=bool(j)) for j in range(2)] for i in range(ticks)]
    dev = DevicePerception(cfg, device="cuda")

    def cpu(i):
        return [
            cloud_from_depth(depth=d, rgb=c, K=K, T_base_cam=T, config=cfg, seed=i)
            for d, c, K, T in frames[i]
        ]

    def gpu(i):
        f = frames[i]
        cloud, _, _ = dev.clouds(
            [x[0] for x in f], [x[1] for x in f], [x[2] for x in f], [x[3] for x in f], seed=i
        )
        return cloud

    t_cpu, t_gpu, ratio = [], [], []
    cpu(0), gpu(0), gpu(0)
    for i in range(ticks):
        t = time.perf_counter()
        c = cpu(i)
        t_cpu.append(time.perf_counter() - t)
        torch.cuda.synchronize()
        t = time.perf_counter()
        gc = gpu(i)
        torch.cuda.synchronize()
        t_gpu.append(time.perf_counter() - t)
        gc = gc.cpu().numpy()
        for j, (d, _, K, T) in enumerate(frames[i]):
            p = transform_points(T, backproject(d, K)[0])
            p = p[crop_mask(p, cfg.crop_min, cfg.crop_max)]
            ratio.append(
                cKDTree(gc[j][:, :3]).query(p)[0].max() / cKDTree(c[j].points[:, :3]).query(p)[0].max()
            )
    c50, c99 = pct(t_cpu)
    g50, g99 = pct(t_gpu)
    cov = f"coverage GPU/CPU median {np.median(ratio):.3f}, worst {np.max(ratio):.3f}"
    rows.append(("perception 2x320x180 -> 2x4000", "CPU (fpsample)", c50, c99, "", "baseline"))
    rows.append(
        (
            "perception 2x320x180 -> 2x4000",
            "GPU (Triton FPS)",
            g50,
            g99,
            "",
            f"x{c50 / g50:.1f}; {cov}; target <= 3 ms",
        )
    )
    return g50, c50


# ------------------------------------------------------------------------------------------------ chunks
def bench_chunks(name: str, n: int, rows: list, checks: list) -> float:
    from fp3.model.fast import InferenceConfig, chunk_errors
    from fp3.model.normalization import NormStats
    from fp3.model.policy import FP3Policy

    stats = NormStats(
        action_min=(0.2, -0.4, 0.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 0.0),
        action_max=(0.8, 0.4, 0.7, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
    )
    pcs, proprio, lang = inputs()
    model = build(name, "cuda")
    label = f"{name} chunk"

    def measure(policy):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        ts = timed(
            lambda: policy.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0),
            n,
        )
        return (*pct(ts), torch.cuda.max_memory_allocated() / 2**30)

    fp32 = FP3Policy(model, stats, device="cuda", bf16=False)
    e50, e99, emem = measure(fp32)
    rows.append((label, "eager fp32", e50, e99, emem, "reference"))
    # the release's chunk: fusion encoder re-run at every DDIM step, eager fp32
    from inference import obs_tensors

    obs = obs_tensors("cuda")
    noise = torch.randn(1, 16, 10, device="cuda")
    torch.cuda.reset_peak_memory_stats()
    with torch.no_grad():
        ts = timed(lambda: model.sample(obs, noise=noise, reencode_each_step=True), n)
    r50, r99 = pct(ts)
    rows.append(
        (
            label,
            "released-style (re-encode per step)",
            r50,
            r99,
            torch.cuda.max_memory_allocated() / 2**30,
            "baseline",
        )
    )
    ref = [
        fp32.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=s)
        for s in range(5)
    ]
    results = {}
    for variant, cfg in (
        ("fast bf16 (flash SDPA, no graph)", InferenceConfig(dtype="bf16", sdpa="flash")),
        ("fast bf16 + compile + CUDA graph", InferenceConfig.fastest("cuda")),
        (
            "same, encoders in bf16 too",
            dataclasses.replace(InferenceConfig.fastest("cuda"), encoder_dtype="bf16"),
        ),
    ):
        t0 = time.perf_counter()
        pol = FP3Policy(model, stats, device="cuda", inference=cfg)
        pol.predict_normalized(
            point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0
        )  # compile, capture
        setup = time.perf_counter() - t0
        p50, p99, mem = measure(pol)
        outs = [
            pol.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=s)
            for s in range(5)
        ]
        errs = [chunk_errors(a, b, stats=stats) for a, b in zip(ref, outs)]
        mm, deg = max(e[0] for e in errs), max(e[1] for e in errs)
        results[variant] = outs
        note = f"x{e50 / p50:.1f} vs fp32, x{r50 / p50:.1f} vs released; vs fp32 {mm:.2f} mm {deg:.2f} deg; setup {setup:.0f} s"
        rows.append((label, variant, p50, p99, mem, note))
        del pol
    eager, graph = results["fast bf16 (flash SDPA, no graph)"], results["fast bf16 + compile + CUDA graph"]
    diff = max(np.abs(a - b).max() for a, b in zip(eager, graph))
    # compiled kernels round bf16 differently; a stale graph input would differ by ~0.1-1
    checks.append((f"{name}: graph chunk == eager bf16 chunk (max diff {diff:.1e} <= 1e-2)", diff <= 1e-2))
    return p50


def _cell(v) -> str:
    return f"{v:8.2f}" if isinstance(v, float) else f"{v:>8}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, default=100)
    ap.add_argument("--ticks", type=int, default=30)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--configs", default="tiny,base,large")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        print(
            "bench/gpu.py needs a CUDA GPU (the CPU benches are bench/inference.py and bench/perception.py)"
        )
        return 2
    if args.quick:
        args.chunks, args.ticks, args.configs = 10, 5, "tiny"
    import triton

    gpu = torch.cuda.get_device_name()
    print(
        f"GPU {gpu}, torch {torch.__version__}, triton {triton.__version__}, CUDA {torch.version.cuda}",
        flush=True,
    )
    rows: list = []
    checks: list = []
    t0 = time.perf_counter()
    perc_gpu, _ = bench_perception(args.ticks, rows, checks)
    print(f"  perception done ({time.perf_counter() - t0:.0f} s)", flush=True)
    chunk = {}
    for name in args.configs.split(","):
        chunk[name] = bench_chunks(name, args.chunks, rows, checks)
        torch.cuda.empty_cache()  # the config's models are gone with bench_chunks' frame
        print(f"  {name} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    last = list(chunk)[-1]
    on_tick = perc_gpu + chunk[last]
    rows.append(
        (
            f"15 Hz tick ({TICK_MS:.1f} ms), {last}",
            "GPU perception + fastest chunk",
            on_tick,
            "",
            "",
            (
                f"{100 * on_tick / TICK_MS:.0f}% of the tick that predicts; "
                f"{100 * (perc_gpu + chunk[last] / 8) / TICK_MS:.0f}% amortised over Ta=8 ticks"
            ),
        )
    )
    print(f"\nFP3 on {gpu} (p50/p99 over {args.chunks} chunks, {args.ticks} perception ticks, after warm-up)")
    print(f"| {'case':<34} | {'variant':<36} | {'p50 ms':>8} | {'p99 ms':>8} | {'peak GiB':>8} | notes |")
    print(f"|{'-' * 36}|{'-' * 38}|{'-' * 10}|{'-' * 10}|{'-' * 10}|-------|")
    for case, variant, p50, p99, mem, note in rows:
        print(f"| {case:<34} | {variant:<36} | {_cell(p50)} | {_cell(p99)} | {_cell(mem)} | {note} |")
    if "large" in chunk:
        print(
            f"targets: large chunk p50 <= 12 ms: {chunk['large']:.2f} ms; perception <= 3 ms: {perc_gpu:.2f} ms"
        )
    ok = all(c for _, c in checks)
    for what, c in checks:
        print(f"check {'PASS' if c else 'FAIL'}: {what}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
