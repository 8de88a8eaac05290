"""Raw episodes (ours or DROID's) to processed FP3 files: the engine behind ``fp3 convert``.

Per episode: read the wrist and third-person frames step by step, turn each into an N-point base-frame cloud
(:mod:`fp3.perception`), drop DROID's idle steps (``movement_enabled`` false) as the released converter does,
and write ``trajectory_pcd.h5`` atomically (temporary file, then rename) under the output folder at the episode's
relative path. Episodes run in a process pool. An episode whose output exists with the same settings is skipped
(resume); a corrupt or truncated input is reported with its path and reason and never stops the run or leaves
a partial output. ``shard=(i, n)`` takes every n-th episode (by sorted path) starting at i, so a cluster array
job splits DROID; each shard writes ``manifest.shard-<i>-of-<n>.json`` and :func:`merge_manifests` joins them.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fp3.data.errors import OptionError
from fp3.data.frames import FRAME_CHOICES, FrameMismatchError, StereoConfig
from fp3.data.normalize import STATS_FILE, NormStats
from fp3.data.processed import (
    ATTR_SETTINGS,
    MANIFEST_FILE,
    PROCESSED_FILE,
    ManifestEntry,
    ProcessedEpisode,
    ProcessedFile,
    TextEncoderCache,
    read_manifest,
    split_validation,
    write_manifest,
    write_processed,
)
from fp3.data.raw import RawEpisode, load_extrinsics_override
from fp3.data.sanity import check_values
from fp3.perception.cloud import PerceptionConfig, cloud_from_depth
from robot.episode import TRAJECTORY_FILE, find_episodes

log = logging.getLogger(__name__)


#: a frame whose median valid depth is nearer than this (m; ZED mini: 0.1 m, ZED 2: 0.3 m) is no ZED's
NEAR_CAMERA_M = 0.1


def _median_depth(depth: np.ndarray) -> float:
    """The median of a frame's valid depth (m; inf when it has none)."""
    d = np.asarray(depth)
    d = d[np.isfinite(d) & (d > 0)]
    return float(np.median(d)) if d.size else float("inf")


@dataclasses.dataclass(frozen=True)
class ConvertSettings:
    """What determines a processed file (an output with other settings is converted again).

    Attributes:
        perception: crop box, N, FPS settings, seed.
        drop_idle: drop steps with ``movement_enabled`` false (released default).
        frames: the frame source (``auto``, ``rgbd``, ``svo``, ``mp4-depth``, ``stereo-mp4``; fp3.data.frames).
        svo_resolution: (width, height) for DROID's SVO depth (released: 320 x 180).
        third_person: the exterior camera for the third-person view: ``ext1``, ``ext2`` (DROID's metadata
            names) or a serial.
        third_person_serial: older spelling of ``third_person`` for a serial (wins when set).
        extrinsics_override: a JSON file of corrected extrinsics (fp3.data.raw.load_extrinsics_override);
            its content's digest is part of the settings, so an edited file converts again.
        intrinsics_resolution: (width, height) DROID's intrinsics are for (None: the file's record, else 1280x720).
        stereo: semi-global matching settings for ``stereo-mp4``.
        png_depth_units: units of ``mp4-depth`` PNGs (DROID's: mm).
        stereo_baselines: ``(serial, metres)`` pairs: the rectified baseline of a ``stereo-mp4`` camera that is
            not one of DROID's (fp3.data.raw.RawEpisode.stereo_baseline).
        out_of_box_fraction: flag an episode when more than this fraction of a view's frames has fewer than N
            points in the crop box (wrong extrinsics, units or intrinsics put the cloud elsewhere), or has
            most of its depth nearer than any ZED measures (:data:`NEAR_CAMERA_M`: the cloud at the camera).
        text_encoder: a name for the encoder used (recorded; ``""`` when none).
    """

    perception: PerceptionConfig = dataclasses.field(default_factory=PerceptionConfig)
    drop_idle: bool = True
    frames: str = "auto"
    svo_resolution: tuple[int, int] = (320, 180)
    third_person: str = "ext1"
    third_person_serial: str | None = None
    extrinsics_override: str = ""
    intrinsics_resolution: tuple[int, int] | None = None
    stereo: StereoConfig = dataclasses.field(default_factory=StereoConfig)
    png_depth_units: str = "mm"
    stereo_baselines: tuple[tuple[str, float], ...] = ()
    out_of_box_fraction: float = 0.5
    text_encoder: str = ""

    def __post_init__(self) -> None:
        if self.frames not in FRAME_CHOICES:
            raise ValueError(f"--frames must be one of {', '.join(FRAME_CHOICES)}, got {self.frames!r}")

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        if d["perception"].get("outlier_removal") is None:
            # off (the default): recorded as files converted before the option existed were, so that the
            # dataset's same-settings check does not tell the two apart
            d["perception"].pop("outlier_removal", None)
        if not self.stereo_baselines:
            d.pop("stereo_baselines")  # none given: as files converted before the option existed
        if self.extrinsics_override:
            import hashlib

            try:
                d["extrinsics_override_sha1"] = hashlib.sha1(
                    Path(self.extrinsics_override).read_bytes()
                ).hexdigest()
            except OSError as e:
                raise FileNotFoundError(f"--extrinsics-override {self.extrinsics_override}: {e}") from e
        return json.dumps(d, sort_keys=True)


