"""fp3 check-hardware: connect to the robot, gripper and cameras a site config names, report, save one fused cloud.

It checks, in order, and stops with a non-zero exit status and a clear message at the first thing that is wrong:
the site config; the Polymetis robot server (joint positions and velocities, the flange pose by forward
kinematics); the gripper server (finger width); each ZED (serial, model, resolution, intrinsics, the frame rate
achieved over a few seconds, the share of valid depth); the calibration of each camera (its age); and finally one
fused point cloud of every camera in the robot's base frame, written as a ``.ply`` file. The robot is connected
read-only: no controller is started and nothing is commanded.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: exit status when the site config itself is wrong; 1 is a hardware check that failed
CONFIG_ERROR = 2


@dataclasses.dataclass(frozen=True)
class Config:
    config: str = ""
    """site config (TOML), e.g. site.toml; see examples/site.example.toml"""
    duration_s: float = 3.0
    """seconds over which each camera's frame rate is measured"""
    min_fps_fraction: float = 0.5
    """fail when a camera delivers less than this fraction of its configured frame rate"""
    output: str = "outputs/check-hardware/fused.ply"
    """where the fused point cloud (base frame, metres, colour) is written"""
    points_per_view: int = 20000
    """points kept per camera in the fused cloud (farthest point sampling; FP3 itself uses 4000)"""
    max_calibration_age_h: float = 1.0
    """a calibration older than this is reported as old (DROID's threshold: one hour)"""


class CheckFailed(Exception):
    """One check failed; the message says what and what to check."""


def _say(line: str = "") -> None:
    print(line, flush=True)


def _fmt(values: Any, digits: int = 3) -> str:
    return "[" + ", ".join(f"{v:+.{digits}f}" for v in np.asarray(values, dtype=float).ravel()) + "]"


def main(config: Config) -> int:
    from robot.errors import ConfigError, MissingDependencyError, RobotError
    from robot.site_config import load_site_config

    if not config.config:
        print(
            "fp3 check-hardware: give the site config with --config site.toml "
            "(copy examples/site.example.toml and fill it in)",
            file=sys.stderr,
        )
        return CONFIG_ERROR
    try:
        site = load_site_config(config.config)
    except ConfigError as exc:
        print(f"fp3 check-hardware: {exc}", file=sys.stderr)
        return CONFIG_ERROR
    _say(f"site config: {site.path}")

    devices: list[Any] = []
    try:
        _check(site, config, devices)
    except (CheckFailed, RobotError, MissingDependencyError) as exc:
        print(f"\nfp3 check-hardware: FAILED: {exc}", file=sys.stderr)
        return 1
    finally:
        for device in reversed(devices):
            try:
                device.disconnect()
            except Exception as exc:  # noqa: BLE001 - report, keep closing the others
                log.warning("while disconnecting %s: %s", getattr(device, "name", device), exc)
    _say("\nall checks passed")
    return 0


