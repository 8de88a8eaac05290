"""Connecting twice, using a disconnected device, and bad configs give clear errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from robot import (
    Action,
    CameraRole,
    ConfigError,
    DeviceAlreadyConnectedError,
    DeviceNotConnectedError,
    EnvConfig,
    RobotEnv,
    RobotFaultError,
)
from robot.sim import SimCameraConfig, TwinConfig


def test_imports_do_not_load_any_hardware_sdk():
    import calibration  # noqa: F401
    import fp3  # noqa: F401
    import robot  # noqa: F401
    import teleop  # noqa: F401
    import viewer  # noqa: F401

    for sdk in ("polymetis", "pyzed", "oculus_reader", "gym_hil"):
        assert sdk not in sys.modules


def test_connect_twice_and_use_after_disconnect(twin):
    twin.reset()
    robot = twin.robot
    robot.connect()
    with pytest.raises(DeviceAlreadyConnectedError, match="already connected"):
        robot.connect()
    robot.disconnect()
    with pytest.raises(DeviceNotConnectedError, match="not connected"):
        robot.state()
    with pytest.raises(DeviceNotConnectedError):
        robot.command(Action(np.eye(4), 0.0))
    camera = twin.cameras[0]
    with pytest.raises(DeviceNotConnectedError, match=camera.serial):
        camera.read()


def test_env_disconnects_everything_on_exit(twin):
    with twin.env() as env:
        assert all(d.is_connected for d in [env.robot, *env.cameras])
    assert not any(d.is_connected for d in [env.robot, *env.cameras])


def test_stop_latches_and_home_is_refused_until_release(twin):
    twin.reset()
    with twin.env(roles=()) as env:
        start = env.robot.state().T_base_flange
        env.robot.stop("test")
        target = start.copy()
        target[0, 3] += 0.05
        report = env.step(Action(target, 0.0))
        assert report.refused is not None
        with pytest.raises(RobotFaultError, match="stop is latched"):
            env.robot.home()
        assert np.linalg.norm(env.robot.state().T_base_flange[:3, 3] - start[:3, 3]) < 0.002
        env.robot.release_stop()
        assert env.step(Action(target, 0.0)).refused is None


@pytest.mark.parametrize(
    "make",
    [
        lambda: SimCameraConfig(width=4, height=180),
        lambda: SimCameraConfig(min_depth=2.0, max_depth=1.0),
        lambda: EnvConfig(control_hz=0),
        lambda: TwinConfig(width=10_000),
    ],
)
def test_bad_configs_are_rejected(make):
    with pytest.raises(ConfigError):
        cfg = make()
        if isinstance(cfg, TwinConfig):
            from robot.sim import Twin

            Twin(cfg)


def test_env_requires_extrinsics_for_every_camera(twin):
    with pytest.raises(ConfigError, match="no extrinsics"):
        RobotEnv(
            robot=twin.robot, cameras=twin.cameras, mounts={CameraRole.WRIST: twin.mounts[CameraRole.WRIST]}
        )
    with pytest.raises(ConfigError, match="once"):
        RobotEnv(robot=twin.robot, cameras=[twin.cameras[0], twin.cameras[0]], mounts=twin.mounts)