@dataclasses.dataclass
class ConvertSummary:
    """What a run did. ``failed`` and ``flagged`` hold (input path, reason)."""

    planned: int = 0
    converted: int = 0
    skipped: int = 0
    frames: int = 0
    idle_dropped: int = 0
    unmatched_dropped: int = 0
    padded_frames: int = 0
    sources: dict[str, int] = dataclasses.field(default_factory=dict)
    failed: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    flagged: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    manifest: str = ""
    stats: str = ""
    seconds: float = 0.0

    def lines(self) -> list[str]:
        fps = self.frames / self.seconds if self.seconds > 0 else 0.0
        out = [
            f"episodes planned {self.planned}: converted {self.converted}, skipped (already converted) {self.skipped}, failed {len(self.failed)}",
            (
                f"frames written {self.frames} ({fps:.1f} frames/s), idle frames dropped {self.idle_dropped}, "
                f"steps without a matching camera frame dropped {self.unmatched_dropped}, "
                f"views with fewer than N points (padded) {self.padded_frames}"
            ),
        ]
        if self.sources:
            out.append(
                "frame sources (camera views): "
                + ", ".join(f"{k} {v}" for k, v in sorted(self.sources.items()))
            )
        out += [f"FAILED {p}: {r}" for p, r in self.failed]
        out += [f"FLAGGED {p}: {r}" for p, r in self.flagged]
        if self.manifest:
            out.append(f"manifest: {self.manifest}")
        if self.stats:
            out.append(f"action normalisation statistics (training episodes): {self.stats}")
        return out


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/N"`` (0 <= i < N) to (i, N); ``""`` is the whole run (0, 1)."""
    if not text:
        return 0, 1
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError as e:
        raise ValueError(f"--shard must look like i/N (e.g. 3/64), got {text!r}") from e
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {text!r}: need 0 <= i < N")
    return i, n


def output_path_for(episode: Path, input_root: Path, output_root: Path) -> Path:
    """Where an episode's processed file goes: its path relative to the input root, under the output root."""
    try:
        rel = episode.relative_to(input_root)
    except ValueError:
        rel = Path(episode.name)
    if str(rel) == ".":
        rel = Path(episode.name)
    return output_root / rel / PROCESSED_FILE


def _already_done(out: Path, settings_json: str) -> bool:
    if not out.is_file():
        return False
    try:
        with ProcessedFile(out) as f:
            return f.settings is not None and json.dumps(f.settings, sort_keys=True) == settings_json
    except Exception:  # noqa: BLE001 - an unreadable old output is simply redone
        return False


def _override_for(
    episode: Path, ep: RawEpisode, table: dict[str, dict[str, np.ndarray]]
) -> dict[str, np.ndarray]:
    for key in ep.episode_keys:
        if key in table:
            return table[key]
    text = str(episode.resolve())
    for key, value in table.items():
        if "/" in key and text.endswith("/" + key.strip("/")):
            return value
    return {}


