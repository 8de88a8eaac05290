"""Benchmark of the data path: DataLoader samples per second (0 and 2 workers) and convert frames per second.

(c) A manifest of synthetic processed episodes (2 views x 4000 points, float16, gzip, as ``fp3 convert`` writes
    them) read through ``FP3Dataset`` + ``torch.utils.data.DataLoader`` (batch 8), with 0 and 2 workers.
(d) A twin episode recorded with the raw writer (320x180 RGB-D, two cameras), converted with ``run_convert``
    (1 worker, and 2 workers over two copies of it); frames per second of output.

Run: python bench/data.py [--steps 40]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np
from _common import print_table


def make_processed(folder: Path, n_episodes: int, T: int, n_points: int = 4000) -> Path:
    from fp3.data.processed import ManifestEntry, ProcessedEpisode, write_manifest, write_processed

    rng = np.random.default_rng(0)
    entries = []
    for i in range(n_episodes):
        t = np.arange(T)
        cart = np.c_[0.4 + 0.001 * t, np.zeros(T), np.full(T, 0.3), np.full(T, np.pi), np.zeros(T), 0.01 * t]
        clouds = {r: rng.random((T, n_points, 6), dtype=np.float32) for r in ("wrist", "third_person")}
        ep = ProcessedEpisode(
            clouds=clouds,
            cartesian_position=cart,
            gripper_position=t / T,
            action_cartesian_position=cart,
            action_gripper_position=t / T,
            instruction="bench",
            attrs={"fp3_convert_settings": "{}"},
        )
        p = folder / f"ep{i}" / "trajectory_pcd.h5"
        write_processed(p, ep)
        entries.append(ManifestEntry(path=str(p.relative_to(folder)), lang="bench"))
    write_manifest(folder / "manifest.json", entries)
    return folder / "manifest.json"


def loader_rate(manifest: Path, workers: int, batches: int, *, torch_threads: int | None = None) -> float:
    import torch

    before = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    try:
        return _loader_rate(manifest, workers, batches)
    finally:
        torch.set_num_threads(before)


def _loader_rate(manifest: Path, workers: int, batches: int) -> float:
    import torch

    from fp3.data.dataset import FP3Dataset

    ds = FP3Dataset(manifest)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=8,
        shuffle=True,
        num_workers=workers,
        persistent_workers=workers > 0,
        generator=torch.Generator().manual_seed(0),
    )
    it = iter(loader)
    next(it)  # start-up (worker spawn) is not counted
    n = 0
    t = time.perf_counter()
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        n += b["actions"].shape[0]
    return n / (time.perf_counter() - t)


def record_twin_episode(root: Path, steps: int) -> Path:
    from fp3.data.raw import CameraSpec, EpisodeMetadata, RawEpisodeWriter
    from robot import Action
    from robot.sim import Twin, TwinConfig

    twin = Twin(TwinConfig(width=320, height=180))
    cams = [CameraSpec(c.serial, c.role.value) for c in twin.cameras]
    with twin.env() as env:
        w = RawEpisodeWriter(root, metadata=EpisodeMetadata(current_task="bench"), cameras=cams)
        obs = env.observe()
        T0 = obs.robot.T_base_flange.copy()
        for k in range(steps):
            T = T0.copy()
            T[:3, 3] += [0.003 * k, 0.0, -0.002 * k]
            a = Action(T_base_flange=T, gripper_position=0.0)
            w.add_step(observation=obs, action=a)
            env.step(a)
            obs = env.observe()
        path = w.close(success=True)
    twin.close()
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40, help="steps of the twin episode to convert")
    ap.add_argument("--batches", type=int, default=40, help="DataLoader batches (of 8) to time")
    args = ap.parse_args()
    from fp3.data.convert import ConvertSettings, run_convert

    tmp = Path(tempfile.mkdtemp(prefix="fp3_bench_data_"))
    try:
        manifest = make_processed(tmp / "processed", n_episodes=4, T=60)
        r0 = loader_rate(manifest, 0, args.batches)
        r0t = loader_rate(manifest, 0, args.batches, torch_threads=1)
        r2 = loader_rate(manifest, 2, args.batches)
        ep = record_twin_episode(tmp / "raw", args.steps)
        s1 = run_convert(tmp / "raw", tmp / "out1", settings=ConvertSettings(), workers=1, progress=False)
        shutil.copytree(ep, ep.parent / (ep.name + "_copy"))
        s2 = run_convert(tmp / "raw", tmp / "out2", settings=ConvertSettings(), workers=2, progress=False)
        rows = [
            ("DataLoader, 0 workers, batch 8", f"{r0:.1f} samples/s", "1.00x"),
            ("DataLoader, 0 workers, torch.set_num_threads(1)", f"{r0t:.1f} samples/s", f"{r0t / r0:.2f}x"),
            ("DataLoader, 2 workers, batch 8", f"{r2:.1f} samples/s", f"{r2 / r0:.2f}x"),
            (
                f"convert, 1 worker, 1 episode x {s1.frames} frames",
                f"{s1.frames / s1.seconds:.1f} frames/s",
                "1.00x",
            ),
            (
                f"convert, 2 workers, 2 episodes x {s2.frames // 2} frames",
                f"{s2.frames / s2.seconds:.1f} frames/s",
                f"{(s2.frames / s2.seconds) / (s1.frames / s1.seconds):.2f}x",
            ),
        ]
        print("data path (each rate is over one timed run; 2 views x 4000 points per sample or frame)")
        print_table(rows, ("what", "rate", "vs first of its kind"))
        print(
            "note: with 0 workers the batch collation (torch.stack) runs on torch's intra-op threads in this process;"
            " on a busy 2-core machine one thread is much faster"
        )
        print(
            f"headline: DataLoader {r0:.0f} samples/s (0 workers), {r2:.0f} samples/s (2 workers); "
            f"convert {s1.frames / s1.seconds:.1f} frames/s per worker"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
