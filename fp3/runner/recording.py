"""Recording a rollout as a raw episode (DROID's layout, ``robot.episode``), with the predicted chunks.

The episode is written by the same crash-safe :class:`robot.episode.RawEpisodeWriter` that collection uses, so
``fp3.data.raw.RawEpisode`` (and ``fp3 convert``) read a rollout like any demonstration: ``trajectory.h5``
with DROID's keys (``action/cartesian_position`` is what was sent, after the safety layer) and
``recordings/RGBD/<serial>.h5`` with the frames. The runner adds, per control step:

- ``action/target_cartesian_position`` (6), ``action/target_gripper_position``: what the runner asked for
  (after blending and the step limiter, before the safety layer);
- ``policy/chunk_id``, ``policy/chunk_index``: the chunk and index the action came from (0 and -1 for a hold);
- ``policy/hold`` (bool): the watchdog or a pause held the pose; also DROID's
  ``observation/controller_info/movement_enabled`` is False on those steps;
- ``policy/chunk_T_base_flange`` (16, 4, 4), ``policy/chunk_gripper`` (16,), ``policy/chunk_obs_step``,
  ``policy/chunk_inference_s``: the chunk being executed at that step (repeated across its steps; unique
  chunks are the rows where ``chunk_id`` changes). Steps before the first chunk carry NaN poses and
  ``chunk_id`` 0.

The episode goes to ``failure/`` unless :meth:`RolloutRecorder.close` is told it succeeded (DROID's rule).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from fp3.runner.chunk import PlannedChunk
from robot.geometry import cartesian_position_from_pose
from robot.types import Action, Observation

log = logging.getLogger(__name__)


class RolloutRecorder:
    """Writes one rollout. Call :meth:`add_tick` once per control tick, then :meth:`close`.

    Args:
        root: the folder that holds ``success/`` and ``failure/``.
        cameras: (serial, role value) of each camera to record.
        task: the instruction (DROID's ``current_task``).
        mode: the runner's chunk mode (an episode attribute).
        robot_serial: DROID's ``robot_serial_number`` (``sim`` for the twin).
        record_frames: store the camera frames (and their extrinsics); off: the robot and the actions only.
        pred_horizon: actions per chunk (the shape of the chunk columns).
    """

    def __init__(
        self,
        root: str | Path,
        *,
        cameras: list[tuple[str, str]],
        task: str = "",
        mode: str = "",
        robot_serial: str = "",
        record_frames: bool = True,
        pred_horizon: int = 16,
    ) -> None:
        from robot.episode import CameraSpec, EpisodeMetadata, RawEpisodeWriter

        self.record_frames = record_frames
        self.pred_horizon = pred_horizon
        specs = [CameraSpec(serial=s, role=r) for s, r in cameras] if record_frames else []
        self._writer = RawEpisodeWriter(
            root,
            metadata=EpisodeMetadata(
                current_task=task,
                robot_serial_number=robot_serial,
                extra={"recorded_by": "fp3 run", "runner_mode": mode},
            ),
            cameras=specs,
        )
        self.ticks = 0

    @property
    def folder(self) -> Path:
        return self._writer.path

    def add_tick(
        self,
        obs: Observation,
        *,
        sent: Action,
        requested: Action,
        chunk: PlannedChunk | None,
        chunk_id: int,
        chunk_index: int,
        hold: str,
    ) -> None:
        """Record one tick (cheap: the writer copies and returns; a background thread writes)."""
        if chunk is not None:
            T = np.asarray(chunk.chunk.T_base_flange, dtype=np.float64)
            g = np.asarray(chunk.chunk.gripper, dtype=np.float64)
            obs_step, inference_s = chunk.obs_tick, chunk.inference_s
        else:
            T = np.full((self.pred_horizon, 4, 4), np.nan)
            g = np.full(self.pred_horizon, np.nan)
            obs_step, inference_s = -1, np.nan
        extra: Mapping[str, np.ndarray] = {
            "action/target_cartesian_position": cartesian_position_from_pose(requested.T_base_flange),
            "action/target_gripper_position": np.float64(requested.gripper_position),
            "policy/chunk_id": np.int64(chunk_id),
            "policy/chunk_index": np.int64(chunk_index),
            "policy/hold": np.bool_(bool(hold)),
            "policy/chunk_T_base_flange": T,
            "policy/chunk_gripper": g,
            "policy/chunk_obs_step": np.int64(obs_step),
            "policy/chunk_inference_s": np.float64(inference_s),
        }
        if not self.record_frames:
            obs = dataclasses.replace(obs, frames={}, T_base_cam={})
        self._writer.add_step(observation=obs, action=sent, movement_enabled=not hold, extra=extra)
        self.ticks += 1

    def close(self, *, success: bool = False) -> Path:
        """Finish writing and file the episode under ``success/`` or ``failure/``; returns its folder."""
        folder = self._writer.close(success=success)
        log.info("rollout recorded in %s (%d ticks)", folder, self.ticks)
        return folder


def read_rollout(folder: str | Path) -> dict[str, np.ndarray]:
    """Every dataset of a recorded ``trajectory.h5`` as arrays, keyed by path (for scoring and tests)."""
    import h5py

    out: dict[str, np.ndarray] = {}
    with h5py.File(Path(folder) / "trajectory.h5", "r") as f:
        f.visititems(
            lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None
        )
    return out