def convert_episode(
    episode: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    settings: ConvertSettings = ConvertSettings(),
    language_embedding: npt.ArrayLike | None = None,
) -> dict[str, Any]:
    """Convert one raw episode folder into ``out_path``; returns counts, the frame sources and any flag.

    Steps without a matching frame from every camera (timestamps that match none, a recording shorter than the
    trajectory) are dropped and counted. Raises on unreadable input (:class:`fp3.data.errors.EpisodeFormatError`
    and the like); ``out_path`` is then untouched.
    """
    from fp3.data.sanity import check_raw_episode

    cfg = settings.perception
    table = load_extrinsics_override(settings.extrinsics_override) if settings.extrinsics_override else {}
    third = settings.third_person_serial or settings.third_person
    with RawEpisode(
        episode,
        frames=settings.frames,
        svo_resolution=settings.svo_resolution,
        third_person=third,
        intrinsics_resolution=settings.intrinsics_resolution,
        stereo=settings.stereo,
        png_depth_units=settings.png_depth_units,
        stereo_baselines=dict(settings.stereo_baselines),
    ) as probe:
        override = _override_for(Path(episode), probe, table) if table else {}
    with RawEpisode(
        episode,
        frames=settings.frames,
        svo_resolution=settings.svo_resolution,
        third_person=third,
        extrinsics_override=override,
        intrinsics_resolution=settings.intrinsics_resolution,
        stereo=settings.stereo,
        png_depth_units=settings.png_depth_units,
        stereo_baselines=dict(settings.stereo_baselines),
    ) as ep:
        # values no robot has: refused before a single cloud is made, naming the episode, key and step
        check_raw_episode(
            str(ep.file_path),
            cartesian_position=ep.cartesian_position,
            gripper_position=ep.gripper_position,
            action_cartesian_position=ep.action_cartesian_position,
            action_gripper_position=ep.action_gripper_position,
        )
        roles = [r for r in ("wrist", "third_person") if r in ep.cameras]
        if not roles:
            raise ValueError(f"{ep.file_path}: no wrist or exterior camera recorded")
        keep = np.flatnonzero(ep.movement_enabled) if settings.drop_idle else np.arange(ep.length)
        if keep.size == 0:
            raise ValueError(
                f"{ep.file_path}: every one of its {ep.length} steps is idle (movement_enabled false)"
            )
        poses = {r: ep.T_base_cam(r) for r in roles}
        sources = {r: ep.frame_source(r) for r in roles}
        clouds: dict[str, list[np.ndarray]] = {r: [] for r in roles}
        intr: dict[str, list[np.ndarray]] = {r: [] for r in roles}
        kept: list[int] = []
        padded = 0
        padded_by_role = dict.fromkeys(roles, 0)
        near_by_role = dict.fromkeys(roles, 0)
        nearest: dict[str, float] = dict.fromkeys(roles, float("inf"))
        unmatched = 0
        for t in keep:
            try:
                frames = {r: ep.frame(r, int(t)) for r in roles}
            except FrameMismatchError as e:
                unmatched += 1
                log.debug("%s: step %d dropped: %s", episode, t, e)
                continue
            for r in roles:
                fr = frames[r]
                view = cloud_from_depth(
                    depth=fr.depth,
                    rgb=fr.rgb,
                    K=fr.K,
                    T_base_cam=poses[r][t],
                    config=cfg,
                    seed=cfg.seed + int(t),
                )
                clouds[r].append(view.points)
                # a cloud collapsed at the camera (depth in the wrong units) lies inside the crop box, which
                # the padded count above cannot see: most of the frame nearer than any ZED measures is
                median = _median_depth(fr.depth)
                if median < NEAR_CAMERA_M:
                    near_by_role[r] += 1
                    nearest[r] = min(nearest[r], median)
                intr[r].append(fr.K)
                padded += int(view.padded)
                padded_by_role[r] += int(view.padded)
            kept.append(int(t))
        if not kept:
            raise ValueError(
                f"{ep.file_path}: none of its {keep.size} steps has a matching frame from every camera "
                f"({', '.join(f'{r}: {sources[r]}' for r in roles)})"
            )
        keep_arr = np.asarray(kept)
        flags = [
            f"{r}: {padded_by_role[r]} of {len(kept)} frames have fewer than {cfg.n_points} points in the crop box "
            "(wrong extrinsics, depth units or intrinsics?)"
            for r in roles
            if padded_by_role[r] > settings.out_of_box_fraction * len(kept)
        ]
        flags += [
            f"{r}: {near_by_role[r]} of {len(kept)} frames have most of their depth within {NEAR_CAMERA_M:g} m "
            f"of the camera (median down to {nearest[r] * 1000:.1f} mm), nearer than any ZED measures: the cloud "
            "is at the camera (depth units: metres read as millimetres?)"
            for r in roles
            if near_by_role[r] > settings.out_of_box_fraction * len(kept)
        ]
        from robot.episode import pose_to_droid6

        extr = {r: np.stack([pose_to_droid6(T) for T in poses[r][keep_arr]]) for r in roles}
        instruction = ep.instruction
        alignment = {r: ep.alignment(r)[1] for r in roles}
        processed = ProcessedEpisode(
            clouds={r: np.stack(clouds[r]) for r in roles},
            cartesian_position=ep.cartesian_position[keep_arr],
            gripper_position=ep.gripper_position[keep_arr],
            action_cartesian_position=ep.action_cartesian_position[keep_arr],
            action_gripper_position=ep.action_gripper_position[keep_arr],
            instruction=instruction,
            language_embedding=None
            if language_embedding is None
            else np.asarray(language_embedding, np.float32),
            extrinsics=extr,
            intrinsics={r: np.stack(intr[r]) for r in roles},
            attrs={
                ATTR_SETTINGS: settings.to_json(),
                "fp3_source": str(Path(episode).resolve()),
                "fp3_source_steps": int(ep.length),
                "fp3_kept_steps": json.dumps(kept),
                "fp3_padded_views": int(padded),
                "fp3_frame_sources": json.dumps({r: sources[r] for r in roles}),
                "fp3_frame_alignment": json.dumps(alignment),
                "fp3_unmatched_steps": int(unmatched),
                "fp3_action_space": ep.action_space,
                "fp3_extrinsics": json.dumps({r: "override" if ep.overridden(r) else "file" for r in roles}),
                "fp3_flags": json.dumps(flags),
                "fp3_language_embedding": "given"
                if language_embedding is not None
                else "none: raw instruction only",
                "success": bool(ep.success) if ep.success is not None else False,
            },
        )
        write_processed(out_path, processed)
        return {
            "frames": len(kept),
            "idle_dropped": int(ep.length - keep.size),
            "unmatched_dropped": unmatched,
            "padded": padded,
            "sources": {r: sources[r] for r in roles},
            "flags": flags,
            "instruction": instruction,
        }


