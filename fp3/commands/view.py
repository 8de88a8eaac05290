"""fp3 view: browse recorded episodes in the viewer (a timeline, play/pause at 15 Hz, an episode list).

PATH is an episode folder (ours or DROID's), a folder of episodes (searched recursively; success and failure,
raw and converted), a converted file (``trajectory_pcd.h5``) or manifest, or an ``fp3 eval`` output folder
(its trials' rollouts, recorded with ``--record-rollouts``, with each trial's success flag). The page shows
both views' clouds as the policy sees them (cropped and farthest-point sampled), the robot at the recorded
joint positions, the recorded action and, for rollouts, the chunk being executed. See docs/viewer.md.

The clouds of a raw episode are made with the perception settings of, in this order: ``--checkpoint``; for
an eval folder, the checkpoint it evaluated (its ``policy.json``); else ``fp3 convert``'s defaults.
``--n-points``, ``--crop-min`` and ``--crop-max`` override them. A converted file shows the clouds it stores.

Examples::

    fp3 view data/raw                                    # the demos of a collection, one after another
    fp3 view outputs/eval/clean_table-checkpoint         # why did a trial fail?
    fp3 view data/processed/manifest.json                # what training will read
    fp3 view data/raw --save-clouds clouds/              # every step's clouds as PLY files, no server
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Literal

import tyro


@dataclasses.dataclass(frozen=True)
class Config:
    path: tyro.conf.Positional[str]
    """an episode folder, a folder of episodes, a converted file or manifest, or an fp3 eval output folder"""
    host: str = "127.0.0.1"
    """interface to bind (127.0.0.1: this machine only)"""
    port: int = 8080
    """viewer port (the next free one if taken)"""
    checkpoint: str = ""
    """make raw episodes' clouds with this checkpoint's perception settings (crop box, points per view)"""
    n_points: int | None = None
    """points per view for raw episodes (overrides the checkpoint's or the default 4000)"""
    crop_min: tuple[float, float, float] | None = None
    """crop box lower corner, m in the base frame (overrides)"""
    crop_max: tuple[float, float, float] | None = None
    """crop box upper corner, m in the base frame (overrides)"""
    frames: str = "auto"
    """frame source of raw episodes: auto, rgbd, svo, mp4-depth, stereo-mp4 (as fp3 convert)"""
    third_person: str = "ext1"
    """the third-person view of a DROID episode: ext1, ext2 or a serial (as fp3 convert)"""
    point_size_mm: float = 3.0
    """cloud point size (mm)"""
    max_seconds: float | None = None
    """serve this long, then exit (scripts and tests); default: until Ctrl-C"""
    save_clouds: str = ""
    """instead of serving: write the clouds shown (per step and view, base frame, m, rgb) of every listed
    episode under this folder as SAVE_CLOUDS/<episode>/stepTTTTTT_<view>.<format>, then exit"""
    save_clouds_format: Literal["ply", "pcd"] = "ply"
    """file format of --save-clouds (any point-cloud tool opens both)"""
    save_clouds_every: int = 1
    """with --save-clouds: every this many steps (1: each one)"""
    no_progress: bool = False
    """with --save-clouds: no status line"""


def perception_for(config: Config):
    """(PerceptionConfig, where it came from) for the raw episodes of ``config.path``."""
    import json
    from pathlib import Path

    from fp3.commands.eval import POLICY_FILE
    from fp3.perception.cloud import PerceptionConfig

    origin = "fp3 convert's defaults"
    cfg = PerceptionConfig()
    record = Path(config.path) / POLICY_FILE
    if config.checkpoint:
        if not Path(config.checkpoint).exists():
            raise FileNotFoundError(f"--checkpoint {config.checkpoint}: no such file or folder")
        from fp3.runner.policies import checkpoint_perception  # the runner (torch) only when asked for

        cfg, origin = checkpoint_perception(config.checkpoint), f"checkpoint {config.checkpoint}"
    elif record.is_file():
        recorded = json.loads(record.read_text())
        if recorded.get("perception"):
            kw = {k: tuple(v) if isinstance(v, list) else v for k, v in recorded["perception"].items()}
            cfg = PerceptionConfig(**kw)
            origin = f"the evaluated checkpoint {recorded.get('checkpoint', '')}"
    changes = {
        k: v
        for k, v in (
            ("n_points", config.n_points),
            ("crop_min", config.crop_min),
            ("crop_max", config.crop_max),
        )
        if v is not None
    }
    if changes:
        cfg = dataclasses.replace(cfg, **changes)
        origin += ", " + ", ".join(f"--{k.replace('_', '-')} given" for k in changes)
    return cfg, origin


def browse_episodes(config: Config):
    """(perception settings, where they came from, the episodes found) for ``config.path``."""
    from fp3.data.replay import browse

    perception, origin = perception_for(config)
    found = browse(
        config.path,
        perception=perception,
        perception_origin=origin,
        frames=config.frames,
        third_person=config.third_person,
    )
    return perception, origin, found


def build_viewer(config: Config):
    """The replay viewer of ``config.path``'s episodes (not started)."""
    from viewer.replay import ReplayViewer
    from viewer.server import ViewerConfig

    perception, origin, found = browse_episodes(config)
    viewer = ReplayViewer(
        found.entries, ViewerConfig(host=config.host, port=config.port, point_size_mm=config.point_size_mm)
    )
    ok = sum(e.success is True for e in found.entries)
    bad = sum(e.success is False for e in found.entries)
    print(
        f"[view] {found.root}: {len(found.entries)} episode(s) ({found.kind}; {ok} success, {bad} failure); "
        f"raw clouds: {perception.n_points} points per view, crop {tuple(perception.crop_min)} .. "
        f"{tuple(perception.crop_max)} m ({origin})",
        flush=True,
    )
    return viewer


def save_clouds(config: Config) -> int:
    """Write the clouds of every step (each ``save_clouds_every``-th) of every listed episode; returns how
    many files were written. The clouds are exactly what the viewer shows for those steps."""
    import re
    from pathlib import Path

    from robot.cloud_io import require_open3d, write_cloud
    from robot.progress import Progress

    require_open3d()  # before any work: a missing open3d is one line, not an error after the first episode
    perception, origin, found = browse_episodes(config)
    out = Path(config.save_clouds)
    written = 0
    progress = Progress(
        label="view", total=len(found.entries), unit="episodes", enabled=not config.no_progress
    )
    for entry in found.entries:
        folder = out / re.sub(r"[^A-Za-z0-9._-]+", "_", entry.name).strip("_")
        folder.mkdir(parents=True, exist_ok=True)
        episode = entry.open()
        try:
            for t in range(0, episode.length, config.save_clouds_every):
                for view, cloud in episode.step(t).clouds.items():
                    if len(cloud):
                        write_cloud(folder / f"step{t:06d}_{view}.{config.save_clouds_format}", cloud)
                        written += 1
        finally:
            close = getattr(episode, "close", None)
            if close is not None:
                close()
        progress.update(1, note=f"{written} files")
    progress.close(f"{len(found.entries)} episode(s), {written} cloud files under {out}")
    return written


def main(config: Config) -> int:
    import signal
    import threading
    import time
    from pathlib import Path

    from fp3.data.frames import FRAME_CHOICES

    if not Path(config.path).exists():
        print(f"fp3 view: {config.path}: no such file or folder", file=sys.stderr)
        return 2
    if config.frames not in FRAME_CHOICES:
        print(
            f"fp3 view: --frames must be one of {', '.join(FRAME_CHOICES)}, got {config.frames!r}",
            file=sys.stderr,
        )
        return 2
    if config.max_seconds is not None and not config.max_seconds > 0:
        print(f"fp3 view: --max-seconds must be > 0, got {config.max_seconds}", file=sys.stderr)
        return 2
    if config.save_clouds:
        from robot.paths import check_output_dir

        if config.save_clouds_every < 1:
            print(
                f"fp3 view: --save-clouds-every must be >= 1, got {config.save_clouds_every}", file=sys.stderr
            )
            return 2
        check_output_dir(config.save_clouds, option="--save-clouds")
        save_clouds(config)
        return 0
    viewer = build_viewer(config)
    stop = threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    viewer.start()
    try:
        print("[view] open the URL above; Ctrl-C stops", flush=True)
        deadline = None if config.max_seconds is None else time.monotonic() + config.max_seconds
        while not stop.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.2)
    finally:
        viewer.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0
