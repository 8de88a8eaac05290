"""Raw episodes in DROID's layout: the format, a crash-safe writer, recovery and listing.

Collection (``teleop``) and rollout recording (``fp3.runner``) write through this module; it lives in
``robot`` so that ``teleop`` needs nothing of the policy package. The reader, which also takes DROID's SVO
and MP4 recordings, is :class:`fp3.data.raw.RawEpisode`.

Layout (DROID's, reference/droid-stack.md 5.1)::

    <root>/{success|failure}/<YYYY-MM-DD>/<asctime, spaces -> '_' (DROID's name)>/
        trajectory.h5                    DROID's keys (below), one row per control step
        metadata_<uuid>.json             DROID's post-processing record (read when present)
        recordings/RGBD/<serial>.h5      ours: rgb (T, H, W, 3) uint8, depth (T, H, W) float32 (attribute
                                         units = "m"), timestamp_ns (T,)
        recordings/SVO/<serial>.svo      when a real ZED recorded (DROID's; read through pyzed)
        recordings/MP4/<serial>.mp4, <serial>-stereo.mp4, recordings/Depth/<serial>/<i>.png   DROID's release

The reader (:mod:`fp3.data.raw`) takes frames from any of these (:mod:`fp3.data.frames`).

Keys written in ``trajectory.h5`` (DROID's, as its ``FrankaRobot.create_action_dict`` and ``RobotEnv`` make
them, less the torque and timing keys this setup does not measure): ``action/{cartesian_position (6),
cartesian_velocity (6), joint_position (7), joint_velocity (7), gripper_position, gripper_velocity,
gripper_delta}`` (the velocities and joint targets derived from the absolute target as DROID derives them:
:func:`droid_action_rows`), ``observation/robot_state/{cartesian_position (6), gripper_position, joint_positions
(7), joint_velocities (7)}``, ``observation/camera_extrinsics/<serial>_left (6)`` (T_base_cam as xyz + scipy
extrinsic Euler "xyz"; the wrist camera also ``<serial>_left_gripper_offset``, T_flange_cam) and, for a stereo
camera, ``<serial>_right`` (+ ``_right_gripper_offset``), ``observation/camera_intrinsics/<serial>_{left,right}
(3, 3)``, ``observation/camera_type/<serial>`` (0 wrist, 1 exterior), ``observation/controller_info/
{movement_enabled, controller_on, success, failure}``, ``observation/timestamp/{robot_state/
{robot_timestamp_seconds, robot_timestamp_nanos}, cameras/<serial>_{frame_received, estimated_capture} (ms),
cameras/<serial>_timestamp_ns, control/{step_start, step_end} (ms), skip_action}``; file attributes ``user,
building, scene_id`` (DROID's integer, :func:`droid_scene_id`; omitted when there is no scene), ``fp3_scene_name``
(the scene's name as the plan gives it), ``current_task, time, robot_serial_number, version_number, success,
failure``.

The cameras are the writer's ``cameras``; a camera whose ``CameraSpec`` has no baseline takes its first
frame's ``baseline`` when the frame has one (the twin's ``SimFrame``), and a frame's ``companions`` (the twin's
DROID rig: its second exterior camera rides on the third-person frame) are recorded as more exterior cameras
(``exterior_2``), both decided at the first step.

Crash safety: an episode is written under ``<root>/.incomplete/<name>/``; every step is written to SWMR HDF5
files and flushed (frames first, then trajectory.h5, then a step counter), so a killed writer leaves files that
open read-only and hold every step counted before the kill. By default the writes happen in a background thread
(``add_step`` copies the step and returns; ``flush()`` waits), so a kill loses at most the queued steps. ``close(success=...)`` writes the final attributes and renames the
folder into ``success/`` or ``failure/``; nothing in ``.incomplete`` is ever listed as an episode.
:func:`recover_episode` turns an interrupted folder into a finished (by default ``failure/``) episode holding
its complete steps.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import logging
import os
import queue
import re
import shutil
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from robot.errors import EpisodeFormatError, EpisodeStateError

if TYPE_CHECKING:
    from robot.types import CameraFrame

log = logging.getLogger(__name__)

TRAJECTORY_FILE = "trajectory.h5"
RGBD_DIR = Path("recordings") / "RGBD"
SVO_DIR = Path("recordings") / "SVO"
INCOMPLETE_DIR = ".incomplete"
#: DROID's observation/camera_type codes
CAMERA_TYPE_WRIST = 0
CAMERA_TYPE_EXTERIOR = 1
ROLE_TO_CAMERA_TYPE = {"wrist": CAMERA_TYPE_WRIST, "third_person": CAMERA_TYPE_EXTERIOR}
#: more exterior cameras (DROID's rig has two) take roles ``exterior_2``, ``exterior_3``, ...
EXTRA_EXTERIOR_PREFIX = "exterior_"
#: DROID's ``RobotIKSolver`` limits (droid/robot_ik/robot_ik_solver.py): one control step moves at most this
#: far; its velocities are deltas divided by them
DROID_MAX_LIN_DELTA = 0.075
DROID_MAX_ROT_DELTA = 0.15
DROID_MAX_JOINT_DELTA = 0.2
DROID_MAX_GRIPPER_DELTA = 0.25


def camera_type_of(role: str) -> int:
    """DROID's ``camera_type`` code of a role (0 wrist, 1 exterior)."""
    if role in ROLE_TO_CAMERA_TYPE:
        return ROLE_TO_CAMERA_TYPE[role]
    if role.startswith(EXTRA_EXTERIOR_PREFIX) and role[len(EXTRA_EXTERIOR_PREFIX) :].isdigit():
        return CAMERA_TYPE_EXTERIOR
    raise ValueError(f"unknown camera role {role!r} (wrist, third_person, {EXTRA_EXTERIOR_PREFIX}<n>)")


