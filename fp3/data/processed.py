"""Processed episodes (``trajectory_pcd.h5``, the released FP3 code's keys) and the manifest.

Keys (shared/DESIGN.md; reference/fp3-architecture.md 5.3-5.4)::

    observation/camera/pointcloud/hand_camera_left_pcd_4000       (T, N, 6) float16  wrist view
    observation/camera/pointcloud/varied_camera_2_left_pcd_4000   (T, N, 6) float16  third-person view
    observation/robot_state/cartesian_position                    (T, 6)   flange xyz + scipy Euler "xyz"
    observation/robot_state/gripper_position                      (T,)     [0, 1]
    observation/camera/extrinsics/<view>                           (T, 6)   T_base_cam, DROID's 6-vector
    observation/camera/intrinsics/<view>                           (T, 3, 3)
    observation/lang_fixed/language_raw                           (T,)     bytes, the instruction
    observation/lang_fixed/language_distilbert                    (T, D)   float32, its text embedding (if any)
    action/abs_pos (T, 3), action/abs_rot_6d (T, 6), action/gripper_position (T, 1)
    action/abs_rot_euler (T, 3), action/cartesian_position (T, 6)

The name keeps ``_pcd_4000`` whatever N is, as the released converter did (it wrote 8000 points there).
``abs_rot_6d`` here is the first two rows of the true flange rotation (robot.geometry.rotation_to_6d). The
released converter applied PyTorch3D's intrinsic "XYZ" to DROID's scipy extrinsic "xyz" angles, i.e. it stored
rows of a different matrix; :func:`released_rot6d` reproduces that, and the Dataset recomputes the rotation
from ``action/cartesian_position`` for released files (see docs/data.md).

The manifest is a JSON list of ``{"path", "lang", "train"}`` (released ``set_manifest_file.py``); an entry
without ``train`` is a training entry.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fp3.data.errors import EpisodeFormatError, ManifestError

PROCESSED_FILE = "trajectory_pcd.h5"
MANIFEST_FILE = "manifest.json"
#: role -> the released file's view name
VIEW_NAMES: dict[str, str] = {"wrist": "hand_camera_left", "third_person": "varied_camera_2_left"}
CLOUD_GROUP = "observation/camera/pointcloud"
ATTR_SETTINGS = "fp3_convert_settings"


def cloud_key(role: str) -> str:
    """The dataset key of ``role``'s cloud (``..._pcd_4000`` whatever N is, as released)."""
    return f"{CLOUD_GROUP}/{VIEW_NAMES[role]}_pcd_4000"


def actions_from_cartesian(
    cartesian_position: npt.ArrayLike, gripper_position: npt.ArrayLike
) -> dict[str, np.ndarray]:
    """DROID's action ``cartesian_position`` (T, 6) + gripper (T,) as the released action keys."""
    from scipy.spatial.transform import Rotation

    from robot.geometry import rotation_to_6d

    c = np.asarray(cartesian_position, dtype=np.float64).reshape(-1, 6)
    R = Rotation.from_euler("xyz", c[:, 3:6]).as_matrix()
    return {
        "action/abs_pos": c[:, :3].copy(),
        "action/abs_rot_6d": rotation_to_6d(R),
        "action/abs_rot_euler": c[:, 3:6].copy(),
        "action/gripper_position": np.asarray(gripper_position, dtype=np.float64).reshape(-1, 1),
        "action/cartesian_position": c.copy(),
    }


def released_rot6d(euler_xyz: npt.ArrayLike) -> np.ndarray:
    """What the released ``convert_droid.py`` stored as ``abs_rot_6d`` for DROID's scipy "xyz" angles:
    PyTorch3D ``euler_angles_to_matrix(angles, "XYZ")`` = R_X R_Y R_Z (scipy's intrinsic "XYZ"), first two rows."""
    from scipy.spatial.transform import Rotation

    from robot.geometry import rotation_to_6d

    e = np.asarray(euler_xyz, dtype=np.float64).reshape(-1, 3)
    return rotation_to_6d(Rotation.from_euler("XYZ", e).as_matrix())


@dataclasses.dataclass
class ProcessedEpisode:
    """Everything one processed file holds, in memory (what the converter writes)."""

    clouds: dict[str, np.ndarray]  # role -> (T, N, 6)
    cartesian_position: np.ndarray  # (T, 6)
    gripper_position: np.ndarray  # (T,)
    action_cartesian_position: np.ndarray  # (T, 6)
    action_gripper_position: np.ndarray  # (T,)
    instruction: str
    language_embedding: np.ndarray | None = None  # (D,)
    extrinsics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # role -> (T, 6)
    intrinsics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # role -> (T, 3, 3)
    attrs: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.cartesian_position.shape[0])