def _worker(task: tuple[str, str, str, Any]) -> tuple[str, str, dict[str, Any] | None, str]:
    episode, out, settings_json, emb = task
    settings = _settings_from_json(settings_json)
    try:
        result = convert_episode(episode, out, settings=settings, language_embedding=emb)
        return episode, out, result, ""
    except Exception as e:  # noqa: BLE001 - reported per episode, the run goes on
        return episode, out, None, f"{type(e).__name__}: {e}"


#: episodes a worker process converts before it is replaced (the ZED SDK leaks and crashes after about 2000
#: SVO conversions; DROID's post-processing uses 250)
TASKS_PER_WORKER = 250


def _run_pool(tasks: list, nproc: int, record: Callable[[tuple], None]) -> None:
    """Run ``tasks`` in worker processes; a worker that dies (a segfault in an SDK, the OOM killer) fails only
    the episode that killed it, not the run.

    A dead worker breaks the whole pool, and every unfinished task then reports ``BrokenProcessPool`` without
    saying which one was at fault. Those tasks are run again in a fresh pool; a task caught in two broken pools
    is a suspect and runs alone in a one-worker pool, where a crash names it.
    """
    import multiprocessing
    from concurrent.futures.process import BrokenProcessPool

    # forkserver: workers neither inherit a text encoder's CUDA context nor open files, and may be recycled
    ctx = multiprocessing.get_context("forkserver")
    broken: dict[str, int] = {}
    pending, suspects = list(tasks), []
    while pending or suspects:
        alone = not pending
        batch = suspects[:1] if alone else pending
        if alone:
            suspects = suspects[1:]
        else:
            pending = []
        with ProcessPoolExecutor(
            max_workers=1 if alone else min(nproc, len(batch)),
            mp_context=ctx,
            max_tasks_per_child=TASKS_PER_WORKER,
        ) as pool:
            futures = {pool.submit(_worker, task): task for task in batch}
            for fut in as_completed(futures):
                task = futures[fut]
                try:
                    record(fut.result())
                except BrokenProcessPool:
                    if alone:
                        record(
                            (
                                task[0],
                                task[1],
                                None,
                                "the worker process died while converting it (a crash in a library, or out of memory)",
                            )
                        )
                        continue
                    broken[task[0]] = broken.get(task[0], 0) + 1
                    (suspects if broken[task[0]] >= 2 else pending).append(task)


