"""Episodes as the replay viewer shows them (``fp3 view``): raw episodes, converted files, eval rollouts.

Each episode becomes a :class:`viewer.replay.EpisodeEntry` whose :class:`~viewer.replay.Episode` hands the
viewer plain arrays per step, base frame (x forward, y left, z up, metres):

- a raw episode (ours or DROID's, read by :class:`fp3.data.raw.RawEpisode`, so any frame source it reads):
  the clouds are made from the recorded frames by :func:`fp3.perception.cloud.cloud_from_depth` with the
  given :class:`~fp3.perception.cloud.PerceptionConfig` (crop box, N, FPS), i.e. as the policy sees them.
  A demonstration is sampled as ``fp3 convert`` samples it (FPS seed ``seed + step``); a policy rollout (it
  has ``policy/chunk_id``) as the running policy did (FPS seed ``seed``: ``clouds_from_observation``), so
  with the checkpoint's perception settings the clouds are exactly the policy's input;
- a converted file (``trajectory_pcd.h5``): its stored clouds, which are the policy's input by definition;
  the joint positions (the file has none) come from the raw episode it was converted from when that is on
  this machine (``fp3_source``, the kept steps), else only the flange frame is drawn;
- an eval output folder (``trials.jsonl``): the rollouts its trials recorded (``fp3 eval
  --record-rollouts``), each with the trial's success flag, setting and scene.

Also shown per step: the robot at the recorded joint positions, the recorded action (the flange target and
gripper command), and for rollouts the chunk being executed at that step (``policy/chunk_T_base_flange``,
with the index sent at that step).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from fp3.data.errors import EpisodeFormatError
from fp3.data.processed import MANIFEST_FILE, PROCESSED_FILE, VIEW_NAMES, ProcessedFile, read_manifest
from fp3.data.raw import TRAJECTORY_FILE, RawEpisode, droid6_to_pose, find_episodes
from fp3.perception.cloud import PerceptionConfig, cloud_from_depth
from viewer.replay import EpisodeEntry, EpisodeStep, StepCamera
from viewer.server import ChunkView

log = logging.getLogger(__name__)

TRIALS_FILE = "trials.jsonl"
ROLLOUTS_DIR = "rollouts"
ROLES = ("wrist", "third_person")


@dataclasses.dataclass(frozen=True)
class Browse:
    """What a path holds: ``kind`` (``raw``, ``processed``, ``eval``, ``folder``), the episodes, and where
    they were found."""

    kind: str
    entries: list[EpisodeEntry]
    root: Path


def _perception_text(cfg: PerceptionConfig, origin: str) -> str:
    return (
        f"clouds: {cfg.n_points} points per view, crop {tuple(cfg.crop_min)} .. {tuple(cfg.crop_max)} m, "
        f"FPS seed {cfg.seed}"
        + (f", voxel {cfg.voxel_size} m" if cfg.voxel_size else "")
        + (f", pixel stride {cfg.pixel_stride}" if cfg.pixel_stride > 1 else "")
        + f" ({origin})"
    )


class RawEpisodeReplay:
    """A raw episode (a demonstration or a rollout) for the viewer; clouds are made step by step.

    Args:
        path: the episode folder.
        perception: how the clouds are made (the policy's settings).
        perception_origin: where those settings came from (shown on the page).
        success: overrides the file's success attribute (an eval's trial record).
        label: extra words about the episode for the page (the eval setting and scene).
        frames, third_person: as :class:`fp3.data.raw.RawEpisode` takes them.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        perception: PerceptionConfig,
        perception_origin: str = "",
        success: bool | None = None,
        label: str = "",
        frames: str = "auto",
        third_person: str = "ext1",
    ) -> None:
        self.perception = perception
        self._ep = RawEpisode(path, frames=frames, third_person=third_person)
        try:
            self._load(success, label, perception_origin)
        except Exception:
            self._ep.close()
            raise

    def _load(self, success: bool | None, label: str, origin: str) -> None:
        ep = self._ep
        self.length = ep.length
        self.instruction = ep.instruction
        self.success = ep.success if success is None else bool(success)
        self.roles = [r for r in ROLES if r in ep.cameras and ep.frame_source(r) != "none"]
        self._T_base_flange = droid6_to_pose(ep.cartesian_position)
        self._gripper = ep.gripper_position
        q = _optional(ep, "observation/robot_state/joint_positions")
        self._q = None if q is None else q.astype(np.float64).reshape(self.length, 7)
        self._action_T = droid6_to_pose(ep.action_cartesian_position)
        self._action_g = ep.action_gripper_position
        self._T_base_cam = {r: ep.T_base_cam(r) for r in self.roles}
        names = ("chunk_id", "chunk_index", "hold", "chunk_T_base_flange", "chunk_gripper", "chunk_obs_step")
        found = {name: _optional(ep, f"policy/{name}") for name in names}
        self._policy: dict[str, np.ndarray] = {k: v for k, v in found.items() if v is not None}
        self.rollout = "chunk_id" in self._policy
        kind = "policy rollout" if self.rollout else "demonstration"
        who = "ours" if ep.ours else "DROID's layout"
        lines = [f"raw episode ({kind}, {who}): `{ep.path}`"]
        if label:
            lines.append(label)
        if self.roles:
            sources = ", ".join(f"{r} {ep.frame_source(r)}" for r in self.roles)
            seeding = "as the running policy" if self.rollout else "as fp3 convert"
            lines.append(
                _perception_text(self.perception, origin) + f"; frames: {sources}; sampled {seeding}"
            )
        else:
            lines.append("no camera frames recorded: robot and actions only")
        if self._q is None:
            lines.append("no joint positions in the file: flange frame only")
        self.summary = "  \n".join(lines)

    def step(self, t: int) -> EpisodeStep:
        from fp3.data.frames import FrameMismatchError

        if not 0 <= t < self.length:
            raise IndexError(f"{self._ep.path}: step {t} out of range [0, {self.length})")
        cfg = self.perception
        clouds: dict[str, np.ndarray] = {}
        cameras: dict[str, StepCamera] = {}
        notes: list[str] = []
        for role in self.roles:
            try:
                fr = self._ep.frame(role, t)
            except FrameMismatchError:
                notes.append(f"{role}: no frame at this step")
                continue
            T = self._T_base_cam[role][t]
            # the converter seeds FPS per step; the running policy with the config's seed (what it saw)
            view = cloud_from_depth(
                depth=fr.depth,
                rgb=fr.rgb,
                K=fr.K,
                T_base_cam=T,
                config=cfg,
                seed=cfg.seed if self.rollout else cfg.seed + t,
            )
            clouds[role] = view.points
            cameras[role] = StepCamera(T, np.asarray(fr.K, np.float64), fr.depth.shape[1], fr.depth.shape[0])
            if view.padded:
                notes.append(
                    f"{role}: only {view.n_valid} points in the crop box (repeated to {cfg.n_points})"
                )
        chunk = None
        if self.rollout and "chunk_T_base_flange" in self._policy:
            T_chunk = np.asarray(self._policy["chunk_T_base_flange"][t], np.float64)
            if np.all(np.isfinite(T_chunk)):
                chunk = ChunkView(
                    T_base_flange=T_chunk,
                    gripper=np.asarray(self._policy["chunk_gripper"][t], np.float64),
                    executed=int(self._policy["chunk_index"][t]),
                    chunk_id=int(self._policy["chunk_id"][t]),
                )
                if "chunk_obs_step" in self._policy:
                    notes.append(f"chunk predicted from step {int(self._policy['chunk_obs_step'][t])}")
            if "hold" in self._policy and bool(self._policy["hold"][t]):
                notes.append("**held** (the runner held the pose at this step)")
        return EpisodeStep(
            clouds=clouds,
            T_base_flange=self._T_base_flange[t],
            gripper_position=float(self._gripper[t]),
            joint_positions=None if self._q is None else self._q[t],
            action_T_base_flange=self._action_T[t],
            action_gripper=float(self._action_g[t]),
            chunk=chunk,
            cameras=cameras,
            note="  \n".join(notes),
        )

    def close(self) -> None:
        self._ep.close()