WRITER_VERSION = "fp3-raw-1"
#: DROID draws a scene id as ``np.random.randint(0, 1e10)`` (droid/user_interface/misc.py ``generate_scene_id``)
DROID_SCENE_ID_RANGE = 10**10
#: the attribute holding a scene's name (DROID's ``scene_id`` holds its integer)
SCENE_NAME_ATTR = "fp3_scene_name"
_INT64_MAX = 2**63 - 1


def droid_scene_id(name: str) -> int:
    """The integer written as DROID's ``scene_id`` for the scene ``name``.

    DROID's ``parse_trajectory`` (droid/postprocessing/schema.py ``get_scene_id``) runs ``int(scene_id)`` and
    does not catch the ``ValueError`` of a name. A name of ASCII digits is its own number (``"0042"`` -> 42);
    any other name maps to the first 8 bytes of its UTF-8 SHA-256, big-endian, modulo 10**10 (DROID's range):
    it depends on the name alone, so it stays the same across plan edits, sessions and machines.
    """
    s = str(name).strip()
    if not s:
        raise ValueError("a scene name must not be empty")
    if re.fullmatch(r"[0-9]+", s) and int(s) <= _INT64_MAX:
        return int(s)
    return int.from_bytes(hashlib.sha256(s.encode("utf-8")).digest()[:8], "big") % DROID_SCENE_ID_RANGE


def scene_name(attrs: Mapping[str, Any]) -> str:
    """An episode's scene name from its ``trajectory.h5`` attributes: ``fp3_scene_name`` when present (our
    writer), else ``scene_id`` as text (older episodes of ours held the name there; DROID's hold its integer);
    ``""`` when neither is there."""
    for key in (SCENE_NAME_ATTR, "scene_id"):
        v = attrs.get(key)
        if v is None:
            continue
        v = v.decode() if isinstance(v, bytes) else v
        text = str(v.item() if isinstance(v, np.generic) else v).strip()
        if text:
            return text
    return ""


def pose_to_droid6(T: npt.ArrayLike) -> np.ndarray:
    """A 4x4 pose as DROID's 6-vector: xyz (m) + scipy extrinsic Euler "xyz" (rad)."""
    from robot.geometry import cartesian_position_from_pose

    return cartesian_position_from_pose(np.asarray(T, dtype=np.float64))


def droid6_to_pose(v: npt.ArrayLike) -> np.ndarray:
    """DROID's 6-vector(s) (..., 6) as 4x4 pose(s) (..., 4, 4); the inverse of :func:`pose_to_droid6`."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(v, dtype=np.float64)
    flat = a.reshape(-1, 6)
    T = np.tile(np.eye(4), (flat.shape[0], 1, 1))
    T[:, :3, :3] = Rotation.from_euler("xyz", flat[:, 3:6]).as_matrix()
    T[:, :3, 3] = flat[:, :3]
    return T.reshape(*a.shape[:-1], 4, 4)


@dataclasses.dataclass(frozen=True)
class EpisodeMetadata:
    """What the collection GUI knows about an episode (DROID's h5 attributes).

    Attributes:
        current_task: the language instruction (DROID's ``current_task``).
        scene_id: the scene's name (a plan's ``scene_id``, e.g. ``kitchen_counter``, or DROID's integer as
            text); written as the attribute ``fp3_scene_name`` and, as DROID's integer ``scene_id``, through
            :func:`droid_scene_id`.
        user: operator name.
        building: lab / building name.
        robot_serial_number: e.g. ``panda-<SN>`` or ``sim``.
        extra: more attributes (strings or numbers), written as they are.
    """

    current_task: str = ""
    scene_id: str = ""
    user: str = ""
    building: str = ""
    robot_serial_number: str = ""
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A camera in an episode: its serial, role (``wrist``, ``third_person``, or ``exterior_<n>`` for more
    exterior cameras) and, for a stereo camera, the baseline (m) of its rectified pair (ZED 2: 0.12, ZED mini:
    0.063); with a baseline the writer also records DROID's ``_right`` extrinsics and intrinsics."""

    serial: str
    role: str
    baseline: float | None = None


def _episode_name(now: float) -> str:
    """DROID's folder name and ``time`` attribute: ``time.asctime().replace(" ", "_")``
    (droid/user_interface/data_collector.py), e.g. ``Thu_Feb__6_16:27:00_2023`` (asctime pads the day with a space)."""
    return time.asctime(time.localtime(now)).replace(" ", "_")


#: the Panda's modified (Craig) Denavit-Hartenberg parameters (a_{i-1}, d_i, alpha_{i-1}) from Franka's
#: "Robot and interface specifications"; the flange is 0.107 m along joint 7's z. The same arm as the twin's
#: MJCF (tests/test_raw_episode.py checks FK and Jacobian against robot.kinematics), without importing torch
#: into every recording process.
_PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
)
_PANDA_FLANGE = 0.107