def _settings_from_json(text: str) -> ConvertSettings:
    d = json.loads(text)
    d.pop("extrinsics_override_sha1", None)
    p = d.pop("perception")
    p["crop_min"] = tuple(p["crop_min"])
    p["crop_max"] = tuple(p["crop_max"])
    d["svo_resolution"] = tuple(d["svo_resolution"])
    if d.get("intrinsics_resolution") is not None:
        d["intrinsics_resolution"] = tuple(d["intrinsics_resolution"])
    d["stereo_baselines"] = tuple((str(k), float(v)) for k, v in d.get("stereo_baselines", ()))
    stereo = StereoConfig(**d.pop("stereo", {}))
    return ConvertSettings(perception=PerceptionConfig(**p), stereo=stereo, **d)


def _instruction_of(episode: Path) -> str:
    with RawEpisode(episode) as ep:
        return ep.instruction


def run_convert(
    input_root: str | os.PathLike,
    output_root: str | os.PathLike,
    *,
    settings: ConvertSettings = ConvertSettings(),
    workers: int = 0,
    shard: tuple[int, int] = (0, 1),
    include_failure: bool = False,
    text_encoder: Callable[[str], npt.ArrayLike] | None = None,
    n_val: int = 5,
    progress: bool = True,
) -> ConvertSummary:
    """Convert every episode under ``input_root`` (this shard's share) into ``output_root``.

    Args:
        workers: processes (0: one per CPU; 1: in this process, no pool).
        include_failure: also convert episodes under ``failure/`` (the released converter takes success only).
        text_encoder: ``str -> (D,)`` embedding (the network's CLIP); each distinct instruction is encoded
            once. ``None``: only the raw instruction is stored, and the file says so.
        n_val: episodes marked ``train: false`` in the manifest (released: 5), chosen by a seeded hash of the
            whole run's episode list so that shards agree; none when the run has fewer than ``2 * n_val``.
    """
    t0 = time.perf_counter()
    inp, outp = Path(input_root), Path(output_root)
    if not inp.exists():
        raise FileNotFoundError(f"input folder {inp} does not exist")
    if workers < 0 or n_val < 0:
        raise OptionError(f"workers ({workers}) and n_val ({n_val}) must be >= 0")
    episodes = (
        [inp] if (inp / TRAJECTORY_FILE).is_file() else find_episodes(inp, include_failure=include_failure)
    )
    all_outs = [output_path_for(e, inp, outp) for e in episodes]
    val = split_validation(
        [str(o.relative_to(outp)) for o in all_outs], n_val=n_val, seed=settings.perception.seed
    )
    i, n = shard
    mine = [(e, o) for k, (e, o) in enumerate(zip(episodes, all_outs)) if k % n == i]
    summary = ConvertSummary(planned=len(mine))
    sj = settings.to_json()
    todo, done_ok = [], []
    for e, o in mine:
        for stale in o.parent.glob(f".{PROCESSED_FILE}.tmp-*") if o.parent.is_dir() else []:
            stale.unlink(missing_ok=True)  # left by a worker killed mid-write; this episode is only ours
        if _already_done(o, sj):
            summary.skipped += 1
            done_ok.append(o)
        else:
            todo.append((e, o))
    embeddings: dict[str, np.ndarray] = {}
    instr_by_episode: dict[Path, str] = {}
    if text_encoder is not None and todo:
        cache = text_encoder if isinstance(text_encoder, TextEncoderCache) else TextEncoderCache(text_encoder)
        for e, _ in todo:
            try:
                instr_by_episode[e] = _instruction_of(e)
                embeddings[instr_by_episode[e]] = cache(instr_by_episode[e])
            except Exception as err:  # noqa: BLE001 - the worker reports the unreadable file in the summary
                log.debug("no instruction from %s: %s", e, err)
    tasks = [
        (str(e), str(o), sj, embeddings.get(instr_by_episode.get(e, ""), None) if text_encoder else None)
        for e, o in todo
    ]
    from robot.progress import Progress

    label = "convert" if n == 1 else f"convert shard {i}/{n}"
    bar = Progress(label=label, total=len(tasks), unit="episodes", enabled=progress)

    def record(res: tuple[str, str, dict[str, Any] | None, str]) -> None:
        episode, out, result, err = res
        if result is None:
            summary.failed.append((episode, err))
            log.warning("skipped %s: %s", episode, err)
        else:
            summary.converted += 1
            summary.frames += result["frames"]
            summary.idle_dropped += result["idle_dropped"]
            summary.unmatched_dropped += result["unmatched_dropped"]
            summary.padded_frames += result["padded"]
            for name in result["sources"].values():
                summary.sources[name] = summary.sources.get(name, 0) + 1
            for flag in result["flags"]:
                summary.flagged.append((episode, flag))
                log.warning("flagged %s: %s", episode, flag)
            done_ok.append(Path(out))
        failed = f", {len(summary.failed)} failed" if summary.failed else ""
        bar.update(1, note=f"{summary.frames} frames{failed}")

    nproc = (os.cpu_count() or 1) if workers <= 0 else workers
    if nproc == 1 or len(tasks) <= 1:
        for task in tasks:
            record(_worker(task))
    else:
        _run_pool(tasks, nproc, record)
    said = f"{summary.converted}/{len(tasks)} episodes converted, {summary.frames} frames"
    if summary.skipped:
        said += f", {summary.skipped} already converted"
    if summary.failed:
        said += f", {len(summary.failed)} failed"
    bar.close(said)
    # the manifest and the statistics are made from what was kept, after it was kept: every output (this run's
    # and the ones skipped as already converted, perhaps by an older version) is read back and checked again
    entries, train_actions = [], []
    for o in sorted(done_ok):
        rel = o.relative_to(outp)
        try:
            with ProcessedFile(o) as f:
                lang = f.instruction
                ld = f.low_dim()
            check_values(
                str(o),
                {
                    "cartesian_position": ld["cartesian_position"],
                    "gripper_position": ld["gripper_position"],
                    "abs_pos": ld["abs_pos"],
                    "abs_rot_6d": ld["abs_rot_6d"],
                    "action_gripper": ld["action_gripper"],
                },
                positions=("cartesian_position", "abs_pos"),
            )
        except Exception as e:  # noqa: BLE001 - reported per episode and left out of manifest and statistics
            summary.failed.append((str(o), f"output not usable, left out of the manifest: {e}"))
            continue
        entries.append(ManifestEntry(path=str(rel), lang=lang, train=str(rel) not in val))
        if entries[-1].train:
            train_actions.append(
                np.concatenate([ld["abs_pos"], ld["abs_rot_6d"], ld["action_gripper"]], axis=1)
            )
    if train_actions:
        stats_name = STATS_FILE if n == 1 else f"norm_stats.shard-{i}-of-{n}.json"
        NormStats.from_data(train_actions).save(outp / stats_name)
        summary.stats = str(outp / stats_name)
    name = MANIFEST_FILE if n == 1 else f"manifest.shard-{i}-of-{n}.json"
    if entries or not (outp / name).exists():  # a run that kept nothing leaves an earlier manifest alone
        write_manifest(outp / name, entries)
        summary.manifest = str(outp / name)
    summary.seconds = time.perf_counter() - t0
    return summary