class ProcessedEpisodeReplay:
    """A converted file (``trajectory_pcd.h5``, ours or the released converter's) for the viewer."""

    def __init__(self, path: str | os.PathLike, *, success: bool | None = None) -> None:
        import h5py

        from robot.geometry import make_pose, rotation_from_6d

        self.path = Path(path)
        self._f = ProcessedFile(self.path)
        try:
            f = self._f
            self.length = f.length
            self.instruction = f.instruction
            self.roles = list(f.roles)
            low = f.low_dim()
            self._T_base_flange = droid6_to_pose(low["cartesian_position"])
            self._gripper = low["gripper_position"][:, 0]
            R = rotation_from_6d(low["abs_rot_6d"])
            self._action_T = np.stack([make_pose(R[i], low["abs_pos"][i]) for i in range(self.length)])
            self._action_g = low["action_gripper"][:, 0]
            self._cams: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            with h5py.File(self.path, "r") as h:
                attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in h.attrs.items()}
                for role in self.roles:
                    ek = f"observation/camera/extrinsics/{VIEW_NAMES[role]}"
                    ik = f"observation/camera/intrinsics/{VIEW_NAMES[role]}"
                    if ek in h and ik in h:
                        e = np.asarray(h[ek][()], np.float64).reshape(self.length, 6)
                        k = np.asarray(h[ik][()], np.float64).reshape(self.length, 3, 3)
                        self._cams[role] = (droid6_to_pose(e), k)
            stored = attrs.get("success")
            self.success = bool(stored) if stored is not None and success is None else success
            self._q, joints_note = self._joints_from_source(attrs)
            settings = f.settings
            lines = [f"converted file ({'ours' if not f.released else 'released converter'}): `{self.path}`"]
            if settings and "perception" in settings:
                p = settings["perception"]
                lines.append(
                    f"clouds as stored: {f.n_points} points per view, crop {tuple(p['crop_min'])} .. "
                    f"{tuple(p['crop_max'])} m (the converter's settings)"
                )
            else:
                lines.append(f"clouds as stored: {f.n_points} points per view")
            lines.append(joints_note)
            self.summary = "  \n".join(lines)
        except Exception:
            self._f.close()
            raise

    def _joints_from_source(self, attrs: dict[str, Any]) -> tuple[np.ndarray | None, str]:
        """The joint positions of the kept steps, from the raw episode this file was converted from."""
        source = attrs.get("fp3_source")
        kept = attrs.get("fp3_kept_steps")
        if not source or kept is None:
            return None, "no joint positions in the file: flange frame only"
        src = Path(str(source)) / TRAJECTORY_FILE
        if not src.is_file():
            return None, f"no joint positions (its raw episode {source} is not here): flange frame only"
        import h5py

        steps = np.asarray(json.loads(kept), dtype=np.int64)
        try:
            with h5py.File(src, "r") as h:
                q = np.asarray(h["observation/robot_state/joint_positions"][()], np.float64)
        except (OSError, KeyError) as e:
            return None, f"no joint positions ({src}: {e}): flange frame only"
        if len(steps) != self.length or (len(steps) and steps.max() >= len(q)):
            return None, f"no joint positions ({src} does not match this file's steps): flange frame only"
        return q[steps].reshape(self.length, 7), f"joint positions from the raw episode `{source}`"

    def step(self, t: int) -> EpisodeStep:
        if not 0 <= t < self.length:
            raise IndexError(f"{self.path}: step {t} out of range [0, {self.length})")
        clouds = {role: self._f.clouds(role, t, t + 1)[0] for role in self.roles}
        cameras = {}
        for role, (T, K) in self._cams.items():
            # the file keeps K but not the image size; the principal point is at about ((W-1)/2, (H-1)/2)
            w, h = max(round(2 * K[t, 0, 2] + 1), 1), max(round(2 * K[t, 1, 2] + 1), 1)
            cameras[role] = StepCamera(T[t], K[t], w, h)
        return EpisodeStep(
            clouds=clouds,
            T_base_flange=self._T_base_flange[t],
            gripper_position=float(self._gripper[t]),
            joint_positions=None if self._q is None else self._q[t],
            action_T_base_flange=self._action_T[t],
            action_gripper=float(self._action_g[t]),
            cameras=cameras,
        )

    def close(self) -> None:
        self._f.close()


