"""Recording a rollout in the raw episode layout (DROID's), with the predicted chunks, for later scoring.

One folder per rollout: ``<root>/failure/<YYYY-MM-DD>/<time>/`` (DROID writes every episode under
``failure/`` first; :meth:`RolloutRecorder.close` moves it to ``success/`` when told it succeeded), holding

- ``trajectory.h5``: DROID's keys that this setup has, one row per control tick:
  ``observation/robot_state/{cartesian_position, joint_positions, joint_velocities, gripper_position}``,
  ``observation/camera_extrinsics/<serial>_left`` (6, DROID's xyz + Euler "xyz" of ``T_base_cam``),
  ``observation/camera_intrinsics/<serial>_left`` (3x3), ``observation/camera_type/<serial>`` (0 wrist,
  1 exterior), ``observation/timestamp/robot_state/robot_timestamp_nanos``,
  ``observation/timestamp/cameras/<serial>_estimated_capture`` (ns),
  ``observation/controller_info/{movement_enabled, success, failure}``, ``action/{cartesian_position,
  gripper_position}`` (what was sent, after the safety layer), ``action/{target_cartesian_position,
  target_gripper_position}`` (what the runner asked for); plus the policy's side:
  ``policy/{chunk_id, chunk_index, hold}`` per tick and ``policy/chunks/{T_base_flange (K, Tp, 4, 4),
  gripper (K, Tp), chunk_id, obs_tick, inference_s}`` per chunk. Attributes: ``current_task``, ``success``,
  ``failure``, ``time``, ``version_number``, ``recorded_by``, ``runner_mode``.
- ``recordings/frames/<serial>.h5``: ``rgb`` (T, H, W, 3) uint8 and ``depth`` (T, H, W) float16 metres (NaN
  invalid), gzip-compressed; DROID keeps pixels outside the h5 too.

Writing happens in a background thread fed by a queue, so the control loop only enqueues.
"""

from __future__ import annotations

import logging
import queue
import shutil
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from robot.geometry import cartesian_position_from_pose
from robot.types import Action, CameraRole, Observation

log = logging.getLogger(__name__)

_DONE = object()


