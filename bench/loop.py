"""Benchmark of the closed loop on the twin with FP3 policies: sync against async.

For each mode it runs the twin in real time at 15 Hz with the live viewer serving (no browser attached) and
reports the achieved control rate, the loop period and its jitter (|period - 66.7 ms|, p50 and p99), the
policy's inference time, the ticks the watchdog held, and the viewer's redraw rate. The baseline row is the
same loop with a policy that costs nothing (the scripted circle), so the table separates the twin's and the
viewer's cost from the policy's.

Run: python bench/loop.py [--ticks 150] [--width 320 --height 180] [--device cpu] [--checkpoint PATH]
The tiny network has random weights (no trained checkpoint is needed to time it); the shipped checkpoint
(``fp3 demo``'s, or --checkpoint) runs at its own horizons, as ``fp3 demo`` runs it.
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
from _common import print_table  # noqa: E402


def tiny_checkpoint(folder: Path) -> Path:
    import torch

    from fp3.model.checkpoint import save_checkpoint
    from fp3.model.config import get_config
    from fp3.model.model import FP3Model
    from fp3.model.normalization import NormStats

    torch.manual_seed(0)
    stats = NormStats(
        action_min=(0.35, -0.2, 0.25, -1, -1, -1, -1, -1, -1, 0.0),
        action_max=(0.6, 0.2, 0.5, 1, 1, 1, 1, 1, 1, 1.0),
        proprio_min=(0.3, -0.3, 0.15, -3.2, -3.2, -3.2, 0.0),
        proprio_max=(0.7, 0.3, 0.6, 3.2, 3.2, 3.2, 1.0),
    )
    return save_checkpoint(folder, FP3Model(get_config("tiny")), stats)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(policy, mode: str, ticks: int, width: int, height: int) -> dict[str, float]:  # noqa: ANN001
    from fp3.runner import RunnerConfig, RunSession
    from fp3.runner.policies import runner_horizons
    from robot.sim import Twin, TwinConfig
    from viewer.server import LiveViewer, ViewerConfig

    viewer = LiveViewer(ViewerConfig(port=free_port()))
    viewer.start()
    viewer.wait_until_ready()
    try:
        with Twin(TwinConfig(width=width, height=height, realtime=True)) as twin, twin.env() as env:
            config = RunnerConfig(mode=mode, max_steps=ticks, **runner_horizons(policy))
            session = RunSession(env, policy, config, viewer=viewer)
            session.runner.warm_up("")
            t0 = time.perf_counter()
            result = session.run_episode("")
            wall = time.perf_counter() - t0
            stats = env.stats()
            recs = session.runner.records
            decided = np.array([r.decided_ns for r in recs], dtype=np.float64) / 1e9
            period = np.diff(decided)
            jitter = np.abs(period - 1 / 15)
            inference = [c.inference_s for c in session.runner.chunks]
            return {
                "hz": result.ticks / wall,
                "period_p50": 1000 * float(np.median(period)),
                "period_p99": 1000 * float(np.percentile(period, 99)),
                "jitter_p50": 1000 * float(np.median(jitter)),
                "jitter_p99": 1000 * float(np.percentile(jitter, 99)),
                "work_p50": stats.work_ms_p50,
                "inference_p50": 1000 * float(np.median(inference)) if inference else 0.0,
                "chunks": result.chunks,
                "holds": result.holds,
                "viewer_hz": viewer.frames_applied / wall,
                "dropped": viewer.queue.dropped,
            }
    finally:
        viewer.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--ticks", type=int, default=150, help="control ticks per mode (15 Hz: 150 is 10 s)")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=180)
    parser.add_argument(
        "--device", default=None, help="torch device of the policy (default: cuda if available)"
    )
    parser.add_argument("--checkpoint", default=None, help="a trained checkpoint (default: the shipped one)")
    args = parser.parse_args()

    import torch

    from fp3.runner import FP3ChunkPolicy, ScriptedCirclePolicy

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = tiny_checkpoint(Path(tmp) / "tiny")
        tiny = FP3ChunkPolicy.from_checkpoint(ckpt, device=device, zero_language=True, seed=0)
        results = {
            "baseline (no-cost policy), sync": run(
                ScriptedCirclePolicy(), "sync", args.ticks, args.width, args.height
            ),
            "tiny FP3, sync": run(tiny, "sync", args.ticks, args.width, args.height),
            "tiny FP3, async": run(tiny, "async", args.ticks, args.width, args.height),
        }
        from fp3.checkpoints import shipped_checkpoint

        path = Path(args.checkpoint) if args.checkpoint else shipped_checkpoint()
        trained = FP3ChunkPolicy.from_checkpoint(path, device=device, zero_language=True, seed=0)
        for mode in ("sync", "async"):
            results[f"{path.name}, {mode}"] = run(trained, mode, args.ticks, args.width, args.height)
    rows = []
    for name, r in results.items():
        rows.append(
            (
                name,
                f"{r['hz']:.1f}",
                f"{r['period_p50']:.1f} / {r['period_p99']:.1f}",
                f"{r['jitter_p50']:.1f} / {r['jitter_p99']:.1f}",
                f"{r['work_p50']:.1f}",
                f"{r['inference_p50']:.0f}",
                str(r["chunks"]),
                str(r["holds"]),
                f"{r['viewer_hz']:.1f}",
                str(r["dropped"]),
            )
        )
    print(
        f"twin {args.width}x{args.height}, 2 cameras, real time at 15 Hz, {args.ticks} ticks per row, "
        f"policy on {device}"
    )
    print_table(
        rows,
        (
            "loop",
            "Hz",
            "period ms p50/p99",
            "jitter ms p50/p99",
            "tick work ms p50",
            "inference ms p50",
            "chunks",
            "held ticks",
            "viewer Hz",
            "viewer dropped",
        ),
    )
    sync, asyn = results["tiny FP3, sync"], results["tiny FP3, async"]
    base = results["baseline (no-cost policy), sync"]
    print(
        f"async / sync control rate: {asyn['hz'] / sync['hz']:.2f}x; "
        f"sync / baseline: {sync['hz'] / base['hz']:.2f}x"
    )
    print(
        f"headline: tiny FP3 on the twin ({device}): async {asyn['hz']:.1f} Hz vs sync {sync['hz']:.1f} Hz "
        f"({asyn['hz'] / sync['hz']:.2f}x), inference p50 {asyn['inference_p50']:.0f} ms, "
        f"jitter p99 async {asyn['jitter_p99']:.0f} ms / sync {sync['jitter_p99']:.0f} ms"
    )


if __name__ == "__main__":
    main()
