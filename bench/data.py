"""Benchmark of the data path: DataLoader samples per second (0 and 2 workers) and convert frames per second.

(c) A manifest of synthetic processed episodes (2 views x 4000 points, float16, gzip, as ``fp3 convert`` writes
    them) read through ``FP3Dataset`` + ``torch.utils.data.DataLoader`` (batch 8), with 0 and 2 workers.
(d) A twin episode recorded with the raw writer (320x180 RGB-D, two cameras), converted with ``run_convert``
    (1 worker, and 2 workers over two copies of it); frames per second of output.
(e) Per frame source, a 1280x720 two-camera twin episode (textured table, a right eye per camera at the ZED
    baselines, as bench/stereo.py) in the layout DROID users hold: ``rgbd`` (ours), ``mp4-depth``
    (``MP4/<serial>.mp4`` + ``Depth/<serial>/<i>.png``) and ``stereo-mp4`` (``MP4/<serial>-stereo.mp4``,
    depth by SGBM), each converted alone with one worker: frames (two views each) per second per core. ``svo``
    needs the ZED SDK and is not measured here.

Run: python bench/data.py [--steps 40] [--hd-steps 4] [--skip-loader]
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
    from robot import Action
    from robot.episode import CameraSpec, EpisodeMetadata, RawEpisodeWriter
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


def record_hd_sources(root: Path, steps: int, width: int = 1280, height: int = 720) -> dict[str, Path]:
    """One 1280x720 twin episode written three ways (rgbd, mp4-depth, stereo-mp4); {source: input root}."""
    import json

    from stereo import BASELINES, edit_spec  # bench/stereo.py: the textured twin with right eyes

    from fp3.data.frames import write_depth_png, write_video
    from robot import Action
    from robot.episode import CameraSpec, EpisodeMetadata, RawEpisodeWriter
    from robot.sim import Twin, TwinConfig

    twin = Twin(
        TwinConfig(width=width, height=height), edit_spec=lambda s: edit_spec(s, width=width, height=height)
    )
    cams = [CameraSpec(c.serial, c.role.value, baseline=BASELINES[c.role.value]) for c in twin.cameras]
    lefts: dict[str, list] = {c.serial: [] for c in twin.cameras}
    rights: dict[str, list] = {c.serial: [] for c in twin.cameras}
    depths: dict[str, list] = {c.serial: [] for c in twin.cameras}
    stamps: dict[str, list] = {c.serial: [] for c in twin.cameras}
    base = root / "rgbd"
    with twin.env() as env:
        w = RawEpisodeWriter(base, metadata=EpisodeMetadata(current_task="bench", scene_id="1"), cameras=cams)
        obs = env.observe()
        T0 = obs.robot.T_base_flange.copy()
        for k in range(steps):
            for c in twin.cameras:
                fr = obs.frames[c.role]
                lefts[c.serial].append(fr.rgb)
                depths[c.serial].append(fr.depth)
                rights[c.serial].append(twin.world.render(f"{c.camera}_right", width, height)[0])
                stamps[c.serial].append(int(fr.timestamp_ns // 1_000_000))
            T = T0.copy()
            T[:3, 3] += [0.003 * k, 0.0, -0.002 * k]
            a = Action(T_base_flange=T, gripper_position=0.0)
            w.add_step(observation=obs, action=a)
            env.step(a)
            obs = env.observe()
        ep = w.close(success=True)
    twin.close()
    out = {"rgbd": base}
    rel = ep.relative_to(base)
    for name in ("mp4-depth", "stereo-mp4"):
        dest = root / name / rel
        dest.mkdir(parents=True)
        shutil.copy2(ep / "trajectory.h5", dest / "trajectory.h5")
        mp4 = dest / "recordings" / "MP4"
        for serial in lefts:
            if name == "mp4-depth":
                write_video(mp4 / f"{serial}.mp4", lefts[serial])
                for i, d in enumerate(depths[serial]):
                    write_depth_png(dest / "recordings" / "Depth" / serial / f"{i}.png", d)
                (mp4 / f"{serial}_timestamps.json").write_text(json.dumps(stamps[serial]))
            else:
                write_video(
                    mp4 / f"{serial}-stereo.mp4",
                    [np.concatenate([a, b], axis=1) for a, b in zip(lefts[serial], rights[serial])],
                )
                (mp4 / f"{serial}-stereo_timestamps.json").write_text(json.dumps(stamps[serial]))
        out[name] = root / name
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40, help="steps of the twin episode to convert")
    ap.add_argument("--batches", type=int, default=40, help="DataLoader batches (of 8) to time")
    ap.add_argument("--hd-steps", type=int, default=4, help="steps of the 1280x720 episode per frame source")
    ap.add_argument("--skip-loader", action="store_true", help="only the per-source conversion (e)")
    args = ap.parse_args()
    from fp3.data.convert import ConvertSettings, run_convert

    tmp = Path(tempfile.mkdtemp(prefix="fp3_bench_data_"))
    try:
        rows = []
        headline = ""
        if not args.skip_loader:
            manifest = make_processed(tmp / "processed", n_episodes=4, T=60)
            r0 = loader_rate(manifest, 0, args.batches)
            r0t = loader_rate(manifest, 0, args.batches, torch_threads=1)
            r2 = loader_rate(manifest, 2, args.batches)
            ep = record_twin_episode(tmp / "raw", args.steps)
            s1 = run_convert(tmp / "raw", tmp / "out1", settings=ConvertSettings(), workers=1, progress=False)
            shutil.copytree(ep, ep.parent / (ep.name + "_copy"))
            s2 = run_convert(tmp / "raw", tmp / "out2", settings=ConvertSettings(), workers=2, progress=False)
            rows += [
                ("DataLoader, 0 workers, batch 8", f"{r0:.1f} samples/s", "1.00x"),
                (
                    "DataLoader, 0 workers, torch.set_num_threads(1)",
                    f"{r0t:.1f} samples/s",
                    f"{r0t / r0:.2f}x",
                ),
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
            headline = (
                f"DataLoader {r0:.0f} samples/s (0 workers), {r2:.0f} samples/s (2 workers); "
                f"convert {s1.frames / s1.seconds:.1f} frames/s per worker"
            )
        roots = record_hd_sources(tmp / "hd", args.hd_steps)
        rates = {}
        for name, root in roots.items():
            s = run_convert(
                root, tmp / f"hd_out_{name}", settings=ConvertSettings(frames=name), workers=1, progress=False
            )
            if s.failed or s.sources != {name: 2}:
                raise RuntimeError(f"{name}: {s.lines()}")
            rates[name] = s.frames / s.seconds
            rows.append(
                (
                    f"convert 1280x720, {name}, 1 worker, {s.frames} frames",
                    f"{rates[name]:.2f} frames/s",
                    f"{rates[name] / rates['rgbd']:.2f}x",
                )
            )
        print("data path (each rate is over one timed run; 2 views x 4000 points per sample or frame)")
        print_table(rows, ("what", "rate", "vs first of its kind"))
        print(
            "note: with 0 workers the batch collation (torch.stack) runs on torch's intra-op threads in this process;"
            " on a busy 2-core machine one thread is much faster"
        )
        hd = ", ".join(f"{k} {v:.2f}" for k, v in rates.items())
        print(
            f"headline: {headline + '; ' if headline else ''}1280x720 two-camera convert per core (frames/s): {hd}"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