def write_processed(path: str | os.PathLike, ep: ProcessedEpisode) -> None:
    """Write ``ep`` to ``path`` atomically: a temporary file beside it, renamed when complete."""
    import h5py

    path = Path(path)
    T = ep.length
    for role, c in ep.clouds.items():
        if c.ndim != 3 or c.shape[0] != T or c.shape[2] != 6:
            raise ValueError(f"{path}: cloud {role} must be (T={T}, N, 6), got {c.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            for role, c in ep.clouds.items():
                n = c.shape[1]
                f.create_dataset(
                    cloud_key(role),
                    data=c.astype(np.float16),
                    compression="gzip",
                    compression_opts=4,
                    chunks=(1, n, 6),
                )
            f.create_dataset(
                "observation/robot_state/cartesian_position", data=ep.cartesian_position.astype(np.float64)
            )
            f.create_dataset(
                "observation/robot_state/gripper_position",
                data=ep.gripper_position.astype(np.float64).reshape(T),
            )
            for role, e in ep.extrinsics.items():
                f.create_dataset(
                    f"observation/camera/extrinsics/{VIEW_NAMES[role]}", data=np.asarray(e, np.float64)
                )
            for role, k in ep.intrinsics.items():
                f.create_dataset(
                    f"observation/camera/intrinsics/{VIEW_NAMES[role]}", data=np.asarray(k, np.float64)
                )
            for key, value in actions_from_cartesian(
                ep.action_cartesian_position, ep.action_gripper_position
            ).items():
                f.create_dataset(key, data=value)
            # fixed-length bytes, as the released loader expects (it strips str(b"...")[2:-1])
            f.create_dataset(
                "observation/lang_fixed/language_raw",
                data=np.array([ep.instruction.encode()] * T, dtype=np.bytes_),
            )
            if ep.language_embedding is not None:
                emb = np.asarray(ep.language_embedding, np.float32).reshape(1, -1)
                f.create_dataset("observation/lang_fixed/language_distilbert", data=np.repeat(emb, T, axis=0))
            for k, v in ep.attrs.items():
                f.attrs[k] = v
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class ProcessedFile:
    """Reads a processed file (ours or the released converter's) lazily; low-dim arrays are cached.

    Attributes:
        path: the file.
        length: number of steps T.
        roles: the views present, by role (``wrist``, ``third_person``).
        released: True when the file was not written by this project (no ``fp3_convert_settings``).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        import h5py

        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "r")
        except (OSError, FileNotFoundError) as e:
            raise EpisodeFormatError(f"{self.path}: cannot open as HDF5 ({e})") from e
        try:
            self.roles = [r for r in VIEW_NAMES if cloud_key(r) in self._f]
            if not self.roles:
                raise EpisodeFormatError(
                    f"{self.path}: no point clouds under {CLOUD_GROUP} (expected {[cloud_key(r) for r in VIEW_NAMES]})"
                )
            for key in (
                "action/abs_pos",
                "action/gripper_position",
                "observation/robot_state/cartesian_position",
                "observation/robot_state/gripper_position",
            ):
                if key not in self._f:
                    raise EpisodeFormatError(f"{self.path}: missing key {key!r}")
            self.length = int(self._f["action/abs_pos"].shape[0])
            self.released = ATTR_SETTINGS not in self._f.attrs
        except EpisodeFormatError:
            self._f.close()
            raise
        except (KeyError, OSError, ValueError, RuntimeError) as e:  # h5py's errors on a damaged file
            self._f.close()
            raise EpisodeFormatError(
                f"{self.path}: damaged HDF5 ({type(e).__name__}: {e}); convert the episode again"
            ) from e

    def low_dim(self) -> dict[str, np.ndarray]:
        """Proprio and action arrays as float64: ``cartesian_position (T,6)``, ``gripper_position (T,1)``,
        ``abs_pos (T,3)``, ``abs_rot_6d (T,6)``, ``action_gripper (T,1)``."""
        try:
            return self._low_dim()
        except EpisodeFormatError:
            raise
        except (KeyError, OSError, ValueError, RuntimeError) as e:  # h5py's errors on damaged chunks
            raise EpisodeFormatError(
                f"{self.path}: cannot read its proprio and actions ({type(e).__name__}: {e}); the file is "
                "damaged: convert the episode again"
            ) from e

    def _low_dim(self) -> dict[str, np.ndarray]:
        f = self._f
        T = self.length
        out = {
            "cartesian_position": np.asarray(
                f["observation/robot_state/cartesian_position"][()], np.float64
            ).reshape(T, 6),
            "gripper_position": np.asarray(
                f["observation/robot_state/gripper_position"][()], np.float64
            ).reshape(T, 1),
            "abs_pos": np.asarray(f["action/abs_pos"][()], np.float64).reshape(T, 3),
            "action_gripper": np.asarray(f["action/gripper_position"][()], np.float64).reshape(T, 1),
        }
        if self.released and "action/cartesian_position" in f:
            # the released file's abs_rot_6d is of PyTorch3D's XYZ reading of scipy xyz angles: recompute
            from scipy.spatial.transform import Rotation

            from robot.geometry import rotation_to_6d

            c = np.asarray(f["action/cartesian_position"][()], np.float64).reshape(T, 6)
            out["abs_rot_6d"] = rotation_to_6d(Rotation.from_euler("xyz", c[:, 3:6]).as_matrix())
        elif "action/abs_rot_6d" in f:
            out["abs_rot_6d"] = np.asarray(f["action/abs_rot_6d"][()], np.float64).reshape(T, 6)
        else:
            raise EpisodeFormatError(f"{self.path}: missing key 'action/abs_rot_6d'")
        return out

    def clouds(self, role: str, start: int, stop: int) -> np.ndarray:
        """(stop - start, N, 6) float32 of ``role`` for steps [start, stop)."""
        try:
            return np.asarray(self._f[cloud_key(role)][start:stop], dtype=np.float32)
        except (KeyError, OSError, ValueError, RuntimeError) as e:  # h5py's errors on damaged chunks
            raise EpisodeFormatError(
                f"{self.path}: cannot read {cloud_key(role)} steps {start}..{stop - 1} "
                f"({type(e).__name__}: {e}); the file is damaged: convert the episode again"
            ) from e

    @property
    def n_points(self) -> int:
        return int(self._f[cloud_key(self.roles[0])].shape[1])

    @property
    def instruction(self) -> str:
        key = "observation/lang_fixed/language_raw"
        if key not in self._f or self._f[key].shape[0] == 0:
            return ""
        v = self._f[key][0]
        return (v.decode() if isinstance(v, bytes) else str(v)).strip()

    def language_embedding(self) -> np.ndarray | None:
        key = "observation/lang_fixed/language_distilbert"
        if key not in self._f:
            return None
        return np.asarray(self._f[key][0], dtype=np.float32)

    @property
    def settings(self) -> dict[str, Any] | None:
        v = self._f.attrs.get(ATTR_SETTINGS)
        return None if v is None else json.loads(v)

    def close(self) -> None:
        if self._f.id.valid:
            self._f.close()

    def __enter__(self) -> ProcessedFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------- manifest


@dataclasses.dataclass(frozen=True)
class ManifestEntry:
    path: str
    lang: str
    train: bool = True


def read_manifest(path: str | os.PathLike) -> list[ManifestEntry]:
    """Entries of a manifest JSON; relative paths are taken relative to the manifest's folder."""
    p = Path(path)
    if p.is_dir():
        raise ManifestError(f"{p}: is a folder; give the manifest file ({p / MANIFEST_FILE}?)")
    try:
        items = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ManifestError(f"{p}: not a readable manifest JSON ({e})") from e
    if not isinstance(items, list):
        raise ManifestError(f"{p}: a manifest is a JSON list of {{path, lang, train}}")
    out = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or "path" not in item:
            raise ManifestError(f"{p}: entry {i} has no 'path'")
        ep = Path(os.path.expanduser(item["path"]))
        if not ep.is_absolute():
            ep = p.parent / ep
        out.append(
            ManifestEntry(
                path=str(ep), lang=str(item.get("lang", "") or ""), train=bool(item.get("train", True))
            )
        )
    return out


def write_manifest(path: str | os.PathLike, entries: Sequence[ManifestEntry]) -> None:
    """Write the manifest atomically (paths as given)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps([dataclasses.asdict(e) for e in entries], indent=2))
    os.replace(tmp, p)


def split_validation(paths: Sequence[str], *, n_val: int, seed: int = 0) -> set[str]:
    """A deterministic choice of ``n_val`` validation paths (by a seeded hash, so shards agree).

    None when there are fewer than ``2 * n_val`` paths: a handful of episodes all go to training.
    """
    if n_val <= 0 or len(paths) < 2 * n_val:
        return set()
    keyed = sorted(paths, key=lambda s: hashlib.sha256(f"{seed}:{s}".encode()).hexdigest())
    return set(keyed[:n_val])


class TextEncoderCache:
    """Wraps a text encoder ``str -> (D,) array`` so each distinct instruction is encoded once."""

    def __init__(self, encode: Callable[[str], npt.ArrayLike]) -> None:
        self.encode = encode
        self.cache: dict[str, np.ndarray] = {}

    def __call__(self, text: str) -> np.ndarray:
        if text not in self.cache:
            self.cache[text] = np.asarray(self.encode(text), dtype=np.float32).reshape(-1)
        return self.cache[text]


def embeddings_for(
    texts: Sequence[str], encoder: Callable[[str], npt.ArrayLike] | None
) -> Mapping[str, np.ndarray]:
    if encoder is None:
        return {}
    cache = encoder if isinstance(encoder, TextEncoderCache) else TextEncoderCache(encoder)
    return {t: cache(t) for t in dict.fromkeys(texts)}