def _optional(ep: RawEpisode, key: str) -> np.ndarray | None:
    """A dataset of the episode, or None when the file does not have it."""
    try:
        return ep.array(key)
    except EpisodeFormatError:
        return None


def _relative_name(path: Path, root: Path) -> str:
    try:
        rel = path.relative_to(root)
    except ValueError:
        return str(path)
    return str(rel) if str(rel) != "." else path.name


def read_trials(eval_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The trial records of an eval output folder (``trials.jsonl``, one JSON object per line)."""
    p = Path(eval_dir) / TRIALS_FILE
    out = []
    for i, line in enumerate(p.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except ValueError as e:
            raise EpisodeFormatError(f"{p}: line {i + 1} is not JSON ({e})") from e
    return out


def _rollout_path(record: dict[str, Any], eval_dir: Path) -> Path | None:
    """Where a trial's rollout is: as recorded, or (a moved eval folder) under ``eval_dir/rollouts``."""
    text = str(record.get("rollout") or "")
    if not text:
        return None
    p = Path(text)
    if (p / TRAJECTORY_FILE).is_file():
        return p
    parts = p.parts
    if ROLLOUTS_DIR in parts:
        moved = eval_dir.joinpath(*parts[parts.index(ROLLOUTS_DIR) :])
        if (moved / TRAJECTORY_FILE).is_file():
            return moved
    if not p.is_absolute() and (eval_dir / p / TRAJECTORY_FILE).is_file():
        return eval_dir / p
    return None


def browse(
    path: str | os.PathLike,
    *,
    perception: PerceptionConfig,
    perception_origin: str = "",
    frames: str = "auto",
    third_person: str = "ext1",
) -> Browse:
    """The episodes under ``path``: an episode folder, a folder of episodes (raw and converted, success and
    failure), a converted file, a manifest (or a folder with one), or an eval output folder."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")

    def raw(folder: Path, name: str, *, success: bool | None = None, label: str = "") -> EpisodeEntry:
        def open_() -> RawEpisodeReplay:
            return RawEpisodeReplay(
                folder,
                perception=perception,
                perception_origin=perception_origin,
                success=success,
                label=label,
                frames=frames,
                third_person=third_person,
            )

        flag = success if success is not None else _raw_success(folder)
        return EpisodeEntry(name=name, open=open_, success=flag)

    def processed(file: Path, name: str) -> EpisodeEntry:
        return EpisodeEntry(
            name=name, open=lambda: ProcessedEpisodeReplay(file), success=_processed_success(file)
        )

    if p.is_file():
        if p.suffix == ".json":
            return Browse("processed", _manifest_entries(p, processed), p.parent)
        if p.name == TRAJECTORY_FILE:
            return Browse("raw", [raw(p.parent, p.parent.name)], p.parent)
        return Browse("processed", [processed(p, p.parent.name or p.name)], p.parent)
    if (p / TRIALS_FILE).is_file():
        entries = []
        for record in read_trials(p):
            folder = _rollout_path(record, p)
            if folder is None:
                continue
            name = f"{record.get('setting', '')} {record.get('scene_id', '')} trial {record.get('trial', '')}"
            label = (
                f"eval trial: {record.get('task', '')}, {record.get('setting', '')}, scene "
                f"{record.get('scene_id', '')}, object {record.get('object_id', '')}, "
                f"seed {record.get('seed', '')}, "
                f"{record.get('ticks', '')} ticks, end {record.get('end_state', '')}"
                + (f" ({record['message']})" if record.get("message") else "")
            )
            entries.append(raw(folder, name.strip(), success=bool(record.get("success")), label=label))
        if not entries and (p / ROLLOUTS_DIR).is_dir():
            entries = [
                raw(e, _relative_name(e, p)) for e in find_episodes(p / ROLLOUTS_DIR, include_failure=True)
            ]
        if not entries:
            raise EpisodeFormatError(
                f"{p}: an eval output without recorded rollouts (run fp3 eval with --record-rollouts)"
            )
        return Browse("eval", entries, p)
    if (p / TRAJECTORY_FILE).is_file():
        return Browse("raw", [raw(p, p.name)], p)
    if (p / MANIFEST_FILE).is_file():
        return Browse("processed", _manifest_entries(p / MANIFEST_FILE, processed), p)
    entries = [raw(e, _relative_name(e, p)) for e in find_episodes(p, include_failure=True)]
    entries += [processed(f, _relative_name(f.parent, p)) for f in sorted(p.rglob(PROCESSED_FILE))]
    if not entries:
        raise EpisodeFormatError(
            f"{p}: no episodes found (looked for {TRAJECTORY_FILE}, {PROCESSED_FILE}, {MANIFEST_FILE} and "
            f"{TRIALS_FILE})"
        )
    return Browse("folder", entries, p)


def _manifest_entries(manifest: Path, processed) -> list[EpisodeEntry]:
    entries = []
    for e in read_manifest(manifest):
        f = Path(e.path)
        entries.append(
            processed(f, _relative_name(f.parent, manifest.parent) + ("" if e.train else " (val)"))
        )
    if not entries:
        raise EpisodeFormatError(f"{manifest}: the manifest lists no episodes")
    return entries


def _raw_success(folder: Path) -> bool | None:
    """success/ or failure/ in the path (DROID's layout), without opening the file."""
    parts = folder.parts
    if "success" in parts:
        return True
    if "failure" in parts:
        return False
    return None


def _processed_success(file: Path) -> bool | None:
    return _raw_success(file.parent)
