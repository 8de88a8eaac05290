"""The twin's camera placement options, shared by the commands that build a twin (calibrate, run, eval).

A command's ``Config`` inherits :class:`TwinPlacement` and gets ``--third-person-pose``, ``--wrist-mount`` and
``--scene``; :meth:`TwinPlacement.scene_config` turns them into the ``robot.sim.SceneConfig`` of the twin. A
pose is DROID's 6 numbers, the calibration file's ``pose``: x y z (m) and extrinsic Euler "xyz" (rad) of the
camera in OpenCV axes (x right, y down, z forward), ``T_base_cam`` for the third-person camera and
``T_flange_cam`` for the wrist camera. So a placement can be copied out of a calibration file.

A scene file (TOML, or JSON) gives the same, or a look-at::

    [third_person]
    pose = [1.0, 0.65, 0.65, -2.2, 0.0, 2.1]     # or: position = [x, y, z] and target = [x, y, z] (base frame)
    [wrist]
    position = [0.085, 0.0, 0.03]                # flange frame
    target = [0.0, 0.0, 0.40]

The command-line poses win over the file's.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import tomllib

Pose6 = tuple[float, float, float, float, float, float]

#: scene-file table -> (the SceneConfig field of each key)
_FILE_KEYS: dict[str, dict[str, str]] = {
    "third_person": {
        "pose": "third_person_pose",
        "position": "third_person_position",
        "target": "third_person_target",
    },
    "wrist": {
        "pose": "wrist_pose_in_flange",
        "position": "wrist_position_in_flange",
        "target": "wrist_target_in_flange",
    },
}
_LENGTHS = {"pose": 6, "position": 3, "target": 3}


class PlacementError(ValueError):
    """A camera placement option or scene file is malformed; the message names the option or file and key."""


@dataclasses.dataclass(frozen=True)
class TwinPlacement:
    """Where the twin's cameras are (sim only; the default is the DROID layout of ``robot.sim.SceneConfig``)."""

    third_person_pose: Pose6 | None = None
    """sim: the third-person camera's T_base_cam: x y z (m) rx ry rz (rad, extrinsic Euler xyz, OpenCV camera
    axes), as a calibration file's "pose"; default: front-left of the table, looking at it"""
    wrist_mount: Pose6 | None = None
    """sim: the wrist camera's T_flange_cam, 6 numbers as --third-person-pose; default: DROID's ZED mini mount"""
    scene: str = ""
    """sim: a TOML or JSON file with [third_person] and [wrist] tables, each pose = [6 numbers] or position =
    [x, y, z] and target = [x, y, z] (see docs/calibration.md); the two options above override it"""

    def placement_given(self) -> bool:
        return self.third_person_pose is not None or self.wrist_mount is not None or bool(self.scene)

    def placement_problem(self, prog: str, *, sim: bool = True) -> str:
        """The error line for placement options that cannot be used ("" when they can)."""
        if not self.placement_given():
            return ""
        if not sim:
            return f"{prog}: --third-person-pose, --wrist-mount and --scene place the twin's cameras (--robot sim)"
        try:
            self.scene_config()
        except PlacementError as exc:
            return f"{prog}: {exc}"
        return ""

    def scene_config(self, base: Any = None) -> Any:  # -> robot.sim.SceneConfig
        """``base`` (default: ``SceneConfig()``) with the cameras placed as the options say."""
        from robot.errors import ConfigError
        from robot.sim.scene import SceneConfig

        changes: dict[str, Any] = read_scene_file(self.scene) if self.scene else {}
        if self.third_person_pose is not None:
            changes["third_person_pose"] = _numbers(self.third_person_pose, 6, "--third-person-pose")
        if self.wrist_mount is not None:
            changes["wrist_pose_in_flange"] = _numbers(self.wrist_mount, 6, "--wrist-mount")
        try:
            return dataclasses.replace(base or SceneConfig(), **changes)
        except ConfigError as exc:
            raise PlacementError(str(exc)) from None


def _numbers(values: Any, n: int, where: str) -> tuple[float, ...]:
    import math

    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise PlacementError(f"{where} must be {n} numbers, got {values!r}") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise PlacementError(f"{where} must be {n} finite numbers, got {values!r}")
    return out


def read_scene_file(path: str | Path) -> dict[str, Any]:
    """The ``SceneConfig`` fields a scene file sets (see the module docstring); raises :class:`PlacementError`."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise PlacementError(f"scene file {path}: cannot read it ({exc.strerror or exc})") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise PlacementError(
            f"scene file {path}: not valid {'JSON' if path.suffix == '.json' else 'TOML'}: {exc}"
        ) from None
    if not isinstance(data, dict):
        raise PlacementError(f"scene file {path}: must be a table of [third_person] and [wrist]")
    unknown = sorted(set(data) - set(_FILE_KEYS))
    if unknown:
        raise PlacementError(f"scene file {path}: unknown table(s) {unknown}; known: {sorted(_FILE_KEYS)}")
    out: dict[str, Any] = {}
    for table, keys in _FILE_KEYS.items():
        section = data.get(table, {})
        if not isinstance(section, dict):
            raise PlacementError(f"scene file {path}: [{table}] must be a table")
        bad = sorted(set(section) - set(keys))
        if bad:
            raise PlacementError(
                f"scene file {path}: [{table}] has unknown key(s) {bad}; known: {sorted(keys)}"
            )
        if "pose" in section and ({"position", "target"} & set(section)):
            raise PlacementError(
                f"scene file {path}: [{table}] gives a pose or a position and target, not both"
            )
        if ("position" in section) != ("target" in section):
            raise PlacementError(f"scene file {path}: [{table}] needs both position and target")
        for key, field in keys.items():
            if key in section:
                out[field] = _numbers(section[key], _LENGTHS[key], f"scene file {path}: [{table}] {key}")
        if "position" in section:  # a look-at replaces a pose given elsewhere
            out[keys["pose"]] = None
    return out