class RolloutRecorder:
    """Writes one rollout. Call :meth:`add_tick` per tick, :meth:`add_chunk` per chunk, then :meth:`close`.

    Args:
        root: the folder that holds ``success/`` and ``failure/``.
        task: the instruction.
        mode: the runner's chunk mode (an attribute).
        record_frames: also store the camera frames.
    """

    def __init__(self, root: str | Path, *, task: str = "", mode: str = "", record_frames: bool = True) -> None:
        import h5py

        stamp = time.localtime()
        self.root = Path(root)
        self.folder = self.root / "failure" / time.strftime("%Y-%m-%d", stamp) / time.strftime("%a_%b_%d_%H:%M:%S_%Y", stamp)
        suffix = 1
        base = self.folder
        while self.folder.exists():
            suffix += 1
            self.folder = base.with_name(f"{base.name}_{suffix}")
        self.folder.mkdir(parents=True)
        self.record_frames = record_frames
        self._h5 = h5py.File(self.folder / "trajectory.h5", "w")
        self._h5.attrs.update(
            {"current_task": task, "success": False, "failure": False, "time": time.asctime(stamp),
             "version_number": "1.3", "recorded_by": "fp3 run", "runner_mode": mode}
        )
        self._frames: dict[str, Any] = {}
        self._queue: queue.Queue[object] = queue.Queue()
        self._error: BaseException | None = None
        self.ticks = 0
        self._thread = threading.Thread(target=self._run, name="fp3-recorder", daemon=True)
        self._thread.start()

    # The loop's side (cheap) ---------------------------------------------------------------------

    def add_tick(self, obs: Observation, sent: Action, requested: Action, *, chunk_id: int, chunk_index: int, hold: str) -> None:
        self._queue.put(("tick", obs, sent, requested, chunk_id, chunk_index, hold))
        self.ticks += 1

    def add_chunk(self, T_base_flange: np.ndarray, gripper: np.ndarray, *, chunk_id: int, obs_tick: int, inference_s: float) -> None:
        self._queue.put(("chunk", np.asarray(T_base_flange), np.asarray(gripper), chunk_id, obs_tick, inference_s))

    def close(self, *, success: bool | None = None) -> Path:
        """Finish writing; ``success=True`` moves the folder under ``success/``. Returns the episode folder."""
        self._queue.put(_DONE)
        self._thread.join()
        self._h5.attrs["success"] = bool(success)
        self._h5.attrs["failure"] = success is False
        self._h5.close()
        for f in self._frames.values():
            f.close()
        if self._error is not None:
            raise RuntimeError(f"recording {self.folder} failed: {self._error!r}") from self._error
        if success:
            target = self.root / "success" / self.folder.relative_to(self.root / "failure")
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(self.folder), str(target))
            self.folder = target
        log.info("rollout recorded in %s (%d ticks)", self.folder, self.ticks)
        return self.folder

    # The writer thread ---------------------------------------------------------------------------

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _DONE:
                return
            if self._error is not None:
                continue
            try:
                if item[0] == "tick":  # type: ignore[index]
                    self._write_tick(*item[1:])  # type: ignore[index]
                else:
                    self._write_chunk(*item[1:])  # type: ignore[index]
            except Exception as exc:  # noqa: BLE001 - reported at close
                log.exception("recording failed; the rest of this rollout is not written")
                self._error = exc

    def _append(self, key: str, value: Any, dtype: Any = np.float64) -> None:
        arr = np.asarray(value, dtype=dtype)
        if key not in self._h5:
            self._h5.create_dataset(key, shape=(0, *arr.shape), maxshape=(None, *arr.shape), dtype=arr.dtype, chunks=(64, *arr.shape) if arr.ndim < 2 else True)
        ds = self._h5[key]
        ds.resize(ds.shape[0] + 1, axis=0)
        ds[-1] = arr

    def _write_tick(self, obs: Observation, sent: Action, requested: Action, chunk_id: int, chunk_index: int, hold: str) -> None:
        s = obs.robot
        self._append("observation/robot_state/cartesian_position", s.cartesian_position)
        self._append("observation/robot_state/joint_positions", s.joint_positions)
        self._append("observation/robot_state/joint_velocities", s.joint_velocities)
        self._append("observation/robot_state/gripper_position", s.gripper_position)
        self._append("observation/timestamp/robot_state/robot_timestamp_nanos", s.timestamp_ns, np.int64)
        self._append("observation/controller_info/movement_enabled", not hold, np.bool_)
        for role, frame in obs.frames.items():
            serial = frame.serial
            self._append(f"observation/camera_extrinsics/{serial}_left", cartesian_position_from_pose(obs.T_base_cam[role]))
            self._append(f"observation/camera_intrinsics/{serial}_left", frame.K)
            self._append(f"observation/camera_type/{serial}", 0 if role is CameraRole.WRIST else 1, np.int64)
            self._append(f"observation/timestamp/cameras/{serial}_estimated_capture", frame.timestamp_ns, np.int64)
            if self.record_frames:
                self._write_frame(serial, frame.rgb, frame.depth)
        self._append("action/cartesian_position", cartesian_position_from_pose(sent.T_base_flange))
        self._append("action/gripper_position", sent.gripper_position)
        self._append("action/target_cartesian_position", cartesian_position_from_pose(requested.T_base_flange))
        self._append("action/target_gripper_position", requested.gripper_position)
        self._append("policy/chunk_id", chunk_id, np.int64)
        self._append("policy/chunk_index", chunk_index, np.int64)
        self._append("policy/hold", bool(hold), np.bool_)

    def _write_frame(self, serial: str, rgb: np.ndarray, depth: np.ndarray) -> None:
        import h5py

        f = self._frames.get(serial)
        if f is None:
            path = self.folder / "recordings" / "frames" / f"{serial}.h5"
            path.parent.mkdir(parents=True, exist_ok=True)
            f = self._frames[serial] = h5py.File(path, "w")
            h, w = depth.shape
            f.create_dataset("rgb", shape=(0, h, w, 3), maxshape=(None, h, w, 3), dtype=np.uint8, chunks=(1, h, w, 3), compression="gzip", compression_opts=1)
            f.create_dataset("depth", shape=(0, h, w), maxshape=(None, h, w), dtype=np.float16, chunks=(1, h, w), compression="gzip", compression_opts=1)
        for key, value in (("rgb", rgb), ("depth", depth.astype(np.float16))):
            ds = f[key]
            ds.resize(ds.shape[0] + 1, axis=0)
            ds[-1] = value

    def _write_chunk(self, T: np.ndarray, g: np.ndarray, chunk_id: int, obs_tick: int, inference_s: float) -> None:
        self._append("policy/chunks/T_base_flange", T)
        self._append("policy/chunks/gripper", g)
        self._append("policy/chunks/chunk_id", chunk_id, np.int64)
        self._append("policy/chunks/obs_tick", obs_tick, np.int64)
        self._append("policy/chunks/inference_s", inference_s)


def read_rollout(folder: str | Path) -> Mapping[str, np.ndarray]:
    """Every dataset of a recorded ``trajectory.h5`` as arrays, keyed by path (for scoring and tests)."""
    import h5py

    out: dict[str, np.ndarray] = {}
    with h5py.File(Path(folder) / "trajectory.h5", "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out