def merge_manifests(output_root: str | os.PathLike) -> Path:
    """Join every ``manifest.shard-*.json`` in ``output_root`` into ``manifest.json`` (sorted, no duplicates),
    and the shards' ``norm_stats.shard-*.json`` into ``norm_stats.json``."""
    outp = Path(output_root)
    seen: dict[str, ManifestEntry] = {}
    shards = sorted(outp.glob("manifest.shard-*.json"))
    if not shards:
        raise FileNotFoundError(f"no manifest.shard-*.json in {outp}")
    for p in shards:
        for e in read_manifest(p):
            rel = os.path.relpath(e.path, outp)
            seen[rel] = ManifestEntry(path=rel, lang=e.lang, train=e.train)
    dest = outp / MANIFEST_FILE
    write_manifest(dest, [seen[k] for k in sorted(seen)])
    stats = None
    for p in sorted(outp.glob("norm_stats.shard-*.json")):
        s = NormStats.load(p)
        stats = s if stats is None else stats.merge(s)
    if stats is not None:
        stats.save(outp / STATS_FILE)
    return dest


def load_text_encoder(spec: str) -> Callable[[str], npt.ArrayLike]:
    """``"package.module:function"`` to that callable; ``"package.module:factory()"`` calls the factory (no
    arguments) and uses the encoder it returns (e.g. one that loads CLIP once)."""
    import importlib

    factory = spec.endswith("()")
    mod_name, _, attr = spec.removesuffix("()").partition(":")
    if not mod_name or not attr:
        raise OptionError(f"--text-encoder must look like package.module:function, got {spec!r}")
    try:
        module = importlib.import_module(mod_name)
    except ImportError as e:
        raise OptionError(f"--text-encoder {spec!r}: module {mod_name!r} cannot be imported ({e})") from None
    obj = getattr(module, attr, None)
    if obj is None or not callable(obj):
        raise OptionError(f"--text-encoder {spec!r}: {mod_name} has no function {attr!r}")
    return obj() if factory else obj