def panda_fk_jacobian(q: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(``T_base_flange`` (4, 4), the flange's geometric Jacobian (6, 7) in the base frame, rows [v; w]) of the
    Panda at joint positions ``q`` (7,) rad."""
    q = np.asarray(q, dtype=np.float64).reshape(7)
    T = np.eye(4)
    origins, axes = [], []
    for (a, d, alpha), qi in zip(_PANDA_DH, q):
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(qi), np.sin(qi)
        T = T @ np.array(
            [
                [ct, -st, 0.0, a],
                [st * ca, ct * ca, -sa, -d * sa],
                [st * sa, ct * sa, ca, d * ca],
                [0, 0, 0, 1.0],
            ]
        )
        origins.append(T[:3, 3].copy())
        axes.append(T[:3, 2].copy())
    F = np.eye(4)
    F[2, 3] = _PANDA_FLANGE
    T = T @ F
    p = T[:3, 3]
    J = np.zeros((6, 7))
    for i in range(7):
        J[:3, i] = np.cross(axes[i], p - origins[i])
        J[3:, i] = axes[i]
    return T, J


def droid_action_rows(rows: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """DROID's derived action keys from an absolute target, as ``FrankaRobot.create_action_dict`` makes them
    for its ``cartesian_position`` action space (droid/franka/robot.py): ``cartesian_velocity`` (the pose
    difference over DROID's per-step limits), ``joint_velocity`` and ``joint_position`` (one damped
    least-squares step of the Panda's Jacobian towards the target, DROID's velocity IK, clipped to its joint
    step), ``gripper_velocity`` and DROID's ``gripper_delta`` (the same number, DROID's name in position mode).
    Keys already in ``rows`` (given by the caller) are not returned."""
    from scipy.spatial.transform import Rotation

    target = np.asarray(rows["action/cartesian_position"], np.float64)
    current = np.asarray(rows["observation/robot_state/cartesian_position"], np.float64)
    q = np.asarray(rows["observation/robot_state/joint_positions"], np.float64)
    R_t, R_c = Rotation.from_euler("xyz", target[3:6]), Rotation.from_euler("xyz", current[3:6])
    lin = target[:3] - current[:3]
    rot_euler = (R_t * R_c.inv()).as_euler("xyz")  # DROID's angle_diff
    cart_vel = np.r_[lin / DROID_MAX_LIN_DELTA, rot_euler / DROID_MAX_ROT_DELTA]
    # DROID's IK sees the step clipped to one step's reach (cartesian_velocity_to_delta)
    lin_step = lin * min(1.0, DROID_MAX_LIN_DELTA / max(np.linalg.norm(lin), 1e-12))
    rotvec = (R_t * R_c.inv()).as_rotvec()
    rot_step = rotvec * min(1.0, DROID_MAX_ROT_DELTA / max(np.linalg.norm(rotvec), 1e-12))
    J = panda_fk_jacobian(q)[1]
    # damping as robot.kinematics.IKConfig's default (0.05): robust near singularities
    dq = J.T @ np.linalg.solve(J @ J.T + 0.05**2 * np.eye(6), np.r_[lin_step, rot_step])
    dq = dq * min(1.0, DROID_MAX_JOINT_DELTA / max(float(np.abs(dq).max()), 1e-12))
    grip_vel = (
        float(rows["action/gripper_position"]) - float(rows["observation/robot_state/gripper_position"])
    ) / (DROID_MAX_GRIPPER_DELTA)
    out = {
        "action/cartesian_velocity": cart_vel,
        "action/joint_velocity": dq / DROID_MAX_JOINT_DELTA,
        "action/joint_position": q + dq,
        "action/gripper_velocity": np.float64(grip_vel),
        "action/gripper_delta": np.float64(grip_vel),
    }
    return {k: v for k, v in out.items() if k not in rows}


STEPS_KEY = "fp3/steps_written"
_INITIAL_ROWS = 64


class _Appender:
    """Datasets in one SWMR HDF5 file, allocated ahead (doubling) so that a step writes rows without resizing.

    Rows past the last written one are unused until :func:`_trim_file` cuts them at close or recovery.
    """

    def __init__(self, path: Path, *, compression: str | None) -> None:
        import h5py

        self.path = path
        self.file = h5py.File(path, "w", libver="latest")
        self.compression = compression
        self.datasets: dict[str, Any] = {}
        self.capacity = _INITIAL_ROWS

    def create(self, key: str, example: np.ndarray, *, compress: bool = False) -> None:
        ex = np.asarray(example)
        chunk_rows = 1 if ex.size > 4096 else 64
        self.datasets[key] = self.file.create_dataset(
            key,
            shape=(self.capacity, *ex.shape),
            maxshape=(None, *ex.shape),
            dtype=ex.dtype,
            chunks=(chunk_rows, *ex.shape),
            compression=self.compression if compress else None,
        )

    def start_swmr(self) -> None:
        self.file.swmr_mode = True

    def write_row(self, row: int, values: Mapping[str, np.ndarray]) -> None:
        if row >= self.capacity:
            self.capacity *= 2
            for ds in self.datasets.values():
                ds.resize(self.capacity, axis=0)
        for key, value in values.items():
            self.datasets[key][row] = value
        self.file.flush()

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()


def _trim_file(path: Path, n: int) -> None:
    """Cut every per-step dataset of a closed writer file to its first ``n`` rows (drops the step counter)."""
    import h5py

    with h5py.File(path, "a") as f:
        if STEPS_KEY in f:
            del f[STEPS_KEY]
            if "fp3" in f and len(f["fp3"]) == 0:
                del f["fp3"]
        f.visititems(
            lambda name, obj: (
                obj.resize(n, axis=0) if isinstance(obj, h5py.Dataset) and obj.shape[0] != n else None
            )
        )


def droid_camera_stamps_ms(frame: CameraFrame) -> tuple[int, int]:
    """(``frame_received``, ``estimated_capture``) in ms, as DROID's ZED reader writes them.

    A real ZED frame (:class:`robot.zed.ZedFrame`) carries the SDK's IMAGE timestamp: ``frame_received`` is
    that number in ms (``get_timestamp(IMAGE).get_milliseconds()``), the one the SVO recorded meanwhile holds
    for the frame, so DROID's ``SVOReader`` and our ``fp3 convert --frames svo`` find the step's frame in it;
    ``estimated_capture`` is it less the driver's capture latency. A frame without an SDK stamp (the twin, a
    fake) has both equal to its own ``timestamp_ns`` in ms."""
    sdk_ns = int(getattr(frame, "sdk_timestamp_ns", 0) or 0)
    if sdk_ns <= 0:
        own = int(frame.timestamp_ns) // 1_000_000
        return own, own
    latency_ns = max(0, int(getattr(frame, "received_ns", 0) or 0) - int(frame.timestamp_ns))
    received = sdk_ns // 1_000_000
    return received, (sdk_ns - latency_ns) // 1_000_000


class RawEpisodeWriter:
    """Records one episode in DROID's layout, crash-safe (see the module docstring).

    Use::

        with RawEpisodeWriter(root, metadata=EpisodeMetadata(current_task="put the ball in the cup"),
                              cameras=[CameraSpec("tp0", "third_person"), CameraSpec("wr0", "wrist")]) as w:
            for ...:
                w.add_step(observation=obs, action=action)
            w.close(success=True)

    Leaving the ``with`` block without ``close`` or ``discard`` (an exception) leaves the episode in
    ``<root>/.incomplete`` for :func:`recover_episode`.

    Args:
        root: the data folder holding ``success/`` and ``failure/``.
        metadata: DROID's episode attributes.
        cameras: the cameras to record; frames of other roles are refused.
        compression: HDF5 filter for the frames (``None``, the default, stores them raw: about 0.8 MB a step
            for two 320x180 cameras; ``"lzf"`` halves typical images but costs CPU at 15 Hz).
        background: write in a background thread, so ``add_step`` only copies the step and returns; steps are
            written and flushed in order, and at most ``max_queue`` steps wait (then ``add_step`` blocks). False
            writes and flushes inside ``add_step``.
        max_queue: steps that may wait for the background thread (30 = 2 s at 15 Hz): what a kill can lose.
        now: the episode's start time (seconds since the epoch; default: now). Names the folder.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        metadata: EpisodeMetadata,
        cameras: list[CameraSpec],
        compression: str | None = None,
        background: bool = True,
        max_queue: int = 30,
        now: float | None = None,
    ) -> None:
        roles = [c.role for c in cameras]
        try:
            for r in roles:
                camera_type_of(r)
        except ValueError as e:
            raise ValueError(f"cameras {roles}: {e}") from e
        if len(set(roles)) != len(roles):
            raise ValueError(f"cameras need distinct roles, got {roles}")
        for c in cameras:
            if c.baseline is not None and not (np.isfinite(c.baseline) and c.baseline > 0):
                raise ValueError(f"camera {c.serial}: a stereo baseline must be a positive number of metres")
        self.root = Path(root)
        self.metadata = metadata
        self.cameras = list(cameras)
        self._by_role = {c.role: c for c in cameras}
        self.started = time.time() if now is None else now
        base = self.root / INCOMPLETE_DIR
        base.mkdir(parents=True, exist_ok=True)
        # a name taken (two episodes started within one second) moves on by a second, not by a suffix: DROID's
        # parse_timestamp accepts only the asctime itself, and raises on anything else
        k = 0
        while True:
            path = base / _episode_name(self.started + k)
            if not path.exists() and not any(
                (self.root / s / self._date() / path.name).exists() for s in ("success", "failure")
            ):
                break
            k += 1
        path.mkdir(parents=True)
        (path / RGBD_DIR).mkdir(parents=True)
        self.path = path
        self.compression = compression
        self.n_steps = 0
        self._state = "open"
        self._traj = _Appender(path / TRAJECTORY_FILE, compression=None)
        self._frames = {
            c.serial: _Appender(path / RGBD_DIR / f"{c.serial}.h5", compression=compression) for c in cameras
        }
        self._write_start_attrs()
        self._keys: set[str] | None = None
        self._error: BaseException | None = None
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if background:
            self._queue = queue.Queue(maxsize=max(1, max_queue))
            self._thread = threading.Thread(
                target=self._drain, name=f"episode-writer {path.name}", daemon=True
            )
            self._thread.start()

    @classmethod
    def for_env(
        cls, root: str | os.PathLike, env, *, metadata: EpisodeMetadata, **kwargs: Any
    ) -> RawEpisodeWriter:
        """A writer recording every camera of a ``robot.RobotEnv`` (serials and roles from its cameras)."""
        cams = [
            CameraSpec(serial=str(c.serial), role=c.role.value, baseline=getattr(c, "baseline", None))
            for c in env.cameras
        ]
        return cls(root, metadata=metadata, cameras=cams, **kwargs)

    def _date(self) -> str:
        return datetime.date.fromtimestamp(self.started).isoformat()

    def _write_start_attrs(self) -> None:
        # attributes cannot change once SWMR starts, so the final ones (success/failure) are written at close
        a = self._traj.file.attrs
        md = self.metadata
        for key in ("current_task", "user", "building", "robot_serial_number"):
            a[key] = str(getattr(md, key))
        scene = str(md.scene_id).strip()
        if scene:
            # DROID's schema runs int(attrs["scene_id"]) outside its error handling: a name would crash it, so the
            # attribute holds DROID's integer (an int64, as DROID's writer stores its random id) and the name
            # its own attribute; without a scene neither is written (DROID then reads -1)
            a["scene_id"] = np.int64(droid_scene_id(scene))
            a[SCENE_NAME_ATTR] = scene
        a["time"] = self.path.name  # DROID's: the folder name (data_collector.py info["time"])
        a["version_number"] = "1.3"
        a["fp3_writer"] = WRITER_VERSION
        a["fp3_camera_roles"] = json.dumps({c.serial: c.role for c in self.cameras})
        for key, value in md.extra.items():
            a[key] = value
        for c in self.cameras:
            self._frames[c.serial].file.attrs["serial"] = c.serial
            self._frames[c.serial].file.attrs["role"] = c.role

    def svo_path(self, serial: str) -> Path:
        """Where a real ZED driver should record this episode's SVO for ``serial``."""
        p = self.path / SVO_DIR
        p.mkdir(parents=True, exist_ok=True)
        return p / f"{serial}.svo"

    def _require_open(self) -> None:
        if self._state != "open":
            raise EpisodeStateError(f"episode {self.path} is already {self._state}")
        if self._error is not None:
            raise EpisodeStateError(
                f"episode {self.path}: writing a step failed: {self._error!r}"
            ) from self._error

    def add_step(
        self,
        *,
        observation,
        action,
        movement_enabled: bool = True,
        step_start_ns: int | None = None,
        extra: Mapping[str, npt.ArrayLike] | None = None,
    ) -> int:
        """Append one control step and flush it; returns the step index.

        Args:
            observation: a ``robot.Observation`` (robot state, a frame per role, ``T_base_cam`` per role).
            action: the ``robot.Action`` sent at this step (absolute flange target + gripper position).
            movement_enabled: DROID's ``controller_info/movement_enabled`` (False: the operator was not moving
                the robot; the converter drops such steps as FP3 does).
            step_start_ns: wall-clock start of the step (``time.time_ns()``), for DROID's control timestamps.
            extra: more per-step arrays, by their full key (e.g. ``{"action/cartesian_velocity": v}``); shapes
                must stay the same across steps.
        """
        self._require_open()
        state = observation.robot
        frames = {getattr(r, "value", r): f for r, f in observation.frames.items()}
        poses = {getattr(r, "value", r): T for r, T in observation.T_base_cam.items()}
        # cameras recorded beside another (the twin's DROID rig: its second exterior camera rides on the
        # third-person frame, so that no env, policy or viewer sees a third camera)
        for frame in list(frames.values()):
            for c in getattr(frame, "companions", ()) or ():
                frames[c.role], poses[c.role] = c.frame, c.T_base_cam
        if self.n_steps == 0:
            self._adopt_first_frames(frames)
        rows: dict[str, np.ndarray] = {}
        rows["action/cartesian_position"] = pose_to_droid6(action.T_base_flange)
        rows["action/gripper_position"] = np.float64(action.gripper_position)
        rows["observation/robot_state/cartesian_position"] = pose_to_droid6(state.T_base_flange)
        rows["observation/robot_state/gripper_position"] = np.float64(state.gripper_position)
        # copies throughout: the background thread writes later, and drivers may reuse their buffers
        rows["observation/robot_state/joint_positions"] = np.array(state.joint_positions, np.float64)
        rows["observation/robot_state/joint_velocities"] = np.array(state.joint_velocities, np.float64)
        rows["observation/timestamp/robot_state/robot_timestamp_seconds"] = np.int64(
            state.timestamp_ns // 1_000_000_000
        )
        rows["observation/timestamp/robot_state/robot_timestamp_nanos"] = np.int64(
            state.timestamp_ns % 1_000_000_000
        )
        rows["observation/controller_info/movement_enabled"] = np.bool_(movement_enabled)
        rows["observation/timestamp/skip_action"] = np.bool_(not movement_enabled)
        rows["observation/controller_info/controller_on"] = np.bool_(True)
        rows["observation/controller_info/success"] = np.bool_(False)
        rows["observation/controller_info/failure"] = np.bool_(False)
        start = time.time_ns() if step_start_ns is None else int(step_start_ns)
        rows["observation/timestamp/control/step_start"] = np.int64(start // 1_000_000)
        frames_rows: dict[str, dict[str, np.ndarray]] = {}
        if set(frames) != set(self._by_role):
            raise ValueError(
                f"step {self.n_steps}: frames for roles {sorted(frames)}, episode records {sorted(self._by_role)}"
            )
        T_inv_flange = np.linalg.inv(np.asarray(state.T_base_flange, np.float64))
        for role, cam in self._by_role.items():
            frame = frames[role]
            if role not in poses:
                raise ValueError(f"step {self.n_steps}: no T_base_cam for the {role} camera")
            s = cam.serial
            rows[f"observation/camera_extrinsics/{s}_left"] = pose_to_droid6(poses[role])
            if role == "wrist":
                rows[f"observation/camera_extrinsics/{s}_left_gripper_offset"] = pose_to_droid6(
                    T_inv_flange @ poses[role]
                )
            rows[f"observation/camera_intrinsics/{s}_left"] = np.array(frame.K, np.float64)
            if cam.baseline is not None:
                # a rectified pair: the right eye sits on the left's x axis and shares its K
                T_left_right = np.eye(4)
                T_left_right[0, 3] = cam.baseline
                T_right = np.asarray(poses[role], np.float64) @ T_left_right
                rows[f"observation/camera_extrinsics/{s}_right"] = pose_to_droid6(T_right)
                if role == "wrist":
                    rows[f"observation/camera_extrinsics/{s}_right_gripper_offset"] = pose_to_droid6(
                        T_inv_flange @ T_right
                    )
                rows[f"observation/camera_intrinsics/{s}_right"] = np.array(frame.K, np.float64)
            rows[f"observation/camera_type/{s}"] = np.int64(camera_type_of(role))
            received_ms, capture_ms = droid_camera_stamps_ms(frame)
            rows[f"observation/timestamp/cameras/{s}_frame_received"] = np.int64(received_ms)
            rows[f"observation/timestamp/cameras/{s}_estimated_capture"] = np.int64(capture_ms)
            rows[f"observation/timestamp/cameras/{s}_timestamp_ns"] = np.int64(frame.timestamp_ns)
            frames_rows[s] = {
                "rgb": np.array(frame.rgb, np.uint8),
                "depth": np.array(frame.depth, np.float32),
                "timestamp_ns": np.int64(frame.timestamp_ns),
            }
        for key, value in (extra or {}).items():
            rows[key] = np.array(value)
        rows["observation/timestamp/control/step_end"] = np.int64(time.time_ns() // 1_000_000)
        if self._keys is None:
            self._keys = set(rows)
        elif self._keys != set(rows):
            raise ValueError(
                f"step {self.n_steps}: keys differ from the first step's: {sorted(self._keys ^ set(rows))}"
            )
        index = self.n_steps
        self.n_steps += 1
        if self._queue is None:
            self._write_step(index, rows, frames_rows)
        else:
            self._queue.put((index, rows, frames_rows))
        return index

    def _adopt_first_frames(self, frames: Mapping[str, Any]) -> None:
        """At the first step (before anything is written): a camera without a baseline takes its frame's
        (``SimFrame.baseline``: the ZED the twin's camera stands in for), so that DROID's ``_right`` keys are
        written; a companion camera (a role the writer was not given, ``exterior_<n>``) is added to the
        episode. The set of cameras and keys is fixed from then on."""
        for role, frame in frames.items():
            baseline = getattr(frame, "baseline", None)
            spec = self._by_role.get(role)
            if spec is None:
                rest = str(role)[len(EXTRA_EXTERIOR_PREFIX) :]
                if not (str(role).startswith(EXTRA_EXTERIOR_PREFIX) and rest.isdigit()):
                    continue  # a frame of a role not recorded: the check in add_step names it
                spec = CameraSpec(serial=str(frame.serial), role=str(role), baseline=baseline)
                if any(c.serial == spec.serial for c in self.cameras):
                    raise ValueError(f"camera {spec.serial} ({role}) is recorded twice")
                self._frames[spec.serial] = _Appender(
                    self.path / RGBD_DIR / f"{spec.serial}.h5", compression=self.compression
                )
                self._frames[spec.serial].file.attrs["serial"] = spec.serial
                self._frames[spec.serial].file.attrs["role"] = spec.role
            elif spec.baseline is None and baseline is not None:
                if not (np.isfinite(baseline) and baseline > 0):
                    raise ValueError(
                        f"camera {spec.serial}: a stereo baseline must be a positive number of metres"
                    )
                spec = dataclasses.replace(spec, baseline=float(baseline))
            else:
                continue
            self._by_role[role] = spec
            self.cameras = [c for c in self.cameras if c.role != role] + [spec]
        self._traj.file.attrs["fp3_camera_roles"] = json.dumps({c.serial: c.role for c in self.cameras})

    def _write_step(
        self, index: int, rows: dict[str, np.ndarray], frames_rows: dict[str, dict[str, np.ndarray]]
    ) -> None:
        rows = {**droid_action_rows(rows), **rows}
        if index == 0:
            sizes = {}
            for serial, fr in frames_rows.items():
                app = self._frames[serial]
                for key, value in fr.items():
                    app.create(key, value, compress=key != "timestamp_ns")
                app.datasets["depth"].attrs["units"] = "m"
                app.file.attrs["intrinsics_resolution"] = [fr["rgb"].shape[1], fr["rgb"].shape[0]]
                sizes[serial] = [int(fr["rgb"].shape[1]), int(fr["rgb"].shape[0])]
                app.start_swmr()
            self._traj.file.attrs["fp3_intrinsics_resolution"] = json.dumps(sizes)
            for key, value in rows.items():
                self._traj.create(key, value)
            self._traj.create(STEPS_KEY, np.zeros((), np.int64))
            self._traj.datasets[STEPS_KEY].resize(1, axis=0)
            self._traj.start_swmr()
        # frames first, then the trajectory row, then the step counter, each flushed: the counter never counts a
        # step whose data is not on disk
        for serial, fr in frames_rows.items():
            self._frames[serial].write_row(index, fr)
        counter = self._traj.datasets.pop(STEPS_KEY)
        self._traj.write_row(index, rows)
        self._traj.datasets[STEPS_KEY] = counter
        counter[0] = index + 1
        self._traj.file.flush()

    def _drain(self) -> None:
        assert self._queue is not None
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    self._write_step(*item)
            except BaseException as e:  # noqa: BLE001 - surfaced by the next add_step / flush / close
                self._error = e
                log.error(
                    "episode %s: writing step %s failed: %r", self.path.name, item[0] if item else "?", e
                )
            finally:
                self._queue.task_done()

    def flush(self) -> None:
        """Wait until every step added so far is written and flushed to disk."""
        if self._queue is not None:
            self._queue.join()
        if self._error is not None:
            raise EpisodeStateError(
                f"episode {self.path}: writing a step failed: {self._error!r}"
            ) from self._error

    def _stop_thread(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            assert self._queue is not None
            self._queue.put(None)
            self._thread.join()

    def _close_files(self) -> None:
        self._stop_thread()
        for app in [self._traj, *self._frames.values()]:
            app.close()

    def close(self, *, success: bool) -> Path:
        """Finish the episode: final attributes, then move it into ``success/`` or ``failure/``; returns its path."""
        self._require_open()
        self.flush()
        self._close_files()
        for f in [
            self.path / TRAJECTORY_FILE,
            *(self.path / RGBD_DIR / f"{c.serial}.h5" for c in self.cameras),
        ]:
            _trim_file(f, self.n_steps)
        _finalize_attrs(self.path / TRAJECTORY_FILE, success=success)
        dest = _move_to(self.path, self.root / ("success" if success else "failure") / self._date())
        self._state = "closed"
        self.path = dest
        return dest

    def discard(self) -> None:
        """Throw the episode away (nothing is kept)."""
        if self._state != "open":
            raise EpisodeStateError(f"episode {self.path} is already {self._state}")
        self._close_files()
        shutil.rmtree(self.path, ignore_errors=True)
        self._state = "discarded"

    def __enter__(self) -> RawEpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._state == "open":
            # leave it recoverable in .incomplete; never a finished episode
            self._close_files()
            self._state = "abandoned"
            log.warning(
                "episode %s left unfinished in %s (recover with robot.episode.recover_episode)",
                self.path.name,
                self.path.parent,
            )


def _finalize_attrs(path: Path, *, success: bool, extra: Mapping[str, Any] | None = None) -> None:
    import h5py

    with h5py.File(path, "a") as f:
        f.attrs["success"] = bool(success)
        f.attrs["failure"] = not success
        for key, value in (extra or {}).items():
            f.attrs[key] = value
        n = (
            f["observation/controller_info/success"].shape[0]
            if "observation/controller_info/success" in f
            else 0
        )
        if n:
            # DROID marks the outcome on the last step too
            f["observation/controller_info/success"][n - 1] = bool(success)
            f["observation/controller_info/failure"][n - 1] = not success


def _move_to(src: Path, dest_parent: Path) -> Path:
    dest_parent.mkdir(parents=True, exist_ok=True)
    dest = dest_parent / src.name
    k = 1
    while dest.exists():
        dest = dest_parent / f"{src.name}_{k}"
        k += 1
    os.replace(src, dest)  # atomic on one filesystem: the episode appears whole or not at all
    return dest


def incomplete_episodes(root: str | os.PathLike) -> list[Path]:
    """Interrupted recordings under ``<root>/.incomplete`` (never listed as episodes)."""
    base = Path(root) / INCOMPLETE_DIR
    return sorted(p for p in base.iterdir() if p.is_dir()) if base.is_dir() else []


def _copy_rows(src_path: Path, dst_path: Path, n: int) -> None:
    """Copy the first ``n`` rows of every dataset and all attributes from a (possibly crashed) SWMR file."""
    import h5py

    with h5py.File(src_path, "r", swmr=True) as src, h5py.File(dst_path, "w") as dst:
        for k, v in src.attrs.items():
            dst.attrs[k] = v

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset) and name != STEPS_KEY:
                if n == 0 or obj.chunks is None:
                    dst.create_dataset(
                        name,
                        shape=(n, *obj.shape[1:]),
                        maxshape=(None, *obj.shape[1:]),
                        dtype=obj.dtype,
                        chunks=obj.chunks or True,
                    )
                else:
                    chunks = (min(obj.chunks[0], n), *obj.chunks[1:])
                    dst.create_dataset(name, data=obj[:n], chunks=chunks, compression=obj.compression)

        src.visititems(visit)


def _dataset_lengths(path: Path) -> list[int]:
    import h5py

    out: list[int] = []
    with h5py.File(path, "r", swmr=True) as f:
        f.visititems(
            lambda name, obj: (
                out.append(obj.shape[0]) if isinstance(obj, h5py.Dataset) and name != STEPS_KEY else None
            )
        )
    return out


def _steps_written(path: Path) -> int | None:
    import h5py

    with h5py.File(path, "r", swmr=True) as f:
        return int(f[STEPS_KEY][0]) if STEPS_KEY in f else None


def recover_episode(path: str | os.PathLike, *, success: bool = False) -> tuple[Path, int]:
    """Turn an interrupted recording (a folder in ``.incomplete``) into a finished episode.

    Keeps the steps that were completely flushed (every dataset in every file has them), rewrites the files
    cleanly, marks the attribute ``fp3_recovered``, and moves the folder to ``failure/`` (or ``success/``).
    Returns (the new path, the number of steps kept). Raises :class:`EpisodeFormatError` when the files cannot
    be read at all.
    """
    src = Path(path)
    files = [src / TRAJECTORY_FILE, *sorted((src / RGBD_DIR).glob("*.h5"))]
    try:
        lengths = [n for f in files for n in _dataset_lengths(f)]
        counted = _steps_written(src / TRAJECTORY_FILE)
    except (OSError, KeyError) as e:
        raise EpisodeFormatError(f"{src}: cannot read the interrupted recording: {e}") from e
    # the counter is written after each step's data; rows past it were allocated ahead, never written
    n = min([*lengths, counted if counted is not None else 0]) if lengths else 0
    for f in files:
        tmp = f.with_suffix(".recovered.h5")
        _copy_rows(f, tmp, n)
        os.replace(tmp, f)
    _finalize_attrs(src / TRAJECTORY_FILE, success=success, extra={"fp3_recovered": True})
    import h5py

    with h5py.File(src / TRAJECTORY_FILE, "r") as f:
        t = str(f.attrs.get("time", ""))
    # DROID's form (the folder name, "_" for spaces) and the asctime our writer wrote before
    date = datetime.date.today().isoformat()
    for text in (t.replace("_", " "), t):
        try:
            date = datetime.datetime.strptime(text, "%a %b %d %H:%M:%S %Y").date().isoformat()
            break
        except ValueError:
            continue
    root = src.parent.parent
    dest = _move_to(src, root / ("success" if success else "failure") / date)
    return dest, n


# ----------------------------------------------------------------------------------------------------- reading


def find_episodes(root: str | os.PathLike, *, include_failure: bool = False) -> list[Path]:
    """Episode folders (holding ``trajectory.h5``) under ``root``, sorted; ``.incomplete`` is never included,
    and folders under a ``failure`` directory only when asked."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d != INCOMPLETE_DIR and not d.startswith("."))
        if TRAJECTORY_FILE in filenames:
            p = Path(dirpath)
            if not include_failure and "failure" in p.relative_to(root).parts:
                continue
            out.append(p)
    return sorted(out)
