"""fp3 convert: raw episodes (ours or DROID's) to FP3 point-cloud training files and a manifest.

Each episode's wrist and third-person depth become N-point clouds in the base frame (cropped to the workspace
box, farthest point sampled), idle steps are dropped as the released FP3 converter does, and the result is
written as ``<output>/<episode path>/trajectory_pcd.h5`` plus ``<output>/manifest.json``. Re-running skips
episodes already converted with the same settings; a corrupt input is reported and skipped. On a cluster,
``--shard i/N`` splits the episodes; join the shard manifests afterwards with ``--merge-manifests``.
"""

from __future__ import annotations

import dataclasses
import sys


@dataclasses.dataclass(frozen=True)
class Config:
    input: str = ""
    """folder of raw episodes (searched recursively for trajectory.h5; .incomplete is ignored), or one episode"""
    output: str = ""
    """folder for the processed files and the manifest"""
    workers: int = 0
    """processes (0: one per CPU core; 1: no pool)"""
    shard: str = ""
    """i/N: convert every N-th episode starting at i (cluster array jobs); empty: all"""
    n_points: int = 4000
    """points per view (FP3: 4000; the released converter wrote 8000)"""
    crop_min: tuple[float, float, float] = (-1.0, -1.0, -1.0)
    """workspace box lower corner, m in the base frame (released: -1 m on every axis)"""
    crop_max: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """workspace box upper corner, m in the base frame"""
    voxel_size: float = 0.0
    """if > 0, one point per voxel of this edge (m) before FPS (for high-resolution depth)"""
    seed: int = 0
    """seeds FPS start points and the validation split"""
    include_failure: bool = False
    """also convert episodes under failure/ (the released converter takes success only)"""
    keep_idle: bool = False
    """keep DROID's idle steps (movement_enabled false) instead of dropping them"""
    svo_width: int = 320
    """width of depth and images read from DROID's SVO recordings (released: 320)"""
    svo_height: int = 180
    """height of depth and images read from SVO recordings (released: 180)"""
    intrinsics_resolution: tuple[int, int] | None = None
    """W H: the image size trajectory.h5's camera_intrinsics are for (default: the file's
    fp3_intrinsics_resolution attribute, else DROID's 1280 720); e.g. 320 180 for a file whose K is already
    for its stored 320x180 frames"""
    third_person_serial: str = ""
    """which exterior camera (by serial) is the third-person view; overrides --third-person"""
    third_person: str = "ext1"
    """the third-person view: ext1 or ext2 (DROID's metadata names; without metadata, exterior serials sorted) or a serial"""
    frames: str = "auto"
    """frame source: auto (best present: rgbd, svo with pyzed, mp4-depth, stereo-mp4), rgbd, svo, mp4-depth, stereo-mp4"""
    extrinsics_override: str = ""
    """JSON {episode uuid or folder: {serial: pose}} of corrected extrinsics, replacing the files' camera_extrinsics"""
    stereo_baseline: tuple[str, ...] = ()
    """SERIAL=METRES: the rectified baseline of a stereo-mp4 camera that is not DROID's ZED 2 (0.12) / ZED mini (0.063)"""
    text_encoder: str = ""
    """package.module:function (or :factory()) giving str -> embedding; empty: store the raw instruction only"""
    n_val: int = 5
    """episodes marked train=false in the manifest (released: 5); none when there are fewer than 2 x n-val"""
    merge_manifests: bool = False
    """only join the manifest.shard-*.json files in --output into manifest.json, convert nothing"""
    progress: bool = True
    """a status line on stderr (episodes done, ETA) when it is a terminal, and a summary line at the end"""


