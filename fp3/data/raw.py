"""Reading raw episodes in DROID's layout, ours and DROID's, with frames from any recording DROID users hold.

The format itself, the crash-safe writer, recovery and listing are :mod:`robot.episode` (collection writes
episodes without the policy package); they are re-exported here so one import serves a reader.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from robot.episode import (
    CAMERA_TYPE_EXTERIOR,
    CAMERA_TYPE_WRIST,
    DROID_MAX_GRIPPER_DELTA,
    DROID_MAX_JOINT_DELTA,
    DROID_MAX_LIN_DELTA,
    DROID_MAX_ROT_DELTA,
    EXTRA_EXTERIOR_PREFIX,
    INCOMPLETE_DIR,
    RGBD_DIR,
    ROLE_TO_CAMERA_TYPE,
    SCENE_NAME_ATTR,
    STEPS_KEY,
    SVO_DIR,
    TRAJECTORY_FILE,
    WRITER_VERSION,
    CameraSpec,
    EpisodeMetadata,
    RawEpisodeWriter,
    camera_type_of,
    droid6_to_pose,
    droid_action_rows,
    droid_scene_id,
    find_episodes,
    incomplete_episodes,
    panda_fk_jacobian,
    pose_to_droid6,
    recover_episode,
    scene_name,
)
from robot.errors import EpisodeFormatError

__all__ = [
    "CAMERA_TYPE_EXTERIOR",
    "CAMERA_TYPE_WRIST",
    "CameraSpec",
    "DROID_BASELINE_TOLERANCE",
    "DROID_MAX_GRIPPER_DELTA",
    "DROID_MAX_JOINT_DELTA",
    "DROID_MAX_LIN_DELTA",
    "DROID_MAX_ROT_DELTA",
    "DROID_STEREO_BASELINES",
    "EXTERIOR_NAMES",
    "EXTRA_EXTERIOR_PREFIX",
    "EpisodeFormatError",
    "EpisodeMetadata",
    "INCOMPLETE_DIR",
    "METADATA_GLOB",
    "RGBD_DIR",
    "ROLE_TO_CAMERA_TYPE",
    "RawEpisode",
    "RawEpisodeWriter",
    "RawFrame",
    "SCENE_NAME_ATTR",
    "STEPS_KEY",
    "SVO_DIR",
    "TRAJECTORY_FILE",
    "WRITER_VERSION",
    "camera_type_of",
    "droid6_to_pose",
    "droid_action_rows",
    "droid_scene_id",
    "find_episodes",
    "incomplete_episodes",
    "load_extrinsics_override",
    "panda_fk_jacobian",
    "pose_to_droid6",
    "read_metadata",
    "recover_episode",
    "scene_name",
]


@dataclasses.dataclass(frozen=True)
class RawFrame:
    """One camera frame read back: rgb (H, W, 3) uint8, depth (H, W) float32 m (NaN invalid), K (3, 3) for
    this frame's size, and the source it came from (``rgbd``, ``svo``, ``mp4-depth``, ``stereo-mp4``)."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    source: str = ""


METADATA_GLOB = "metadata_*.json"
#: the rectified baselines (m) of DROID's cameras by ``camera_type`` (its shopping list: ZED mini on the wrist,
#: ZED 2 outside; StereoLabs' datasheets: 63 mm and 120 mm)
DROID_STEREO_BASELINES = {CAMERA_TYPE_WRIST: 0.063, CAMERA_TYPE_EXTERIOR: 0.12}
#: how far (fraction) DROID's _left/_right extrinsics may put the eyes from the camera's nominal baseline:
#: DROID calibrates each eye on its own, and its droid/calibration/calibration_info.json has pairs 114.4, 123.2
#: and 125.3 mm apart for 120 mm ZED 2s and 64.2 mm for a 63 mm ZED mini (up to 4.7 % off)
DROID_BASELINE_TOLERANCE = 0.1
#: DROID's exterior camera names in its metadata (``ext1``/``ext2``: exterior serials sorted, parse.py)
EXTERIOR_NAMES = ("ext1", "ext2")


def read_metadata(folder: Path) -> dict[str, Any]:
    """DROID's ``metadata_<uuid>.json`` beside ``trajectory.h5`` (droid/postprocessing/schema.py), or {}."""
    found = sorted(folder.glob(METADATA_GLOB))
    if not found:
        return {}
    try:
        data = json.loads(found[0].read_text())
    except (OSError, ValueError) as e:
        raise EpisodeFormatError(f"{found[0]}: unreadable metadata JSON ({e})") from e
    if not isinstance(data, dict):
        raise EpisodeFormatError(f"{found[0]}: metadata is not a JSON object")
    return data


