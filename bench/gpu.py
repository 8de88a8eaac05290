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

Checks that fail the run (exit 1): Triton FPS picks != the torch loop's on the GPU (unless a rounding tie
flipped and every pick is still a farthest point, to 1e-5 relative in float64); graph chunk != eager bf16
chunk beyond 1e-2; a case that raised (its row says FAILED, its traceback is on stderr, the other cases still
run); targets are printed, not enforced. Weights are random (latency does not depend on
them). ``--quick``: fewer chunks and tiny only, to try the script. ``--device cpu``: the same code on the CPU
(a dry run of the script's logic where there is no GPU: no compile, no graph, no memory figures, Triton only
under TRITON_INTERPRET=1; its times are not GPU figures).

The configs are measured last first (large, the target, before a time limit can cut the run short); each
row is printed as soon as it is measured, and the whole table at the end in the given order; if the run is stopped
(bench/gpu.sh's time limit sends SIGTERM), the table of the rows measured so far is printed before it exits.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from inference import build, inputs

TICK_MS = 1000.0 / 15.0
DEVICE = "cuda"  # --device: "cpu" for a dry run of this script's logic


class Stopped(Exception):
    """SIGTERM (bench/gpu.sh's time limit): stop measuring, print what was measured."""


STOP = []  # set by the SIGTERM handler: a Stopped raised inside torch.compile comes out wrapped


def failed(rows: list, checks: list, case: str, variant: str, e: Exception) -> None:
    """A row and a failed check for a case that raised, its traceback on stderr; re-raises a stop."""
    if STOP:
        raise Stopped from e
    traceback.print_exc()
    add_row(rows, (case, variant, "", "", "", f"FAILED: {type(e).__name__}: {str(e).splitlines()[0][:160]}"))
    checks.append((f"{case}{', ' + variant if variant else ''}: ran", False))


def _sync() -> None:
    if DEVICE == "cuda":
        torch.cuda.synchronize()


def _reset_peak() -> None:
    if DEVICE == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()


def _peak_gib():
    return torch.cuda.max_memory_allocated() / 2**30 if DEVICE == "cuda" else ""


def pct(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def timed(fn, n: int, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        _sync()
        t = time.perf_counter()
        fn()
        _sync()
        out.append(time.perf_counter() - t)
    return out


def add_row(rows: list, row: tuple) -> None:
    """Keep the row for the final table and print it now (a run stopped later still shows it)."""
    rows.append(row)
    print("  measured: " + _line(*row), flush=True)


def fps_validity(xyz: torch.Tensor, idx: torch.Tensor) -> float:
    """The worst pick of FPS indices ``idx`` (B, n) of ``xyz`` (B, N, 3), as (squared distance of the pick to
    the earlier picks) / (largest such distance over the cloud), in float64: 1 for exact FPS at every pick,
    below 1 by about 1e-7 where a rounding tie was taken the other way, well below 1 for a wrong pick."""
    p = xyz.double()
    picked = torch.gather(p, 1, idx[..., None].expand(-1, -1, 3))
    d = torch.cdist(p, picked) ** 2  # (B, N, n)
    run = d.cummin(-1).values[..., :-1]  # (B, N, n-1): distance to picks 0..k, for the pick k+1
    best = run.max(1).values  # (B, n-1)
    got = torch.gather(run, 1, idx[:, 1:].unsqueeze(1))[:, 0]  # (B, n-1): run[b, idx[b, k+1], k]
    return float((got / best.clamp(min=1e-30)).min())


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

    from fp3.model.fps_kernel import fps_torch, fps_triton, triton_available
    from fp3.perception import PerceptionConfig, backproject, cloud_from_depth, crop_mask, transform_points
    from fp3.perception.gpu import DevicePerception

    # the kernel against the torch loop, compiled for this GPU (on the CPU only through Triton's interpreter)
    g = torch.Generator(device=DEVICE).manual_seed(0)
    xyz = torch.rand(4, 4000, 3, device=DEVICE, generator=g) * 2 - 1
    if triton_available():
        a, b = fps_triton(xyz, 512), fps_torch(xyz, 512)
        same = float((a == b).float().mean())
        # identical picks, or else every pick of the kernel a farthest point up to rounding (a near-tie taken
        # the other way changes every later pick, but each is still exact FPS: validity 1 - ~1e-7)
        valid = fps_validity(xyz, a)
        checks.append(
            (
                f"Triton FPS == torch loop on {DEVICE} (4 x 4000 -> 512): {100 * same:.1f}% same picks, worst "
                f"pick / farthest {valid:.7f}",
                same == 1.0 or valid > 1 - 1e-5,
            )
        )
    else:
        print("  Triton FPS check not run: no Triton here (CPU: set TRITON_INTERPRET=1)", flush=True)
    cfg = PerceptionConfig()
    frames = [[synthetic_view(10 * i + j, wrist=bool(j)) for j in range(2)] for i in range(ticks)]
    dev = DevicePerception(cfg, device=DEVICE)
    try:
        import fpsample  # noqa: F401  (the CPU path's FPS)

        has_cpu = True
    except ImportError:
        has_cpu = False
        print("  fpsample not importable: the CPU perception baseline is not measured", flush=True)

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
    if has_cpu:
        cpu(0)
    for i in range(min(ticks, 3)):  # warm-up (Triton compiles once per power-of-2 part size)
        gpu(i)
    for i in range(ticks):
        if has_cpu:
            t = time.perf_counter()
            c = cpu(i)
            t_cpu.append(time.perf_counter() - t)
        _sync()
        t = time.perf_counter()
        gc = gpu(i)
        _sync()
        t_gpu.append(time.perf_counter() - t)
        gc = gc.cpu().numpy()
        for j, (d, _, K, T) in enumerate(frames[i] if has_cpu else ()):
            p = transform_points(T, backproject(d, K)[0])
            p = p[crop_mask(p, cfg.crop_min, cfg.crop_max)]
            ratio.append(
                cKDTree(gc[j][:, :3]).query(p)[0].max() / cKDTree(c[j].points[:, :3]).query(p)[0].max()
            )
    g50, g99 = pct(t_gpu)
    case, where = "perception 2x320x180 -> 2x4000", "GPU (Triton FPS)" if DEVICE == "cuda" else DEVICE
    if not has_cpu:
        add_row(rows, (case, where, g50, g99, "", "no CPU baseline (fpsample missing); target <= 3 ms"))
        return g50, float("nan")
    c50, c99 = pct(t_cpu)
    cov = f"coverage GPU/CPU median {np.median(ratio):.3f}, worst {np.max(ratio):.3f}"
    add_row(rows, (case, "CPU (fpsample)", c50, c99, "", "baseline"))
    add_row(rows, (case, where, g50, g99, "", f"x{c50 / g50:.1f}; {cov}; target <= 3 ms"))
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
    model = build(name, DEVICE)
    label = f"{name} chunk"

    def measure(policy):
        _reset_peak()
        ts = timed(
            lambda: policy.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0),
            n,
        )
        return (*pct(ts), _peak_gib())

    fp32 = FP3Policy(model, stats, device=DEVICE, bf16=False)
    e50, e99, emem = measure(fp32)
    add_row(rows, (label, "eager fp32", e50, e99, emem, "reference"))
    # the release's chunk: fusion encoder re-run at every DDIM step, eager fp32
    from inference import obs_tensors

    obs = obs_tensors(DEVICE)
    noise = torch.randn(1, 16, 10, device=DEVICE)
    _reset_peak()
    with torch.no_grad():
        ts = timed(lambda: model.sample(obs, noise=noise, reencode_each_step=True), n)
    r50, r99 = pct(ts)
    add_row(rows, (label, "released-style (re-encode per step)", r50, r99, _peak_gib(), "baseline"))
    ref = [
        fp32.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=s)
        for s in range(5)
    ]
    results, p50s = {}, {}
    for variant, cfg in (
        ("fast bf16 (flash SDPA, no graph)", InferenceConfig(dtype="bf16", sdpa="flash")),
        ("fast bf16 + compile + CUDA graph", InferenceConfig.fastest(DEVICE)),
        (
            "same, encoders in bf16 too",
            dataclasses.replace(InferenceConfig.fastest(DEVICE), encoder_dtype="bf16"),
        ),
    ):
        t0 = time.perf_counter()
        pol = None
        try:
            pol = FP3Policy(model, stats, device=DEVICE, inference=cfg)
            pol.predict_normalized(
                point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=0
            )  # compile, capture
            setup = time.perf_counter() - t0
            p50, p99, mem = measure(pol)
            outs = [
                pol.predict_normalized(point_clouds=pcs, proprio=proprio, lang_embedding=lang, seed=s)
                for s in range(5)
            ]
        except Exception as e:  # one variant failing (a compile or capture error) does not lose the others
            failed(rows, checks, label, variant, e)
            continue
        finally:
            del pol
        errs = [chunk_errors(a, b, stats=stats) for a, b in zip(ref, outs)]
        mm, deg = max(e[0] for e in errs), max(e[1] for e in errs)
        results[variant] = outs
        p50s[variant] = p50
        note = f"x{e50 / p50:.1f} vs fp32, x{r50 / p50:.1f} vs released; vs fp32 {mm:.2f} mm {deg:.2f} deg; setup {setup:.0f} s"
        add_row(rows, (label, variant, p50, p99, mem, note))
    graph_variant = "fast bf16 + compile + CUDA graph"
    eager, graph = results.get("fast bf16 (flash SDPA, no graph)"), results.get(graph_variant)
    if eager is not None and graph is not None:
        diff = max(np.abs(a - b).max() for a, b in zip(eager, graph))
        # compiled kernels round bf16 differently; a stale graph input would differ by ~0.1-1
        checks.append(
            (f"{name}: graph chunk == eager bf16 chunk (max diff {diff:.1e} <= 1e-2)", diff <= 1e-2)
        )
    return p50s.get(graph_variant, float("nan"))  # the default fast path (encoders fp32), not the last row


def _cell(v) -> str:
    return f"{v:8.2f}" if isinstance(v, float) else f"{v:>8}"


def _line(case, variant, p50, p99, mem, note) -> str:
    return f"| {case:<34} | {variant:<36} | {_cell(p50)} | {_cell(p99)} | {_cell(mem)} | {note} |"


def print_table(rows: list, title: str) -> None:
    print(f"\n{title}")
    print(f"| {'case':<34} | {'variant':<36} | {'p50 ms':>8} | {'p99 ms':>8} | {'peak GiB':>8} | notes |")
    print(f"|{'-' * 36}|{'-' * 38}|{'-' * 10}|{'-' * 10}|{'-' * 10}|-------|")
    for row in rows:
        print(_line(*row))


def main() -> int:
    global DEVICE
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, default=100)
    ap.add_argument("--ticks", type=int, default=30)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--configs", default="tiny,base,large")
    ap.add_argument("--device", default="cuda", choices=("cuda", "cpu"), help="cpu: a dry run of the logic")
    args = ap.parse_args()
    DEVICE = args.device
    if DEVICE == "cuda" and not torch.cuda.is_available():
        print(
            "bench/gpu.py needs a CUDA GPU (the CPU benches are bench/inference.py and bench/perception.py; "
            "--device cpu runs this script's logic on the CPU)"
        )
        return 2
    if args.quick:
        args.chunks, args.ticks, args.configs = 10, 5, "tiny"
    try:
        import triton

        tv = triton.__version__
    except ImportError:
        tv = "none"
    gpu = torch.cuda.get_device_name() if DEVICE == "cuda" else "CPU (dry run, not GPU figures)"
    print(f"{gpu}, torch {torch.__version__}, triton {tv}, CUDA {torch.version.cuda}", flush=True)

    def stop(signum, frame):
        STOP.append(signum)
        raise Stopped

    signal.signal(signal.SIGTERM, stop)
    configs = args.configs.split(",")
    rows: list = []
    checks: list = []
    chunk: dict[str, float] = {}
    t0 = time.perf_counter()
    stopped = None
    perc_gpu = float("nan")
    try:
        try:
            perc_gpu, _ = bench_perception(args.ticks, rows, checks)
        except Exception as e:
            failed(rows, checks, "perception", "", e)
        print(f"  perception done ({time.perf_counter() - t0:.0f} s)", flush=True)
        # the last config (large: the target) first, so a run cut short by the time limit loses the
        # small ones; the table keeps the given order
        for name in reversed(configs):
            try:
                chunk[name] = bench_chunks(name, args.chunks, rows, checks)
            except Exception as e:  # e.g. out of memory: the other configs still run
                failed(rows, checks, f"{name} chunk", "", e)
            if DEVICE == "cuda":
                torch.cuda.empty_cache()  # the config's models are gone with bench_chunks' frame
            print(f"  {name} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    except Stopped:
        stopped = time.perf_counter() - t0
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # let the table print (timeout -k still kills)
    order = {f"{name} chunk": i for i, name in enumerate(configs)}
    rows.sort(key=lambda r: order.get(r[0], -1))  # stable: perception first, then the configs as given
    if configs[-1] in chunk:
        last = configs[-1]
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
    print_table(
        rows,
        f"FP3 on {gpu} (p50/p99 over {args.chunks} chunks, {args.ticks} perception ticks, after warm-up)",
    )
    if "large" in chunk:
        print(
            f"targets: large chunk p50 <= 12 ms: {chunk['large']:.2f} ms; perception <= 3 ms: {perc_gpu:.2f} ms"
        )
    ok = all(c for _, c in checks)
    for what, c in checks:
        print(f"check {'PASS' if c else 'FAIL'}: {what}")
    if stopped is not None:
        print(
            f"STOPPED by SIGTERM (the time limit) after {stopped:.0f} s: the table holds the rows measured so far"
        )
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0 if ok and stopped is None else 1


if __name__ == "__main__":
    sys.exit(main())