def main(config: Config) -> int:
    from pathlib import Path

    from fp3.data.convert import ConvertSettings, load_text_encoder, merge_manifests, parse_shard, run_convert
    from fp3.data.frames import FRAME_CHOICES
    from fp3.perception.cloud import PerceptionConfig
    from robot.paths import check_output_dir

    if not config.output:
        print("fp3 convert: --output is required", file=sys.stderr)
        return 2
    # before the first episode: an output that cannot be written, and counts that mean nothing
    check_output_dir(config.output, option="--output")
    for name in ("workers", "n_val"):
        if getattr(config, name) < 0:
            flag = "--" + name.replace("_", "-")
            print(f"fp3 convert: {flag} must be >= 0, got {getattr(config, name)}", file=sys.stderr)
            return 2
    if problem := _check_sizes(config):
        print(f"fp3 convert: {problem}", file=sys.stderr)
        return 2
    if config.merge_manifests:
        try:
            print(f"manifest: {merge_manifests(config.output)}")
        except FileNotFoundError as e:
            print(f"fp3 convert: {e}", file=sys.stderr)
            return 1
        return 0
    if not config.input:
        print("fp3 convert: --input is required", file=sys.stderr)
        return 2
    if not Path(config.input).exists():
        print(f"fp3 convert: --input {config.input}: no such folder", file=sys.stderr)
        return 2
    if Path(config.input).is_file():
        print(
            f"fp3 convert: --input {config.input} is a file; give the folder of raw episodes (or one "
            "episode's folder, which holds trajectory.h5)",
            file=sys.stderr,
        )
        return 2
    try:
        shard = parse_shard(config.shard)
        perception = PerceptionConfig(
            n_points=config.n_points,
            crop_min=tuple(config.crop_min),
            crop_max=tuple(config.crop_max),
            voxel_size=config.voxel_size,
            seed=config.seed,
        )
    except ValueError as e:
        print(f"fp3 convert: {_as_options(str(e))}", file=sys.stderr)
        return 2
    encoder = None
    if config.text_encoder:
        encoder = load_text_encoder(config.text_encoder)
    else:
        print(
            "fp3 convert: no --text-encoder given: storing the raw instruction only (no language embedding)",
            file=sys.stderr,
        )
    if config.frames not in FRAME_CHOICES:
        print(
            f"fp3 convert: --frames must be one of {', '.join(FRAME_CHOICES)}, got {config.frames!r}",
            file=sys.stderr,
        )
        return 2
    if config.extrinsics_override:
        from fp3.data.errors import EpisodeFormatError
        from fp3.data.raw import load_extrinsics_override

        try:
            load_extrinsics_override(config.extrinsics_override)
        except EpisodeFormatError as e:
            print(f"fp3 convert: {e}", file=sys.stderr)
            return 2
    baselines = []
    for item in config.stereo_baseline:
        serial, _, value = item.partition("=")
        try:
            b = float(value)
        except ValueError:
            b = float("nan")
        if not serial or not b > 0 or b == float("inf"):
            print(
                f"fp3 convert: --stereo-baseline takes SERIAL=METRES (e.g. 24259877=0.12), got {item!r}",
                file=sys.stderr,
            )
            return 2
        baselines.append((serial, b))
    settings = ConvertSettings(
        perception=perception,
        stereo_baselines=tuple(baselines),
        drop_idle=not config.keep_idle,
        svo_resolution=(config.svo_width, config.svo_height),
        intrinsics_resolution=None
        if config.intrinsics_resolution is None
        else (int(config.intrinsics_resolution[0]), int(config.intrinsics_resolution[1])),
        third_person_serial=config.third_person_serial or None,
        third_person=config.third_person,
        frames=config.frames,
        extrinsics_override=config.extrinsics_override,
        text_encoder=config.text_encoder,
    )
    try:
        summary = run_convert(
            config.input,
            config.output,
            settings=settings,
            workers=config.workers,
            shard=shard,
            include_failure=config.include_failure,
            text_encoder=encoder,
            n_val=config.n_val,
            progress=config.progress,
        )
    except FileNotFoundError as e:
        print(f"fp3 convert: {e}", file=sys.stderr)
        return 2
    for line in summary.lines():
        print(line)
    if summary.planned == 0 and shard[1] == 1:
        print(
            f"fp3 convert: no raw episodes (trajectory.h5) under {config.input}"
            + ("" if config.include_failure else " (episodes under failure/ need --include-failure)"),
            file=sys.stderr,
        )
        return 2
    if summary.failed:
        print(
            f"fp3 convert: {len(summary.failed)} of {summary.planned} episode(s) failed and were left out "
            "(listed above as FAILED, with why)",
            file=sys.stderr,
        )
        return 1
    return 0


def _check_sizes(config: Config) -> str:
    """What is wrong with the image sizes given ("" when nothing)."""
    if not (16 <= config.svo_width <= 4096 and 16 <= config.svo_height <= 4096):
        return f"--svo-width and --svo-height must be within 16..4096 pixels, got {config.svo_width} x {config.svo_height}"
    size = config.intrinsics_resolution
    if size is not None and not (16 <= size[0] <= 8192 and 16 <= size[1] <= 8192):
        return f"--intrinsics-resolution takes W H in pixels (e.g. 1280 720), got {size[0]} {size[1]}"
    return ""


#: PerceptionConfig's field names -> the options a user typed
_OPTIONS = {
    "perception.n_points": "--n-points",
    "perception.crop_min": "--crop-min",
    "perception.crop_max": "--crop-max",
    "perception.voxel_size": "--voxel-size",
    "crop_max": "--crop-max",
    "crop_min": "--crop-min",
    "n_points": "--n-points",
    "voxel_size": "--voxel-size",
}


def _as_options(message: str) -> str:
    """A PerceptionConfig message with its field names as the options of this command."""
    import re

    return re.sub(
        r"\b(perception\.)?(n_points|crop_min|crop_max|voxel_size)\b",
        lambda m: _OPTIONS[m.group(0)],
        message,
    )