def load_extrinsics_override(path: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """Corrected camera extrinsics: a JSON object ``{episode: {serial: pose}}``.

    ``episode`` is the metadata ``uuid`` (e.g. ``"AUTOLab+5d05c5aa+2023-07-07-09h-45m-39s"``, how the community's
    corrected DROID extrinsics are keyed), the episode folder's name, or its path relative to the input root;
    ``pose`` is DROID's 6-vector (xyz + scipy extrinsic Euler "xyz") or a 4x4 matrix, ``T_base_cam`` of the
    camera's left eye for an exterior camera and ``T_flange_cam`` (DROID's ``_gripper_offset``) for the wrist.
    """
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise EpisodeFormatError(f"{p}: cannot read the extrinsics override ({e})") from e
    if not isinstance(data, dict):
        raise EpisodeFormatError(
            f"{p}: the extrinsics override must be a JSON object {{episode: {{serial: pose}}}}"
        )
    out: dict[str, dict[str, np.ndarray]] = {}
    for episode, per_serial in data.items():
        if not isinstance(per_serial, dict):
            raise EpisodeFormatError(f"{p}: entry {episode!r} is not an object {{serial: pose}}")
        out[str(episode)] = {}
        for serial, pose in per_serial.items():
            a = np.asarray(pose, dtype=np.float64)
            if a.shape == (6,):
                a = droid6_to_pose(a)
            if a.shape != (4, 4) or not np.all(np.isfinite(a)):
                raise EpisodeFormatError(
                    f"{p}: {episode}/{serial}: a pose is 6 numbers (xyz + Euler xyz) or a 4x4 matrix, got {a.shape}"
                )
            out[str(episode)][str(serial)] = a
    return out


class RawEpisode:
    """Reads one raw episode folder, ours or DROID's (same keys), with frames from any recording DROID users
    hold (:mod:`fp3.data.frames`: ``rgbd``, ``svo``, ``mp4-depth``, ``stereo-mp4``).

    Args:
        path: the episode folder (or its ``trajectory.h5``).
        frames: the frame source, or ``"auto"``: the best present (rgbd, then svo when pyzed is installed,
            then mp4-depth, then stereo-mp4).
        svo_resolution: (width, height) at which SVO depth and images are retrieved (the released converter:
            320 x 180).
        third_person: which exterior camera is the ``third_person`` view: ``"ext1"``/``"ext2"`` (DROID's
            metadata names; without metadata, exterior serials sorted, as DROID's parse.py orders them) or a
            serial. Default ``ext1``.
        third_person_serial: the older name of ``third_person`` for a serial.
        extrinsics_override: ``{serial: 4x4}`` replacing the file's ``camera_extrinsics`` for this episode
            (exterior: ``T_base_cam``; wrist: ``T_flange_cam``). See :func:`load_extrinsics_override`.
        intrinsics_resolution: (width, height) the file's intrinsics are for; default: the file's
            ``fp3_intrinsics_resolution`` attribute (ours; older files of ours: each stored frame's size), else
            DROID's 1280 x 720.
        stereo: the semi-global matching settings for ``stereo-mp4``.
        png_depth_units: units of ``mp4-depth`` PNGs (DROID's: ``"mm"``).
        stereo_baselines: ``{serial: metres}``, the rectified baseline of a camera's stereo MP4 when it is not
            one of DROID's (see :meth:`stereo_baseline`).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        frames: str = "auto",
        svo_resolution: tuple[int, int] = (320, 180),
        third_person: str | None = None,
        third_person_serial: str | None = None,
        extrinsics_override: Mapping[str, np.ndarray] | None = None,
        intrinsics_resolution: tuple[int, int] | None = None,
        stereo: Any = None,
        png_depth_units: str = "mm",
        stereo_baselines: Mapping[str, float] | None = None,
    ) -> None:
        import h5py

        from fp3.data.frames import FRAME_CHOICES, StereoConfig

        p = Path(path)
        self.path = p.parent if p.name == TRAJECTORY_FILE else p
        self.file_path = self.path / TRAJECTORY_FILE
        self.svo_resolution = svo_resolution
        if frames not in FRAME_CHOICES:
            raise ValueError(f"frames must be one of {', '.join(FRAME_CHOICES)}, got {frames!r}")
        self.frames_wanted = frames
        self.stereo = stereo if stereo is not None else StereoConfig()
        self.png_depth_units = png_depth_units
        self.stereo_baselines = {str(k): float(v) for k, v in (stereo_baselines or {}).items()}
        for k, v in self.stereo_baselines.items():
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"stereo baseline of {k} must be a positive number of metres, got {v}")
        self._override = {str(k): np.asarray(v, np.float64) for k, v in (extrinsics_override or {}).items()}
        self.metadata = read_metadata(self.path)
        try:
            self._f = h5py.File(self.file_path, "r")
        except (OSError, FileNotFoundError) as e:
            raise EpisodeFormatError(f"{self.file_path}: cannot open as HDF5 ({e})") from e
        self._sources: dict[str, Any] = {}
        self._alignment: dict[str, tuple[np.ndarray, str]] = {}
        self._fk_cache: np.ndarray | None = None
        try:
            self.length = self._read_length()
            self.cameras = self._read_cameras(third_person_serial if third_person is None else third_person)
            self.intrinsics_resolution = self._intrinsics_resolution(intrinsics_resolution)
        except Exception:
            self._f.close()
            raise

    # -- structure
    def _need(self, key: str):
        if key not in self._f:
            raise EpisodeFormatError(f"{self.file_path}: missing key {key!r}")
        return self._f[key]

    @property
    def ours(self) -> bool:
        """True for an episode our writer recorded."""
        return "fp3_writer" in self._f.attrs

    @property
    def action_space(self) -> str:
        """``cartesian_position`` when the file has Cartesian targets, else ``joint_position`` (Cartesian actions
        then come from forward kinematics of the joint targets)."""
        return "cartesian_position" if "action/cartesian_position" in self._f else "joint_position"

    def _read_length(self) -> int:
        base = (
            "action/cartesian_position" if "action/cartesian_position" in self._f else "action/joint_position"
        )
        if base not in self._f:
            raise EpisodeFormatError(
                f"{self.file_path}: missing key 'action/cartesian_position' (and no 'action/joint_position' to "
                "derive it from)"
            )
        n = self._f[base].shape[0]
        for key in (
            "observation/robot_state/cartesian_position",
            "observation/robot_state/gripper_position",
            "action/gripper_position",
        ):
            m = self._need(key).shape[0]
            if m != n:
                raise EpisodeFormatError(f"{self.file_path}: {key} has {m} rows, {base} {n}")
        return int(n)

    def _read_cameras(self, third_person: str | None) -> dict[str, str]:
        """{role: serial} for the wrist camera and the chosen exterior camera.

        ``ext1``/``ext2`` are the metadata's ``ext1_cam_serial``/``ext2_cam_serial`` when it has them; else, for
        our episodes, the ``third_person`` then ``exterior_2`` roles; else the exterior serials sorted (DROID's
        parse.py order)."""
        wrist, exterior = [], []
        named: dict[str, str] = {}
        if "fp3_camera_roles" in self._f.attrs:
            roles = json.loads(self._f.attrs["fp3_camera_roles"])
            by_role = {role: serial for serial, role in roles.items()}
            wrist = [by_role["wrist"]] if "wrist" in by_role else []
            extra = sorted(
                (r for r in by_role if r.startswith(EXTRA_EXTERIOR_PREFIX)),
                key=lambda r: int(r[len(EXTRA_EXTERIOR_PREFIX) :]),
            )
            exterior = [by_role[r] for r in (["third_person"] if "third_person" in by_role else []) + extra]
        elif "observation/camera_type" in self._f:
            types = self._f["observation/camera_type"]
            for serial in sorted(types.keys()):
                code = (
                    int(np.asarray(types[serial])[0])
                    if types[serial].shape and types[serial].shape[0]
                    else int(np.asarray(types[serial][()]))
                )
                (wrist if code == CAMERA_TYPE_WRIST else exterior).append(serial)
        else:
            raise EpisodeFormatError(f"{self.file_path}: missing key 'observation/camera_type'")
        if wrist:
            named["wrist"] = wrist[0]
        for k, serial in zip(EXTERIOR_NAMES, exterior):
            named[k] = serial
        md = self.metadata
        for k in ("wrist", *EXTERIOR_NAMES):
            v = md.get(f"{k}_cam_serial")
            if v not in (None, ""):
                named[k] = str(v)
        out = {}
        if "wrist" in named:
            out["wrist"] = named["wrist"]
        choice = third_person or "ext1"
        if choice in EXTERIOR_NAMES:
            if choice in named:
                out["third_person"] = named[choice]
            elif third_person is not None and choice != "ext1":
                raise EpisodeFormatError(
                    f"{self.file_path}: no {choice} camera (exterior cameras: {exterior or 'none'})"
                )
        else:
            if choice not in exterior and choice not in named.values():
                raise EpisodeFormatError(f"{self.file_path}: no exterior camera {choice!r} (have {exterior})")
            out["third_person"] = choice
        return out

    def _intrinsics_resolution(self, given: tuple[int, int] | None) -> dict[str, tuple[int, int] | None]:
        """Per serial, the (width, height) the file's intrinsics are for; None: the stored frames' own size."""
        from fp3.data.frames import DROID_INTRINSICS_RESOLUTION

        out: dict[str, tuple[int, int] | None] = {}
        recorded = self._f.attrs.get("fp3_intrinsics_resolution")
        recorded = json.loads(recorded) if recorded is not None else {}
        for serial in self.cameras.values():
            if given is not None:
                out[serial] = (int(given[0]), int(given[1]))
            elif serial in recorded:
                out[serial] = (int(recorded[serial][0]), int(recorded[serial][1]))
            elif self.ours:
                out[serial] = None  # our writer stores each frame's own K
            else:
                out[serial] = DROID_INTRINSICS_RESOLUTION
        return out

    @property
    def attrs(self) -> dict[str, Any]:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in self._f.attrs.items()}

    @property
    def instruction(self) -> str:
        """The language instruction: ``lang.txt`` beside the file if present (the released pipeline's), else
        the ``current_task`` attribute, else the metadata's ``current_task``."""
        lang = self.path / "lang.txt"
        if lang.is_file():
            return lang.read_text().strip()
        v = self._f.attrs.get("current_task", "")
        text = (v.decode() if isinstance(v, bytes) else str(v)).strip()
        return text or str(self.metadata.get("current_task", "")).strip()

    @property
    def scene(self) -> str:
        """The scene's name: ``fp3_scene_name`` (our writer), else ``scene_id`` as text (DROID's integer, or the
        name older episodes of ours held there), else the metadata's ``scene_id``; ``""`` when none."""
        name = scene_name(self._f.attrs)
        if not name and self.metadata.get("scene_id") not in (None, ""):
            name = str(self.metadata["scene_id"])
        return name

    @property
    def success(self) -> bool | None:
        v = self._f.attrs.get("success")
        if v is None:
            v = self.metadata.get("success")
        return None if v is None else bool(v)

    @property
    def episode_keys(self) -> list[str]:
        """Names an extrinsics override may use for this episode: the metadata uuid, then the folder name."""
        keys = [str(self.metadata["uuid"])] if self.metadata.get("uuid") else []
        return [*keys, self.path.name]

    # -- low-dim arrays
    def array(self, key: str) -> np.ndarray:
        """Any dataset by key, all rows."""
        return np.asarray(self._need(key)[()])

    @property
    def cartesian_position(self) -> np.ndarray:
        """(T, 6) flange pose: xyz + scipy extrinsic Euler xyz."""
        return (
            self.array("observation/robot_state/cartesian_position")
            .astype(np.float64)
            .reshape(self.length, 6)
        )

    @property
    def gripper_position(self) -> np.ndarray:
        """(T,) in [0, 1], 0 open."""
        return self.array("observation/robot_state/gripper_position").astype(np.float64).reshape(self.length)

    @property
    def action_cartesian_position(self) -> np.ndarray:
        """(T, 6) target flange pose; for a joint-space episode, forward kinematics of ``action/joint_position``
        (:func:`panda_fk_jacobian`)."""
        if "action/cartesian_position" in self._f:
            return self.array("action/cartesian_position").astype(np.float64).reshape(self.length, 6)
        if self._fk_cache is None:
            q = self.array("action/joint_position").astype(np.float64).reshape(self.length, 7)
            self._fk_cache = np.stack([pose_to_droid6(panda_fk_jacobian(qt)[0]) for qt in q])
        return self._fk_cache.copy()

    @property
    def action_gripper_position(self) -> np.ndarray:
        return self.array("action/gripper_position").astype(np.float64).reshape(self.length)

    @property
    def movement_enabled(self) -> np.ndarray:
        """(T,) bool; all True when the file does not record it."""
        key = "observation/controller_info/movement_enabled"
        if key not in self._f:
            return np.ones(self.length, dtype=bool)
        return self.array(key).astype(bool).reshape(self.length)

    def overridden(self, role: str) -> bool:
        """True when ``role``'s extrinsics come from the override, not the file."""
        return self._serial(role) in self._override

    def T_base_cam(self, role: str) -> np.ndarray:
        """(T, 4, 4) pose of ``role``'s left camera in the base frame, per step (the override's when given: an
        exterior camera's ``T_base_cam``, the wrist's ``T_flange_cam`` composed with each step's flange pose)."""
        serial = self._serial(role)
        if serial in self._override:
            T = self._override[serial]
            if role == "wrist":
                return droid6_to_pose(self.cartesian_position) @ T
            return np.broadcast_to(T, (self.length, 4, 4)).copy()
        return droid6_to_pose(
            self.array(f"observation/camera_extrinsics/{serial}_left").reshape(self.length, 6)
        )

    def T_base_right(self, role: str) -> np.ndarray | None:
        """(T, 4, 4) pose of ``role``'s right eye, or None when the file has no ``<serial>_right``."""
        serial = self._serial(role)
        key = f"observation/camera_extrinsics/{serial}_right"
        if key not in self._f:
            return None
        return droid6_to_pose(self.array(key).reshape(self.length, 6))

    def camera_type(self, role: str) -> int | None:
        """DROID's ``observation/camera_type`` code of ``role``'s camera (0 wrist, 1 exterior), or None."""
        key = f"observation/camera_type/{self._serial(role)}"
        if key not in self._f:
            return None
        v = np.asarray(self._f[key][()]).reshape(-1)
        return int(v[0]) if v.size else None

    def stereo_baseline(self, role: str) -> float | None:
        """The baseline (m) of ``role``'s rectified stereo pair, or None without ``_right`` extrinsics.

        The ``stereo_baselines`` given for the serial, as given. Else the pair must be rectified: the
        ``_right`` eye on the ``_left`` eye's +x axis (checked per step). Then: for our episodes the extrinsics'
        distance (our writer puts the right eye one ``CameraSpec.baseline`` along x, exactly); for DROID's, the
        camera's nominal baseline (:data:`DROID_STEREO_BASELINES`: its images are rectified to the factory
        calibration, which its per-eye hand-eye calibration only approximates, by up to 5 %), after checking
        the extrinsics agree with it within :data:`DROID_BASELINE_TOLERANCE` (else another camera: give
        ``stereo_baselines``).
        """
        from fp3.data.frames import stereo_baseline

        serial = self._serial(role)
        if serial in self.stereo_baselines:
            return self.stereo_baselines[serial]  # given: the extrinsics may be anything
        right = self.T_base_right(role)
        if right is None:
            return None
        left = droid6_to_pose(
            self.array(f"observation/camera_extrinsics/{serial}_left").reshape(self.length, 6)
        )
        what = f"{self.file_path} {serial}"
        measured = float(
            np.median([stereo_baseline(left[t], right[t], what=what) for t in range(self.length)])
        )
        if self.ours:
            return measured
        code = self.camera_type(role)
        if code is None:
            return measured
        # DROID's camera_type: 0 the wrist ZED mini, 1 (varied) or 2 (fixed) an exterior ZED 2
        nominal = DROID_STEREO_BASELINES[
            CAMERA_TYPE_WRIST if code == CAMERA_TYPE_WRIST else CAMERA_TYPE_EXTERIOR
        ]
        if abs(measured - nominal) > DROID_BASELINE_TOLERANCE * nominal:
            raise EpisodeFormatError(
                f"{what}: the _left/_right extrinsics are {measured * 1000:.1f} mm apart, not the "
                f"{nominal * 1000:.0f} mm of DROID's {'ZED mini' if code == CAMERA_TYPE_WRIST else 'ZED 2'}: "
                f"another camera? give its rectified baseline (stereo_baselines={{'{serial}': metres}})"
            )
        return nominal

    def intrinsics(self, role: str) -> np.ndarray | None:
        """(T, 3, 3) K of the left camera at :attr:`intrinsics_resolution`, or None when the file has none."""
        key = f"observation/camera_intrinsics/{self._serial(role)}_left"
        if key not in self._f:
            return None
        k = self.array(key).astype(np.float64)
        return (
            np.broadcast_to(k.reshape(-1, 3, 3), (self.length, 3, 3)) if k.size in (9, self.length * 9) else k
        )

    def _serial(self, role: str) -> str:
        if role not in self.cameras:
            raise EpisodeFormatError(f"{self.file_path}: no {role} camera (have {self.cameras})")
        return self.cameras[role]

    # -- frames
    def frame_source(self, role: str) -> str:
        """The source ``role``'s frames are read from (``rgbd``, ``svo``, ``mp4-depth``, ``stereo-mp4``), or
        ``"none"`` when the episode has no recording for it."""
        from fp3.data.frames import available_sources, choose_source

        serial = self._serial(role)
        if serial in self._sources:
            return self._sources[serial].name
        if not available_sources(self.path, serial):
            return "none"
        return choose_source(self.path, serial, self.frames_wanted)

    def _source(self, role: str):
        from fp3.data.frames import align_to_steps, choose_source, open_source

        serial = self._serial(role)
        src = self._sources.get(serial)
        if src is None:
            name = choose_source(self.path, serial, self.frames_wanted)
            src = open_source(
                name,
                self.path,
                serial,
                ours=self.ours,
                svo_resolution=self.svo_resolution,
                baseline=self.stereo_baseline(role) if name == "stereo-mp4" else None,
                stereo=self.stereo,
                png_depth_units=self.png_depth_units,
            )
            self._sources[serial] = src
            stamps = self._step_stamps(serial, src.stamp_key)
            if src.frame_stamps is not None and stamps is None and src.stamp_key == "timestamp_ns":
                stamps = self._step_stamps(serial, "frame_received")
                frame_stamps = src.frame_stamps // 1_000_000
            else:
                frame_stamps = src.frame_stamps
            if name == "svo":
                # the SDK's stamps are only known frame by frame: frame t is read for step t and checked there
                self._alignment[serial] = align_to_steps(
                    None, None, n_steps=self.length, n_frames=src.n_frames
                )
                self._alignment[serial] = (self._alignment[serial][0], "timestamps (checked per frame)")
            else:
                self._alignment[serial] = align_to_steps(
                    stamps,
                    frame_stamps,
                    n_steps=self.length,
                    n_frames=src.n_frames,
                    tolerance=src.stamp_tolerance,
                )
        return src

    def _step_stamps(self, serial: str, kind: str) -> np.ndarray | None:
        key = f"observation/timestamp/cameras/{serial}_{kind}"
        return self.array(key).reshape(-1)[: self.length] if key in self._f else None

    def alignment(self, role: str) -> tuple[np.ndarray, str]:
        """(frame index per step, -1 where the step has no frame; how they were matched)."""
        self._source(role)
        return self._alignment[self._serial(role)]

    def frame(self, role: str, t: int) -> RawFrame:
        """The ``role`` camera's frame at step ``t``; :class:`fp3.data.frames.FrameMismatchError` when the
        recording has no frame for that step."""
        from fp3.data.frames import FrameMismatchError

        if not 0 <= t < self.length:
            raise IndexError(f"{self.file_path}: step {t} out of range [0, {self.length})")
        serial = self._serial(role)
        src = self._source(role)
        j = int(self._alignment[serial][0][t])
        if j < 0:
            raise FrameMismatchError(f"{self.path}: no {src.name} frame of camera {serial} matches step {t}")
        K = self.intrinsics(role)
        if K is None and src.name != "svo":
            raise EpisodeFormatError(f"{self.file_path}: no observation/camera_intrinsics/{serial}_left")
        stamps = self._step_stamps(serial, "frame_received")
        data = src.read(
            j,
            K=None if K is None else np.array(K[t]),
            K_size=self.intrinsics_resolution[serial],
            step_stamp=None if stamps is None else float(stamps[t]),
        )
        return RawFrame(rgb=data.rgb, depth=data.depth, K=data.K, source=src.name)

    def frames(self, role: str) -> Iterator[RawFrame]:
        for t in range(self.length):
            yield self.frame(role, t)

    def close(self) -> None:
        for s in self._sources.values():
            s.close()
        self._sources.clear()
        if self._f.id.valid:
            self._f.close()

    def __enter__(self) -> RawEpisode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
