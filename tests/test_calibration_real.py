"""``fp3 calibrate run --robot real`` against the fake Polymetis and ZED SDKs: the plumbing to the real drivers."""

from __future__ import annotations

from fakes.fixtures import (  # noqa: F401 - fixtures
    FAKE_THIRD_SERIAL,
    FAKE_WRIST_SERIAL,
    fake_polymetis,
    fake_zed,
    loopback_only,
    write_fake_site,
)

from fp3.cli import main as fp3_main

THIRD, WRIST = FAKE_THIRD_SERIAL, FAKE_WRIST_SERIAL


def test_real_run_without_the_board_in_view_is_refused_and_saves_nothing(
    fake_polymetis,  # noqa: F811 - fixture
    fake_zed,  # noqa: F811
    tmp_path,
    capsys,
):
    robot = fake_polymetis.register(fake_polymetis.FakeRobotServer())
    fake_polymetis.register(fake_polymetis.FakeGripperServer())
    fake_zed.add_device(THIRD, wall_depth_m=1.25)  # a blank wall: no board anywhere
    fake_zed.add_device(WRIST, model=fake_zed.MODEL.ZED_M, wall_depth_m=1.25)
    rc = fp3_main(
        [
            "calibrate",
            "run",
            "--robot",
            "real",
            "--config",
            str(write_fake_site(tmp_path)),
            "--camera",
            "third_person",
            "--yes",
            "--settle-s",
            "0.07",
        ]
    )
    captured = capsys.readouterr()
    assert rc == 1, captured.out + captured.err
    assert f"third_person camera ({THIRD})" in captured.err and "board is not usable" in captured.err
    assert "no ChArUco corners" in captured.err
    assert not (tmp_path / "calib.json").exists()
    del robot


def test_real_run_needs_a_site_config(capsys):
    assert fp3_main(["calibrate", "run", "--robot", "real"]) == 2
    assert "--config" in capsys.readouterr().err


def test_real_run_asks_before_moving(fake_polymetis, fake_zed, tmp_path, capsys, monkeypatch):  # noqa: F811
    monkeypatch.setattr("builtins.input", lambda prompt="": "n")
    rc = fp3_main(
        [
            "calibrate",
            "run",
            "--robot",
            "real",
            "--config",
            str(write_fake_site(tmp_path)),
            "--camera",
            "wrist",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 1 and "will move by itself" in out and "nothing was done" in out


def test_real_verify_reads_once_moves_nothing_and_reports(fake_polymetis, fake_zed, tmp_path, capsys):  # noqa: F811
    import time

    import numpy as np

    from calibration.store import FORMAT
    from robot.geometry import make_pose

    robot = fake_polymetis.register(fake_polymetis.FakeRobotServer())
    fake_polymetis.register(fake_polymetis.FakeGripperServer())
    fake_zed.add_device(THIRD, wall_depth_m=1.25)
    fake_zed.add_device(WRIST, model=fake_zed.MODEL.ZED_M, wall_depth_m=1.25)
    import json

    cameras = {
        str(THIRD): {
            "role": "third_person",
            "T_parent_cam": make_pose(np.diag([1.0, -1, -1]), [0.4, 0, 1.4]).tolist(),
            "timestamp": time.time() - 3 * 3600,
        },
        str(WRIST): {"role": "wrist", "T_parent_cam": np.eye(4).tolist(), "timestamp": time.time()},
    }
    (tmp_path / "calib.json").write_text(json.dumps({"format": FORMAT, "cameras": cameras}))
    rc = fp3_main(["calibrate", "verify", "--robot", "real", "--config", str(write_fake_site(tmp_path))])
    out = capsys.readouterr().out
    assert "warning: the third_person calibration" in out and "3.0 h old" in out
    # a flat wall 1.25 m away: no cloud point is near the gripper, and the report says so; nothing could be
    # verified, so nothing passes
    assert "no third_person cloud point lies near the gripper model" in out
    assert rc == 1, out
    import re

    assert "third_person: FAIL" in out
    assert re.search(r"not verified: \d+ of its cloud points lie on the robot \(< 500\)", out), out
    assert "verify: FAIL" in out
    assert robot.commands == []
