"""The TOML site config: what it accepts, and the message of everything it refuses."""

from __future__ import annotations

from pathlib import Path

import pytest

from robot.errors import ConfigError
from robot.site_config import load_site_config
from robot.types import CameraRole

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "site.example.toml"

MINIMAL = """
[robot]
host = "127.0.0.1"

[[cameras]]
serial = "20000001"
role = "third_person"

[[cameras]]
serial = "20000002"
role = "wrist"
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "site.toml"
    path.write_text(text)
    return path


def test_minimal_config_gets_the_documented_defaults(tmp_path: Path) -> None:
    site = load_site_config(_write(tmp_path, MINIMAL))
    assert site.robot.host == "127.0.0.1" and site.robot.port == 50051
    assert site.robot.gripper_address == "127.0.0.1:50052"
    assert [(c.serial, c.role) for c in site.cameras] == [
        ("20000001", CameraRole.THIRD_PERSON),
        ("20000002", CameraRole.WRIST),
    ]
    assert site.cameras[0].zed.resolution == "HD720" and site.cameras[0].zed.depth_minimum_distance == 0.1
    assert site.calibration_file is None
    assert site.camera("wrist").serial == "20000002"


def test_the_example_file_is_complete_but_its_placeholder_host_is_refused() -> None:
    with pytest.raises(ConfigError) as info:
        load_site_config(EXAMPLE)
    assert "site.example.toml" in str(info.value) and "placeholder" in str(info.value)


def test_the_example_file_parses_once_the_host_is_filled_in(tmp_path: Path) -> None:
    text = EXAMPLE.read_text().replace('"ROBOT_HOST_HERE"', '"127.0.0.1"')
    site = load_site_config(_write(tmp_path, text))
    assert site.robot.Kq == (40.0, 30.0, 50.0, 25.0, 35.0, 25.0, 10.0)
    # The per-camera override of the example: the ZED 2 sees nothing closer than 0.3 m.
    assert site.camera("third_person").zed.depth_minimum_distance == 0.3
    assert site.camera("wrist").zed.depth_minimum_distance == 0.1
    assert site.calibration_file == tmp_path / "calibration.json"


def test_missing_robot_host_says_where_to_set_it(tmp_path: Path) -> None:
    path = _write(tmp_path, MINIMAL.replace('host = "127.0.0.1"', "port = 50051"))
    with pytest.raises(ConfigError) as info:
        load_site_config(path)
    message = str(info.value)
    assert str(path) in message and "[robot] host" in message and "no default" in message


def test_missing_robot_section(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"\[robot\] section is missing"):
        load_site_config(_write(tmp_path, "[gripper]\nport = 50052\n"))


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_site_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_site_config(_write(tmp_path, "[robot\nhost = 1"))


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (("[robot]", '[robot]\nhots = "x"'), r"unknown key\(s\) \['hots'\] in \[robot\]"),
        (("[robot]", "[rbot]\nx = 1\n[robot]"), r"unknown key\(s\) \['rbot'\] in the top level"),
        (('role = "wrist"', 'role = "elbow"'), r"cameras\[1\]\.role must be one of"),
        (('role = "wrist"', 'role = "third_person"'), r"each camera role may appear once"),
        (('serial = "20000002"', 'serial = "20000001"'), r"each camera serial may appear once"),
        (('serial = "20000002"', 'serial = "ZED-2"'), r"serial must be the camera's serial number"),
        (('host = "127.0.0.1"', 'host = "127.0.0.1"\nport = "50051"'), r"\[robot\] port must be of type int"),
        (('host = "127.0.0.1"', 'host = "127.0.0.1"\nport = 99999'), r"robot\.port must be a TCP port"),
        (('host = "127.0.0.1"', 'host = "127.0.0.1"\nKq = [1, 2, 3]'), r"robot\.Kq must be 7 finite numbers"),
        (('role = "wrist"', 'role = "wrist"\nfps = 45'), r"cameras\.fps must be 15, 30, 60 or 100"),
        (('role = "wrist"', 'role = "wrist"\ndepth_mode = "MAGIC"'), r"cameras\.depth_mode must be one of"),
        (('host = "127.0.0.1"', 'host = ""'), r"robot\.host is not set"),
    ],
)
def test_bad_values_name_the_file_and_the_field(tmp_path: Path, edit: tuple[str, str], expected: str) -> None:
    path = _write(tmp_path, MINIMAL.replace(*edit, 1))
    with pytest.raises(ConfigError, match=expected) as info:
        load_site_config(path)
    assert str(path) in str(info.value)


def test_gripper_section_and_safety_overrides(tmp_path: Path) -> None:
    text = (
        MINIMAL
        + """
[gripper]
host = "localhost"
port = 50062
speed = 0.08

[safety]
workspace_min = [0.2, -0.5, 0.1]
workspace_max = [0.8, 0.5, 0.9]
max_translation_per_tick = 0.05

[calibration]
file = "/abs/calib.json"
"""
    )
    site = load_site_config(_write(tmp_path, text))
    assert site.robot.gripper_address == "localhost:50062" and site.robot.gripper_speed == 0.08
    assert site.safety.workspace_min == (0.2, -0.5, 0.1) and site.safety.max_translation_per_tick == 0.05
    assert site.calibration_file == Path("/abs/calib.json")


def test_bad_safety_override_is_refused(tmp_path: Path) -> None:
    text = MINIMAL + "\n[safety]\nworkspace_min = [0.9, 0.0, 0.0]\nworkspace_max = [0.5, 1.0, 1.0]\n"
    with pytest.raises(ConfigError, match="workspace_min"):
        load_site_config(_write(tmp_path, text))


def test_ik_subtable(tmp_path: Path) -> None:
    text = MINIMAL.replace(
        'host = "127.0.0.1"', 'host = "127.0.0.1"\n[robot.ik]\ndamping = 0.1\nmax_iterations = 20'
    )
    site = load_site_config(_write(tmp_path, text))
    assert site.robot.ik.damping == 0.1 and site.robot.ik.max_iterations == 20


def test_site_builds_its_drivers_without_touching_hardware(tmp_path: Path) -> None:
    from robot.franka import FrankaRobot
    from robot.zed import ZedCamera

    site = load_site_config(_write(tmp_path, MINIMAL + "\n[safety]\nmax_translation_per_tick = 0.05\n"))
    robot = site.make_robot(read_only=True)
    assert isinstance(robot, FrankaRobot) and robot.read_only and not robot.is_connected
    assert robot.config is site.robot and robot.safety.config.max_translation_per_tick == 0.05
    cams = site.make_cameras()
    assert all(isinstance(c, ZedCamera) and not c.is_connected for c in cams)
    assert [(c.serial, c.role) for c in cams] == [
        ("20000001", CameraRole.THIRD_PERSON),
        ("20000002", CameraRole.WRIST),
    ]
    assert site.serials == {CameraRole.THIRD_PERSON: "20000001", CameraRole.WRIST: "20000002"}
