"""``fp3 check-hardware`` against the fake Polymetis and ZED SDKs, with a known scene and calibration."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from fakes.fixtures import (  # noqa: F401 - fixtures
    FAKE_THIRD_SERIAL,
    FAKE_WRIST_SERIAL,
    fake_polymetis,
    fake_zed,
    loopback_only,
    write_fake_site,
)
from test_kinematics import dh_flange

from fp3.cli import main as fp3_main
from robot import panda
from robot.geometry import make_pose

THIRD, WRIST = FAKE_THIRD_SERIAL, FAKE_WRIST_SERIAL
# The third-person camera 1.4 m above the base looking straight down; the wrist camera on the flange, looking
# along the flange's z. Each sees a flat wall 1.25 m in front of it.
T_BASE_THIRD = make_pose(np.diag([1.0, -1.0, -1.0]), [0.4, 0.0, 1.4])
T_FLANGE_WRIST = make_pose(np.eye(3), [0.0, 0.0, 0.0])
WALL = 1.25


def _calibration(tmp_path: Path, age_s: float = 600.0) -> None:
    now = time.time()
    cameras = {
        str(THIRD): {"role": "third_person", "T_parent_cam": T_BASE_THIRD.tolist(), "timestamp": now - age_s},
        str(WRIST): {"role": "wrist", "T_parent_cam": T_FLANGE_WRIST.tolist(), "timestamp": now - 7200.0},
    }
    (tmp_path / "calib.json").write_text(json.dumps({"format": "fp3-calibration/1", "cameras": cameras}))


def _read_ply(path: Path) -> np.ndarray:
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    n = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex")))
    rows = np.frombuffer(
        data[end:],
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
        count=n,
    )
    return rows


@pytest.fixture
def rig(fake_polymetis, fake_zed):  # noqa: ANN001, ANN201, F811
    robot = fake_polymetis.register(fake_polymetis.FakeRobotServer())
    gripper = fake_polymetis.register(fake_polymetis.FakeGripperServer())
    gripper.width = 0.04
    fake_zed.add_device(THIRD, wall_depth_m=WALL)
    fake_zed.add_device(WRIST, model=fake_zed.MODEL.ZED_M, wall_depth_m=WALL)
    return robot, gripper, fake_zed


def _run(site: Path, tmp_path: Path, *extra: str, min_fps_fraction: str = "0.05") -> int:
    # The fakes pace themselves on the wall clock, so the rate they reach depends on how loaded this machine is
    # (30-40 of 100 fps with two CPU-bound processes beside the tests): the passing runs ask for little; the
    # rate check itself is tested by asking for more than any machine gives (2x).
    return fp3_main(
        [
            "check-hardware",
            "--config",
            str(site),
            "--duration-s",
            "0.3",
            "--output",
            str(tmp_path / "out" / "fused.ply"),
            "--min-fps-fraction",
            min_fps_fraction,
            *extra,
        ]
    )


def test_check_hardware_reports_everything_and_writes_a_cloud_where_the_walls_are(
    rig, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # noqa: ANN001
    robot_server, _, sl = rig
    _calibration(tmp_path)
    t0 = time.time()
    assert _run(write_fake_site(tmp_path), tmp_path) == 0
    run_s = time.time() - t0  # the age is read during the run, which a loaded machine makes long
    out = capsys.readouterr().out
    assert "127.0.0.1:50051" in out and "gripper width           40.0 mm of 85.0 mm" in out
    assert f"camera {THIRD} (third_person, ZED 2)" in out and f"camera {WRIST} (wrist, ZED Mini)" in out
    fx = sl.HD720_LEFT["fx"] * 168 / 1280
    assert f"fx {fx:.2f}" in out
    ages = {f"{m:.0f} min ago" for m in np.arange(600.0, 600.0 + run_s + 30.0, 1.0) / 60}
    assert "made" in out and any(a in out for a in ages) and "2.0 h ago - OLD" in out
    assert "all checks passed" in out
    # Read-only: not a single command reached the robot.
    assert robot_server.commands == []

    rows = _read_ply(tmp_path / "out" / "fused.ply")
    z = rows["z"].astype(np.float64)
    # Independent ground truth: the third-person wall is at 1.4 - 1.25 m; the wrist camera looks down from the
    # flange at home (Franka's DH), so its wall is 1.25 m below the flange.
    z_third = 1.4 - WALL
    z_wrist = dh_flange(panda.HOME_JOINT_POSITIONS)[2, 3] - WALL
    near_third = np.abs(z - z_third) < 1e-3
    near_wrist = np.abs(z - z_wrist) < 1e-3
    assert np.all(near_third | near_wrist) and near_third.sum() > 100 and near_wrist.sum() > 100
    b, g, r, _ = sl.BGRA
    assert rows["r"][0] == r and rows["g"][0] == g and rows["b"][0] == b
    assert np.all(np.abs(rows["x"]) <= 1.0 + 1e-6) and np.all(
        np.abs(rows["y"]) <= 1.0 + 1e-6
    )  # FP3's crop box


def test_missing_host_is_a_config_error(rig, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: ANN001
    site = write_fake_site(tmp_path)
    site.write_text(site.read_text().replace('host = "127.0.0.1"', ""))
    assert _run(site, tmp_path) == 2
    assert "[robot] host is missing" in capsys.readouterr().err


def test_no_config_given(capsys: pytest.CaptureFixture[str]) -> None:
    assert fp3_main(["check-hardware"]) == 2
    assert "--config" in capsys.readouterr().err


def test_absent_robot_server_fails_first_and_names_it(
    fake_polymetis,  # noqa: F811 - fixture
    fake_zed,  # noqa: F811 - fixture
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _calibration(tmp_path)
    assert _run(write_fake_site(tmp_path), tmp_path) == 1
    err = capsys.readouterr().err
    assert "FAILED" in err and "127.0.0.1:50051" in err and "launch_robot.py" in err


def test_absent_camera_fails_and_names_its_serial(
    rig, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # noqa: ANN001
    _, _, sl = rig
    sl._DEVICES.pop(WRIST)
    _calibration(tmp_path)
    assert _run(write_fake_site(tmp_path), tmp_path) == 1
    err = capsys.readouterr().err
    assert f"camera {WRIST}" in err and "open failed" in err
    assert not sl._DEVICES[THIRD].in_use  # the camera opened before it was closed again


def test_missing_calibration_fails_with_the_file_named(
    rig, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # noqa: ANN001
    assert _run(write_fake_site(tmp_path), tmp_path) == 1
    err = capsys.readouterr().err
    assert "calib.json" in err and "fp3 calibrate" in err
    assert _run(write_fake_site(tmp_path, calibration=False), tmp_path) == 1
    assert "no [calibration] file" in capsys.readouterr().err


def test_slow_camera_fails_the_frame_rate_check(
    rig, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # noqa: ANN001
    _calibration(tmp_path)
    # Asking for more than it can deliver: the fakes run at 100 fps, require 2x that.
    assert _run(write_fake_site(tmp_path), tmp_path, min_fps_fraction="2.0") == 1
    assert f"camera {THIRD} delivers" in capsys.readouterr().err