def _check(site: Any, config: Config, devices: list[Any]) -> None:
    # Robot and gripper -----------------------------------------------------------------------------
    _say(f"\nrobot: Polymetis at {site.robot.robot_address}, gripper at {site.robot.gripper_address}")
    robot = site.make_robot(read_only=True)
    robot.connect()
    devices.append(robot)
    state = robot.state()
    c = state.cartesian_position
    _say(f"  joint positions (rad)   {_fmt(state.joint_positions)}")
    _say(f"  joint velocities (rad/s){_fmt(state.joint_velocities)}")
    _say(f"  flange xyz (m)          {_fmt(c[:3])}  euler xyz (rad) {_fmt(c[3:])}")
    width = robot.max_width * (1.0 - state.gripper_position)
    _say(
        f"  gripper width           {width * 1000:.1f} mm of {robot.max_width * 1000:.1f} mm "
        f"(position {state.gripper_position:.3f}, 0 open)"
    )

    # Cameras ---------------------------------------------------------------------------------------
    if not site.cameras:
        raise CheckFailed(f"{site.path} names no camera: add a [[cameras]] table per ZED (serial and role)")
    cameras = []
    for camera in site.make_cameras():
        camera.connect()
        devices.append(camera)
        cameras.append(camera)
    counts0 = {cam.serial: cam.frames_captured for cam in cameras}
    t0 = time.monotonic()
    time.sleep(config.duration_s)
    elapsed = time.monotonic() - t0
    for cam in cameras:
        frame = cam.read()
        fps = (cam.frames_captured - counts0[cam.serial]) / elapsed
        valid = float(np.mean(np.isfinite(frame.depth)))
        K = cam.K
        _say(f"\ncamera {cam.serial} ({cam.role.value}, {cam.model})")
        _say(
            f"  sensor {cam.sensor_size[0]}x{cam.sensor_size[1]} @ {cam.sensor_fps:.0f} fps, "
            f"depth {cam.config.depth_mode}, retrieved at {frame.width}x{frame.height}"
        )
        _say(
            f"  intrinsics (left, rectified): fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f}"
        )
        _say(
            f"  achieved {fps:.1f} fps over {elapsed:.1f} s ({cam.grab_failures} failed grabs), "
            f"valid depth {valid * 100:.0f}% of pixels, newest frame {frame.age_ns / 1e6:.0f} ms old"
        )
        if fps < config.min_fps_fraction * cam.config.fps:
            raise CheckFailed(
                f"camera {cam.serial} delivers {fps:.1f} fps, less than {config.min_fps_fraction:.0%} of the "
                f"{cam.config.fps} fps asked for: check its USB link (directly into the workstation, no hub) or "
                f"lower the resolution/fps in {site.path}"
            )
        if valid == 0.0:
            raise CheckFailed(f"camera {cam.serial} reports no valid depth at all: is the lens covered?")

    # Calibration -----------------------------------------------------------------------------------
    mounts = _calibration(site, config, cameras)

    # One fused point cloud ---------------------------------------------------------------------------
    from fp3.perception import PerceptionConfig, cloud_from_frame

    state = robot.state()
    clouds = []
    for cam in cameras:
        frame = cam.read()
        T_base_cam = mounts[cam.serial].T_base_cam(state.T_base_flange)
        view = cloud_from_frame(frame, T_base_cam, PerceptionConfig(n_points=config.points_per_view))
        _say(
            f"  cloud of {cam.serial} ({cam.role.value}): {view.n_valid} points inside the workspace crop "
            f"({view.n_in_box} before sampling)"
        )
        if view.n_valid == 0:
            raise CheckFailed(
                f"no point of camera {cam.serial} lands inside the crop box around the robot: its extrinsics in "
                f"{site.calibration_file} are probably wrong (or for another camera); recalibrate"
            )
        clouds.append(view.points[: view.n_valid])
    fused = np.concatenate(clouds, axis=0)
    path = write_ply(config.output, fused)
    _say(f"\nfused point cloud: {fused.shape[0]} points (base frame) -> {path}")


def _calibration(site: Any, config: Config, cameras: list[Any]) -> dict[str, Any]:
    from calibration.errors import CalibrationError
    from calibration.store import CalibrationStore

    _say("\ncalibration:")
    if site.calibration_file is None:
        raise CheckFailed(
            f"{site.path} has no [calibration] file: calibrate the cameras (fp3 calibrate) and set it"
        )
    try:
        store = CalibrationStore.load(site.calibration_file)
    except CalibrationError as exc:
        raise CheckFailed(str(exc)) from None
    now = time.time()
    mounts = {}
    for cam in cameras:
        try:
            entry = store.entry(cam.role, cam.serial)
        except CalibrationError as exc:
            raise CheckFailed(
                f"{exc} (the site config names camera {cam.serial} as {cam.role.value})"
            ) from None
        age_h = entry.age_s(now) / 3600
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(entry.timestamp))
        note = (
            " - OLD: recalibrate if the camera may have moved" if age_h > config.max_calibration_age_h else ""
        )
        _say(
            f"  {cam.serial} ({cam.role.value}, parent {entry.parent}): made {when}, {_age(age_h)} ago{note}"
        )
        mounts[cam.serial] = entry.mount(source=f"calibration:{site.calibration_file}#{cam.serial}")
    return mounts


def _age(hours: float) -> str:
    if hours < 1:
        return f"{hours * 60:.0f} min"
    if hours < 48:
        return f"{hours:.1f} h"
    return f"{hours / 24:.1f} days"


def write_ply(path: str | Path, cloud: np.ndarray) -> Path:
    """Write an (N, 6) cloud (xyz metres, rgb in [0, 1]) as a binary little-endian PLY; returns the path."""
    path = Path(path)
    cloud = np.asarray(cloud, dtype=np.float32)
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise ValueError(f"cloud must be (N, 6), got {cloud.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = np.empty(
        cloud.shape[0],
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")],
    )
    for i, name in enumerate(("x", "y", "z")):
        rows[name] = cloud[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        rows[name] = np.clip(np.round(cloud[:, 3 + i] * 255.0), 0, 255).astype(np.uint8)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment fp3 check-hardware: base frame, metres\n"
        f"element vertex {cloud.shape[0]}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(rows.tobytes())
    return path
