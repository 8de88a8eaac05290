"""The calibration store: one JSON file per site, one entry per camera (keyed by serial, with its role).

Each entry holds the camera's pose in its parent frame (``T_base_cam`` for the third-person camera,
``T_flange_cam`` for the wrist camera; OpenCV camera axes; metres) as a 4x4 matrix and as DROID's 6 numbers
(xyz + extrinsic Euler "xyz"; on load either one alone is the pose, and both must agree), the residuals,
the method, the number of views, the intrinsics it was solved with, when it was made and how long it took. :meth:`CalibrationStore.mounts` turns the file into the
``robot.CameraMount`` objects that ``RobotEnv`` applies to every observation, and warns about entries older
than ``max_age_s`` (DROID: one hour).

Layout::

    {"format": "fp3-calibration/1",
     "cameras": {"<serial>": {"role": "third_person", "parent": "base", "T_parent_cam": [[...] x4],
                              "pose": [x, y, z, rx, ry, rz], "method": "daniilidis+refine", "n_views": 24,
                              "n_inliers": 23, "residuals": {"validation": {...}, ...}, "K": [[...] x3],
                              "image_size": [1280, 720], "timestamp": 1765612345.0, "duration_s": 81.2,
                              "forced": false, "refusals": [],
                              "twin_pose": [x, y, z, rx, ry, rz]}}}    # twin only: the scene's placement
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from calibration.errors import CalibrationFileError, CalibrationRejectedError
from calibration.solve import HandEyeResult, Setup
from robot.geometry import (
    FloatArray,
    cartesian_position_from_pose,
    is_rotation,
    pose_error,
    pose_from_cartesian_position,
)
from robot.mounts import CameraMount
from robot.types import CameraRole

log = logging.getLogger(__name__)

FORMAT = "fp3-calibration/1"
#: DROID's ``check_calibration_info`` threshold: calibrations older than an hour are flagged.
DEFAULT_MAX_AGE_S = 3600.0


@dataclasses.dataclass(frozen=True)
class CalibrationEntry:
    """One camera's calibration.

    Attributes:
        serial: the camera's serial.
        role: ``third_person`` (parent frame: base) or ``wrist`` (parent frame: flange).
        T_parent_cam: (4, 4) the camera pose in its parent frame.
        method: the solver that produced it.
        n_views: usable views given to the solver.
        n_inliers: views kept after outlier rejection.
        residuals: per set (``train``, ``validation``, ``final``), the RMS errors (mm, deg, px) and count.
        K: (3, 3) the intrinsics the views were detected with.
        image_size: (width, height) of those views.
        timestamp: when the calibration was made (unix seconds).
        duration_s: how long the procedure took (s).
        forced: saved although outside the thresholds.
        refusals: the thresholds it failed (when forced).
        twin_pose: the twin only: where the twin's scene placed this camera (6 numbers, as ``pose``), so
            that ``verify --robot sim`` builds the same scene; None for a real camera.
    """

    serial: str
    role: CameraRole
    T_parent_cam: FloatArray
    method: str
    n_views: int
    n_inliers: int
    residuals: dict[str, dict[str, float]]
    K: FloatArray
    image_size: tuple[int, int]
    timestamp: float
    duration_s: float
    forced: bool = False
    refusals: tuple[str, ...] = ()
    twin_pose: tuple[float, ...] | None = None

    @property
    def parent(self) -> str:
        return "flange" if self.role is CameraRole.WRIST else "base"

    def age_s(self, now: float | None = None) -> float:
        return (time.time() if now is None else now) - self.timestamp

    def mount(self, source: str = "calibration") -> CameraMount:
        return CameraMount(role=self.role, T_parent_cam=self.T_parent_cam.copy(), source=source)

    def to_json(self) -> dict[str, Any]:
        out = {
            "role": self.role.value,
            "parent": self.parent,
            "T_parent_cam": np.asarray(self.T_parent_cam).tolist(),
            "pose": cartesian_position_from_pose(self.T_parent_cam).tolist(),
            "method": self.method,
            "n_views": self.n_views,
            "n_inliers": self.n_inliers,
            "residuals": _finite(self.residuals),
            "K": np.asarray(self.K).tolist(),
            "image_size": list(self.image_size),
            "timestamp": self.timestamp,
            "duration_s": self.duration_s,
            "forced": self.forced,
            "refusals": list(self.refusals),
        }
        if self.twin_pose is not None:
            out["twin_pose"] = [float(v) for v in self.twin_pose]
        return out

    @classmethod
    def from_json(cls, serial: str, d: dict[str, Any], *, where: str) -> CalibrationEntry:
        """The entry of camera ``serial`` from its JSON object; a field that is missing, of the wrong kind or
        at odds with another raises :class:`CalibrationFileError` naming ``where``, the camera and the field.

        The pose is in the file twice, as ``T_parent_cam`` and as DROID's 6-number ``pose``: either may be
        given alone, and when both are they must agree (to 0.1 mm and 0.1 mrad), so an edit of one of them
        is never silently overridden by the other."""
        at = f"{where}: camera {serial!r}"
        if not isinstance(d, dict):
            raise CalibrationFileError(f"{at}: must be an object of fields (role, T_parent_cam, ...)")

        def field(name: str) -> Any:
            if name not in d:
                raise CalibrationFileError(f"{at} has no field {name!r}")
            return d[name]

        def convert(name: str, fn, default: Any, what: str) -> Any:  # noqa: ANN001 - a converter
            if name not in d:
                return default
            try:
                return fn(d[name])
            except (TypeError, ValueError, KeyError, IndexError, AttributeError):
                raise CalibrationFileError(f"{at}: field {name!r} must be {what}, got {d[name]!r}") from None

        try:
            role = CameraRole(field("role"))
        except ValueError:
            raise CalibrationFileError(
                f"{at}: role {d['role']!r} is not one of {[r.value for r in CameraRole]}"
            ) from None
        parent = "flange" if role is CameraRole.WRIST else "base"
        if "parent" in d and d["parent"] != parent:
            raise CalibrationFileError(
                f"{at}: field 'parent' is {d['parent']!r}, but a {role.value} camera's pose is in the "
                f"{parent} frame (parent {parent!r}); fix 'parent' or 'role'"
            )
        T = _pose_from_fields(d, at)
        K = convert("K", lambda v: np.asarray(v, dtype=np.float64), np.eye(3), "a 3x3 matrix")
        if K.shape != (3, 3):
            raise CalibrationFileError(f"{at}: K must be 3x3, got shape {K.shape}")
        try:
            timestamp = float(field("timestamp"))
        except (TypeError, ValueError):
            raise CalibrationFileError(f"{at}: timestamp must be unix seconds") from None
        twin_pose = d.get("twin_pose")
        if twin_pose is not None:
            try:
                twin_pose = tuple(float(v) for v in twin_pose)
            except (TypeError, ValueError):
                twin_pose = ()
            if len(twin_pose) != 6 or not all(math.isfinite(v) for v in twin_pose):
                raise CalibrationFileError(f"{at}: twin_pose must be 6 numbers (x y z m, Euler xyz rad)")

        def size(v: Any) -> tuple[int, int]:
            w, h = (int(x) for x in v)
            return w, h

        def flag(v: Any) -> bool:
            if not isinstance(v, bool):
                raise TypeError
            return v

        def residuals(v: Any) -> dict[str, dict[str, float]]:
            return {
                str(k): {str(kk): float("nan") if vv is None else float(vv) for kk, vv in sub.items()}
                for k, sub in v.items()
            }

        return cls(
            serial=serial,
            role=role,
            T_parent_cam=T,
            method=convert("method", str, "unknown", "text"),
            n_views=convert("n_views", int, 0, "a whole number"),
            n_inliers=convert("n_inliers", int, 0, "a whole number"),
            residuals=convert("residuals", residuals, {}, "an object of objects of numbers"),
            K=K,
            image_size=convert("image_size", size, (0, 0), "[width, height]"),
            timestamp=timestamp,
            duration_s=convert("duration_s", float, 0.0, "a number of seconds"),
            forced=convert("forced", flag, False, "true or false"),
            refusals=convert("refusals", lambda v: tuple(str(x) for x in v), (), "a list of texts"),
            twin_pose=twin_pose,
        )


#: how far apart a file's ``pose`` and ``T_parent_cam`` may be and still be one pose (m, rad): the 6 numbers
#: as written round-trip to 1e-15; an edit smaller than this changes nothing a check could see
POSE_AGREEMENT = (1e-4, 1e-4)


def _pose_from_fields(d: dict[str, Any], at: str) -> FloatArray:
    """The camera's pose from ``T_parent_cam`` and/or ``pose``; both given, they must agree."""
    T = pose = None
    if "T_parent_cam" in d:
        try:
            T = np.asarray(d["T_parent_cam"], dtype=np.float64)
        except (TypeError, ValueError):
            T = np.zeros(0)
        if (
            T.shape != (4, 4)
            or not np.all(np.isfinite(T))
            or not is_rotation(T[:3, :3], atol=1e-5)
            or not np.allclose(T[3], [0, 0, 0, 1])
        ):
            raise CalibrationFileError(f"{at}: T_parent_cam is not a 4x4 rigid pose")
    if "pose" in d:
        try:
            six = np.asarray(d["pose"], dtype=np.float64)
        except (TypeError, ValueError):
            six = np.zeros(0)
        if six.shape != (6,) or not np.all(np.isfinite(six)):
            raise CalibrationFileError(
                f"{at}: pose must be 6 numbers (x y z in m, extrinsic Euler xyz in rad), got {d['pose']!r}"
            )
        pose = pose_from_cartesian_position(six)
    if T is None and pose is None:
        raise CalibrationFileError(f"{at} has no field 'T_parent_cam' (nor its 6-number 'pose')")
    if T is not None and pose is not None:
        dp, dr = pose_error(T, pose)
        if dp > POSE_AGREEMENT[0] or dr > POSE_AGREEMENT[1]:
            raise CalibrationFileError(
                f"{at}: its 'pose' and 'T_parent_cam' are two different poses ({dp * 1000:.2f} mm, "
                f"{math.degrees(dr):.3f} deg apart): the file holds the pose twice, so an edit must change "
                f"both; or delete one of the two fields and the other is used (T_parent_cam as written "
                f"is pose {np.round(cartesian_position_from_pose(T), 6).tolist()})"
            )
    return T if T is not None else pose


