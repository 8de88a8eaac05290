"""The site config: one TOML file naming this lab's robot, gripper server, cameras and calibration.

The robot host has no default anywhere: a file without ``[robot] host`` is refused with a message that says where
to set it. ``examples/site.example.toml`` documents every key; its hosts are placeholders, which are refused too.

Layout::

    [robot]                       # the Polymetis robot server on the NUC (robot.franka.FrankaConfig fields)
    host = "..."                  # required
    port = 50051
    [robot.ik]                    # optional, robot.kinematics.IKConfig fields
    [gripper]                     # the Polymetis gripper server
    host = "..."                  # optional, defaults to robot.host
    port = 50052
    speed = 0.05
    force = 0.1                   # percent of the Robotiq's force range: 0.1 is its minimum
    tolerance = 0.01
    stale_s = 0.5                 # a state not refreshed by the Robotiq client for this long: dead client
    read_error_s = 0.5            # error_code (failed Modbus reads) in every state for this long: a fault
    [zed]                         # settings shared by every camera (robot.zed.ZedConfig fields)
    [[cameras]]                   # one table per camera
    serial = "12345678"
    role = "third_person"         # or "wrist"
    # any [zed] key here overrides it for this camera
    [calibration]
    file = "calibration.json"     # relative to the site config's folder
    [safety]                      # optional overrides of robot.safety.SafetyConfig
    [safety.polymetis]            # the limits of the NUC's franka_hardware.yaml (robot.safety.PolymetisLimits)
    preset = "fairo"              # or "droid"; any PolymetisLimits field here overrides the preset's
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from robot.errors import ConfigError, MissingDependencyError
from robot.franka import FrankaConfig, FrankaRobot
from robot.kinematics import IKConfig
from robot.safety import DEFAULT_POLYMETIS_PRESET, POLYMETIS_PRESETS, PolymetisLimits, SafetyConfig
from robot.types import CameraRole
from robot.zed import ZedCamera, ZedConfig

_SECTIONS = ("robot", "gripper", "zed", "cameras", "calibration", "safety")
_GRIPPER_KEYS = {
    "host": "gripper_host",
    "port": "gripper_port",
    "speed": "gripper_speed",
    "force": "gripper_force",
    "tolerance": "gripper_tolerance",
    "stale_s": "gripper_stale_s",
    "stall_s": "gripper_stall_s",
    "stall_tolerance": "gripper_stall_tolerance",
    "read_error_s": "gripper_read_error_s",
}


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """One camera of the site.

    Attributes:
        serial: its serial number (digits).
        role: where it sits.
        zed: how it is opened and read (the ``[zed]`` settings with this camera's overrides).
    """

    serial: str
    role: CameraRole
    zed: ZedConfig


@dataclasses.dataclass(frozen=True)
class SiteConfig:
    """A parsed site config.

    Attributes:
        path: the file it came from.
        robot: the Franka driver's settings (robot and gripper servers).
        cameras: the cameras, in file order.
        calibration_file: the calibration file (resolved against the config's folder), or None if not set.
        safety: the safety limits (defaults with the file's overrides).
    """

    path: Path
    robot: FrankaConfig
    cameras: tuple[CameraSpec, ...]
    calibration_file: Path | None
    safety: SafetyConfig

    def camera(self, role: CameraRole | str) -> CameraSpec | None:
        role = CameraRole(role)
        return next((c for c in self.cameras if c.role is role), None)

    def make_robot(self, *, read_only: bool = False) -> FrankaRobot:
        """The site's Franka driver (not connected), with the site's safety limits."""
        return FrankaRobot(self.robot, safety=self.safety, read_only=read_only)

    def make_cameras(self) -> list[ZedCamera]:
        """The site's ZED drivers (not connected), in file order. Their extrinsics come from the calibration
        file (``calibration.store.CalibrationStore.load(site.calibration_file).mounts(serials=...)``)."""
        return [ZedCamera(c.serial, c.role, c.zed) for c in self.cameras]

    @property
    def serials(self) -> dict[CameraRole, str]:
        """Camera serial per role, e.g. for ``CalibrationStore.mounts(serials=...)``."""
        return {c.role: c.serial for c in self.cameras}


def load_site_config(path: str | Path) -> SiteConfig:
    """Read and check a site config. Raises :class:`~robot.errors.ConfigError` naming the file and the field."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"site config {path} is a folder; give the site's TOML file")
    if not path.is_file():
        raise ConfigError(
            f"site config {path} does not exist: copy examples/site.example.toml and fill it in"
        )
    tomllib = _tomllib()
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return parse_site_config(data, source=path)


def parse_site_config(data: Mapping[str, Any], *, source: str | Path) -> SiteConfig:
    """Check a site config already parsed from TOML; ``source`` names the file in messages and anchors
    relative paths."""
    src = Path(source)
    where = str(src)
    _no_unknown(where, "", data, _SECTIONS)

    robot_table = _table(where, "robot", data.get("robot"))
    if "host" not in robot_table:
        raise ConfigError(
            f"{where}: [robot] host is missing. Set it to the address of the NUC that runs the Polymetis robot "
            f'server, e.g.\n\n  [robot]\n  host = "<the NUC\'s address>"\n\nThere is no default robot address.'
        )
    robot_fields = {f.name for f in dataclasses.fields(FrankaConfig)} - {*_GRIPPER_KEYS.values(), "ik"}
    _no_unknown(where, "robot", robot_table, (*sorted(robot_fields), "ik"))
    kwargs: dict[str, Any] = {k: _tomlish(v) for k, v in robot_table.items() if k != "ik"}
    if "ik" in robot_table:
        ik_table = _table(where, "robot.ik", robot_table["ik"])
        _no_unknown(where, "robot.ik", ik_table, [f.name for f in dataclasses.fields(IKConfig)])
        kwargs["ik"] = _build(where, "robot.ik", IKConfig, ik_table)
    gripper_table = _table(where, "gripper", data.get("gripper", {}))
    _no_unknown(where, "gripper", gripper_table, tuple(_GRIPPER_KEYS))
    kwargs.update({_GRIPPER_KEYS[k]: v for k, v in gripper_table.items()})
    robot = _build(where, "robot", FrankaConfig, kwargs)

    zed_fields = [f.name for f in dataclasses.fields(ZedConfig)]
    zed_table = _table(where, "zed", data.get("zed", {}))
    _no_unknown(where, "zed", zed_table, zed_fields)
    cameras_list = data.get("cameras", [])
    if not isinstance(cameras_list, list):
        raise ConfigError(f"{where}: cameras must be a list of [[cameras]] tables")
    cameras: list[CameraSpec] = []
    for i, entry in enumerate(cameras_list):
        name = f"cameras[{i}]"
        entry = _table(where, name, entry)
        _no_unknown(where, name, entry, ("serial", "role", *zed_fields))
        for key in ("serial", "role"):
            if key not in entry:
                raise ConfigError(f"{where}: [[cameras]] number {i + 1} has no {key}")
        serial = entry["serial"]
        if isinstance(serial, int):
            serial = str(serial)
        if not isinstance(serial, str) or not serial.strip().isdigit():
            raise ConfigError(
                f"{where}: {name}.serial must be the camera's serial number (digits), got {serial!r}"
            )
        try:
            role = CameraRole(entry["role"])
        except ValueError:
            raise ConfigError(
                f"{where}: {name}.role must be one of {[r.value for r in CameraRole]}, got {entry['role']!r}"
            ) from None
        overrides = {k: v for k, v in entry.items() if k not in ("serial", "role")}
        zed = _build(where, name, ZedConfig, {**zed_table, **overrides})
        cameras.append(CameraSpec(serial=serial.strip(), role=role, zed=zed))
    for attr in ("serial", "role"):
        values = [str(getattr(c, attr).value if attr == "role" else getattr(c, attr)) for c in cameras]
        dupes = sorted({v for v in values if values.count(v) > 1})
        if dupes:
            raise ConfigError(f"{where}: each camera {attr} may appear once, {dupes} appear more than once")

    calibration_file: Path | None = None
    if "calibration" in data:
        calib = _table(where, "calibration", data["calibration"])
        _no_unknown(where, "calibration", calib, ("file",))
        if "file" in calib:
            if not isinstance(calib["file"], str) or not calib["file"].strip():
                raise ConfigError(f"{where}: calibration.file must be a path")
            calibration_file = Path(calib["file"]).expanduser()
            if not calibration_file.is_absolute():
                calibration_file = src.parent / calibration_file

    safety_table = dict(_table(where, "safety", data.get("safety", {})))
    _no_unknown(where, "safety", safety_table, [f.name for f in dataclasses.fields(SafetyConfig)])
    if "polymetis" in safety_table:
        safety_table["polymetis"] = _polymetis_limits(where, safety_table["polymetis"])
    safety = _build(where, "safety", SafetyConfig, safety_table)

    return SiteConfig(
        path=src, robot=robot, cameras=tuple(cameras), calibration_file=calibration_file, safety=safety
    )


def _polymetis_limits(where: str, value: Any) -> PolymetisLimits:
    """``[safety.polymetis]``: a preset (the server's franka_hardware.yaml: fairo's stock file, or DROID's), with
    any :class:`~robot.safety.PolymetisLimits` field overriding it."""
    table = _table(where, "safety.polymetis", value)
    fields = [f.name for f in dataclasses.fields(PolymetisLimits)]
    _no_unknown(where, "safety.polymetis", table, ("preset", *fields))
    preset = table.get("preset", DEFAULT_POLYMETIS_PRESET)
    if preset not in POLYMETIS_PRESETS:
        raise ConfigError(
            f"{where}: [safety.polymetis] preset must be one of {sorted(POLYMETIS_PRESETS)} (the franka_hardware.yaml "
            f"the NUC runs), got {preset!r}"
        )
    base = dataclasses.asdict(POLYMETIS_PRESETS[preset])
    overrides = {k: v for k, v in table.items() if k != "preset"}
    return _build(where, "safety.polymetis", PolymetisLimits, {**base, **overrides})


def _tomllib() -> Any:
    try:
        import tomllib
    except ImportError:  # Python 3.10: the same parser as the tomli package
        try:
            import tomli as tomllib
        except ImportError as exc:
            raise MissingDependencyError(
                "reading the site config on Python 3.10 needs `pip install tomli`"
            ) from exc
    return tomllib


def _table(where: str, name: str, value: Any) -> Mapping[str, Any]:
    if value is None:
        raise ConfigError(f"{where}: the [{name}] section is missing")
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: {name} must be a table ([{name}]), got {type(value).__name__}")
    return value


def _no_unknown(where: str, section: str, table: Mapping[str, Any], allowed: Any) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        place = f"[{section}]" if section else "the top level"
        raise ConfigError(f"{where}: unknown key(s) {unknown} in {place}; allowed: {sorted(allowed)}")


def _tomlish(value: Any) -> Any:
    """TOML arrays become tuples, as the frozen configs expect."""
    if isinstance(value, list):
        return tuple(_tomlish(v) for v in value)
    return value


def _build(where: str, section: str, cls: type, values: Mapping[str, Any]) -> Any:
    kwargs = {k: _tomlish(v) for k, v in values.items()}
    hints = {f.name: f for f in dataclasses.fields(cls)}
    for key, value in kwargs.items():
        default = hints[key].default
        # TOML has one number type per literal: accept an integer where a float is expected, nothing looser.
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            kwargs[key] = float(value)
        elif default is not dataclasses.MISSING and default is not None and not isinstance(default, tuple):
            if type(kwargs[key]) is not type(default) and not (
                isinstance(default, float) and isinstance(value, float)
            ):
                raise ConfigError(
                    f"{where}: [{section}] {key} must be of type {type(default).__name__} (like {default!r}), got {value!r}"
                )
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        message = str(exc)
        prefix = "" if message.startswith(f"{section.split('[')[0].split('.')[0]}.") else f"[{section}] "
        raise ConfigError(f"{where}: {prefix}{message}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: [{section}] {exc}") from None