def _finite(residuals: dict[str, dict[str, float]]) -> dict[str, dict[str, float | None]]:
    """JSON has no NaN: empty sets are written as null."""
    return {
        k: {kk: (None if isinstance(vv, float) and not math.isfinite(vv) else vv) for kk, vv in v.items()}
        for k, v in residuals.items()
    }


def _refusal_advice(result: HandEyeResult) -> str:
    """The refusals and what fixes them: more or better views fix the solve's residuals and outliers, never
    the board's printed size (its refusal says how: reprint it, or declare the printed size)."""
    from calibration.scale import is_scale_refusal

    size = [r for r in result.refusals if is_scale_refusal(r)]
    views = [r for r in result.refusals if not is_scale_refusal(r)]
    said = "; ".join([*views, *size])
    if size:
        first = (
            ". More views cannot fix this: the views are of a board of another size than declared"
            if not views
            else ". Fix the board's size first (the residuals may come from it too): more views cannot fix it"
        )
        return said + first + ". Or --force saves it anyway (the file records that it was forced)"
    return said + " (re-run with more or better views, or --force saves it anyway)"


def entry_from_result(
    result: HandEyeResult,
    *,
    serial: str,
    K: FloatArray,
    image_size: tuple[int, int],
    duration_s: float,
    force: bool = False,
    timestamp: float | None = None,
    twin_pose: tuple[float, ...] | None = None,
) -> CalibrationEntry:
    """The store entry of a solved calibration; raises :class:`CalibrationRejectedError` when the result is
    outside the thresholds, unless ``force``."""
    if not result.accepted and not force:
        raise CalibrationRejectedError(
            f"calibration of camera {serial} not saved: " + _refusal_advice(result)
        )
    role = CameraRole.THIRD_PERSON if result.setup is Setup.EYE_TO_HAND else CameraRole.WRIST
    return CalibrationEntry(
        serial=serial,
        role=role,
        T_parent_cam=result.X.copy(),
        method=result.method,
        n_views=result.n_pairs,
        n_inliers=result.n_pairs - len(result.outliers),
        residuals={
            "train": result.train_residuals.summary(),
            "validation": result.validation_residuals.summary(),
            "final": result.final_residuals.summary(),
        },
        K=np.asarray(K, dtype=np.float64),
        image_size=(int(image_size[0]), int(image_size[1])),
        timestamp=time.time() if timestamp is None else timestamp,
        duration_s=float(duration_s),
        forced=not result.accepted,
        refusals=result.refusals,
        twin_pose=None if twin_pose is None else tuple(float(v) for v in twin_pose),
    )


class CalibrationStore:
    """The site's calibration file, in memory. ``load``, ``put`` entries, ``save``; ``mounts`` for ``RobotEnv``."""

    def __init__(
        self, entries: dict[str, CalibrationEntry] | None = None, *, path: Path | None = None
    ) -> None:
        self.entries: dict[str, CalibrationEntry] = dict(entries or {})
        self.path = path

    @classmethod
    def load(cls, path: str | Path) -> CalibrationStore:
        path = Path(path)
        if not path.exists():
            raise CalibrationFileError(f"{path}: no calibration file; run `fp3 calibrate run` first")
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CalibrationFileError(f"{path}: not readable as JSON ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CalibrationFileError(f"{path}: field 'format' must be {FORMAT!r}")
        cameras = data.get("cameras")
        if not isinstance(cameras, dict):
            raise CalibrationFileError(f"{path}: field 'cameras' must be an object keyed by camera serial")
        entries = {s: CalibrationEntry.from_json(s, d, where=str(path)) for s, d in cameras.items()}
        return cls(entries, path=path)

    @classmethod
    def load_or_empty(cls, path: str | Path) -> CalibrationStore:
        path = Path(path)
        return cls.load(path) if path.exists() else cls(path=path)

    def put(self, entry: CalibrationEntry) -> None:
        """Add or replace the camera's entry; another camera with the same role is replaced too."""
        for serial in [s for s, e in self.entries.items() if e.role is entry.role and s != entry.serial]:
            log.warning(
                "replacing the %s calibration of camera %s by camera %s",
                entry.role.value,
                serial,
                entry.serial,
            )
            del self.entries[serial]
        self.entries[entry.serial] = entry

    def save(self, path: str | Path | None = None) -> Path:
        """Write the file atomically (a crash never leaves half a calibration)."""
        target = Path(path) if path is not None else self.path
        if target is None:
            raise CalibrationFileError("no path to save the calibration to")
        target.parent.mkdir(parents=True, exist_ok=True)
        data = {"format": FORMAT, "cameras": {s: e.to_json() for s, e in sorted(self.entries.items())}}
        tmp = target.with_suffix(target.suffix + ".tmp")
        tmp.write_text(json.dumps(data, indent=2) + "\n")
        os.replace(tmp, target)
        self.path = target
        return target

    def entry(self, role: CameraRole, serial: str | None = None) -> CalibrationEntry:
        """The entry of the camera with ``role`` (and ``serial``, when given)."""
        role = CameraRole(role)
        for e in self.entries.values():
            if e.role is role and (serial is None or e.serial == serial):
                return e
        where = self.path or "the calibration store"
        wanted = f"{role.value} camera" + (f" {serial}" if serial else "")
        raise CalibrationFileError(
            f"{where}: no calibration of the {wanted}; run `fp3 calibrate run --camera {role.value}`"
        )

    def stale(self, *, max_age_s: float = DEFAULT_MAX_AGE_S, now: float | None = None) -> list[str]:
        """A warning line per entry older than ``max_age_s``."""
        return [
            f"the {e.role.value} calibration ({e.serial}) is {e.age_s(now) / 3600:.1f} h old "
            f"(> {max_age_s / 3600:g} h): recalibrate if the camera may have moved"
            for e in self.entries.values()
            if e.age_s(now) > max_age_s
        ]

    def mounts(
        self,
        roles: tuple[CameraRole, ...] = (CameraRole.THIRD_PERSON, CameraRole.WRIST),
        *,
        serials: dict[CameraRole, str] | None = None,
        max_age_s: float = DEFAULT_MAX_AGE_S,
        now: float | None = None,
    ) -> dict[CameraRole, CameraMount]:
        """``robot.CameraMount`` per role, for ``RobotEnv(mounts=...)``; logs a warning for stale entries."""
        out: dict[CameraRole, CameraMount] = {}
        for role in roles:
            e = self.entry(role, (serials or {}).get(role))
            if e.age_s(now) > max_age_s:
                log.warning(
                    "the %s calibration (%s) is %.1f h old (> %g h): recalibrate if the camera may have moved",
                    role.value,
                    e.serial,
                    e.age_s(now) / 3600,
                    max_age_s / 3600,
                )
            out[role] = e.mount(source=f"calibration:{self.path or 'memory'}#{e.serial}")
        return out
