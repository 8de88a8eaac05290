"""The pyzed ZED driver against the fake ``pyzed.sl`` (tests/fakes/pyzed/sl.py)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from fakes.fixtures import fake_zed, loopback_only, no_sdks  # noqa: F401 - fixtures

from robot import CameraError, MissingDependencyError
from robot.types import CameraFrame, CameraRole
from robot.zed import ZedCamera, ZedConfig, bgra_to_rgb, depth_to_metres, scale_intrinsics, svo_path

# VGA @ 100 fps keeps the fake's frames small and frequent, so the tests are quick.
FAST = ZedConfig(resolution="VGA", fps=100, open_timeout_s=2.0, max_consecutive_failures=5)


# Unit conversions ----------------------------------------------------------------------------------


def test_depth_units_to_metres_and_invalid_values_by_hand() -> None:
    raw = np.array([[1250.0, np.nan, np.inf], [-np.inf, 0.0, 3.0]], dtype=np.float32)
    d = depth_to_metres(raw, "MILLIMETER")
    assert d.dtype == np.float32
    np.testing.assert_allclose(d[0, 0], 1.25)
    np.testing.assert_allclose(d[1, 2], 0.003)
    assert np.isnan(d[0, 1]) and np.isnan(d[0, 2]) and np.isnan(d[1, 0]) and np.isnan(d[1, 1])
    np.testing.assert_allclose(depth_to_metres(np.array([[2.0]]), "FOOT"), [[0.6096]], rtol=1e-6)
    assert depth_to_metres(np.array([[1.5]]), "METER")[0, 0] == np.float32(1.5)
    with pytest.raises(ValueError, match="unknown depth unit"):
        depth_to_metres(raw, "PARSEC")
    # A new array, never a view of the SDK's buffer.
    assert not np.shares_memory(depth_to_metres(raw, "METER"), raw)


def test_intrinsics_scaling_by_hand() -> None:
    K = np.array([[700.0, 0, 641.5], [0, 701.0, 362.25], [0, 0, 1]])
    half = scale_intrinsics(K, (1280, 720), (640, 360))
    np.testing.assert_allclose(half, [[350.0, 0, 320.75], [0, 350.5, 181.125], [0, 0, 1]])
    anisotropic = scale_intrinsics(K, (1280, 720), (640, 720))
    np.testing.assert_allclose(anisotropic[[0, 1, 0, 1], [0, 1, 2, 2]], [350.0, 701.0, 320.75, 362.25])


def test_bgra_to_rgb() -> None:
    bgra = np.zeros((2, 3, 4), np.uint8)
    bgra[..., 0], bgra[..., 1], bgra[..., 2], bgra[..., 3] = 10, 20, 30, 255
    rgb = bgra_to_rgb(bgra)
    assert rgb.shape == (2, 3, 3) and rgb.flags.c_contiguous
    assert rgb[0, 0].tolist() == [30, 20, 10]


# Opening and reading ----------------------------------------------------------------------------------


def test_open_by_serial_with_metric_units_and_the_configured_modes(fake_zed) -> None:  # noqa: ANN001, F811
    device = fake_zed.add_device(30000001)
    config = ZedConfig(resolution="VGA", fps=100, depth_mode="QUALITY", depth_minimum_distance=0.2,
                       depth_maximum_distance=3.0)
    with ZedCamera("30000001", CameraRole.THIRD_PERSON, config) as cam:
        frame = cam.read()
    init = device.opened_with
    assert init._serial == 30000001
    assert init.coordinate_units is fake_zed.UNIT.METER  # SDK 4.0's default would be millimetres
    assert init.depth_mode is fake_zed.DEPTH_MODE.QUALITY
    assert init.camera_resolution is fake_zed.RESOLUTION.VGA and init.camera_fps == 100
    assert init.depth_minimum_distance == 0.2 and init.depth_maximum_distance == 3.0
    assert init.camera_image_flip is fake_zed.FLIP_MODE.OFF
    assert isinstance(frame, CameraFrame) and frame.serial == "30000001" and frame.role is CameraRole.THIRD_PERSON
    assert not device.in_use  # closed on exit


def test_frame_content_units_intrinsics_and_timestamp(fake_zed) -> None:  # noqa: ANN001, F811
    fake_zed.add_device(30000002, wall_depth_m=1.25, latency_s=0.01)
    t0 = time.monotonic_ns()
    with ZedCamera("30000002", CameraRole.WRIST, FAST) as cam:
        frame = cam.read()
        t1 = time.monotonic_ns()
    assert frame.rgb.shape == (376, 672, 3) and frame.depth.shape == (376, 672)
    b, g, r, _ = fake_zed.BGRA
    assert frame.rgb[100, 100].tolist() == [r, g, b]
    valid = np.isfinite(frame.depth)
    assert valid.sum() == 376 * 672 - 3  # the SDK's NaN, +inf and -inf pixels became NaN
    np.testing.assert_allclose(frame.depth[valid], 1.25)
    p = fake_zed.HD720_LEFT
    sx, sy = 672 / 1280, 376 / 720
    np.testing.assert_allclose(frame.K, [[p["fx"] * sx, 0, p["cx"] * sx], [0, p["fy"] * sy, p["cy"] * sy], [0, 0, 1]])
    # Exposure time on the monotonic clock: before the read returned, and about the fake's 10 ms latency earlier.
    assert t0 - 200_000_000 < frame.timestamp_ns <= t1
    assert not frame.stale and 0 <= frame.age_ns < 100_000_000


def test_retrieve_size_scales_the_intrinsics(fake_zed) -> None:  # noqa: ANN001, F811
    fake_zed.add_device(30000003)
    config = ZedConfig(resolution="VGA", fps=100, retrieve_size=(336, 188))
    with ZedCamera("30000003", CameraRole.WRIST, config) as cam:
        frame = cam.read()
    assert frame.rgb.shape == (188, 336, 3) and frame.depth.shape == (188, 336)
    p = fake_zed.HD720_LEFT
    np.testing.assert_allclose(frame.K[0, 0], p["fx"] * 336 / 1280)
    np.testing.assert_allclose(frame.K[1, 2], p["cy"] * 188 / 720)


def test_reads_return_new_frames_and_never_repeat_while_frames_flow(fake_zed) -> None:  # noqa: ANN001, F811
    fake_zed.add_device(30000004)
    patient = ZedConfig(resolution="VGA", fps=100, read_timeout_s=0.5)  # robust to a loaded test machine
    with ZedCamera("30000004", CameraRole.WRIST, patient) as cam:
        seqs = [cam.read().sequence for _ in range(5)]
    assert seqs == sorted(set(seqs))


def test_read_does_not_block_and_marks_old_frames_stale(fake_zed) -> None:  # noqa: ANN001, F811
    device = fake_zed.add_device(30000005)
    config = ZedConfig(resolution="VGA", fps=100, control_hz=50.0, read_timeout_s=0.01)  # stale after 40 ms
    with ZedCamera("30000005", CameraRole.THIRD_PERSON, config) as cam:
        assert not cam.read().stale
        device.stall()  # frames stop arriving
        frames, longest = [], 0.0
        end = time.monotonic() + 0.4
        while time.monotonic() < end:
            t = time.monotonic()
            frames.append(cam.read())
            longest = max(longest, time.monotonic() - t)
        device.resume()
        time.sleep(0.05)
        fresh = cam.read()
    # The 10 ms timeout plus generous scheduling slack for a loaded machine; a read that waited for the stalled
    # camera would have blocked for the whole 0.4 s.
    assert longest < 0.15
    assert frames[-1].stale and frames[-1].age_ns > 40_000_000
    assert len({f.sequence for f in frames}) <= 2  # the same newest frame, handed out again
    assert not fresh.stale and cam.n_stale > 0


def test_a_few_dropped_or_raising_grabs_are_tolerated(fake_zed) -> None:  # noqa: ANN001, F811
    device = fake_zed.add_device(30000006)
    with ZedCamera("30000006", CameraRole.WRIST, FAST) as cam:
        first = cam.read().sequence
        device.drop_next(3)
        device.raise_next(1)
        time.sleep(0.15)
        frame = cam.read()
        assert frame.sequence > first and cam.failure is None and cam.grab_failures == 4


def _wait_for(predicate, timeout: float = 2.0) -> None:  # noqa: ANN001
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError("condition not reached")
        time.sleep(0.01)


def test_unplugged_camera_is_reported_by_serial_and_the_other_keeps_running(fake_zed) -> None:  # noqa: ANN001, F811
    wrist = fake_zed.add_device(30000007, model=fake_zed.MODEL.ZED_M)
    fake_zed.add_device(30000008)
    with ZedCamera("30000007", CameraRole.WRIST, FAST) as a, ZedCamera("30000008", CameraRole.THIRD_PERSON, FAST) as b:
        a.read(), b.read()
        wrist.unplug()
        _wait_for(lambda: a.failure is not None)
        with pytest.raises(CameraError) as info:
            a.read()
        message = str(info.value)
        assert "30000007" in message and "5 grabs failed in a row" in message and "CAMERA_NOT_DETECTED" in message
        seqs = [b.read().sequence for _ in range(3)]
        assert seqs == sorted(set(seqs)) and b.failure is None
        wrist.plug()  # frames flow again: the report clears
        _wait_for(lambda: a.failure is None)
        assert not a.read().stale


def test_a_camera_raising_on_every_grab_is_reported(fake_zed) -> None:  # noqa: ANN001, F811
    device = fake_zed.add_device(30000009)
    with ZedCamera("30000009", CameraRole.WRIST, FAST) as cam:
        device.raise_next(1000)
        _wait_for(lambda: cam.failure is not None)
        with pytest.raises(CameraError, match="30000009.*grab raised"):
            cam.read()


def test_open_failure_names_the_serial_and_the_cameras_seen(fake_zed) -> None:  # noqa: ANN001, F811
    fake_zed.add_device(30000010)
    cam = ZedCamera("39999999", CameraRole.WRIST, FAST)
    with pytest.raises(CameraError) as info:
        cam.connect()
    assert "39999999" in str(info.value) and "30000010" in str(info.value) and "CAMERA_NOT_DETECTED" in str(info.value)
    assert not cam.is_connected


def test_svo_recording_per_episode(fake_zed, tmp_path: Path) -> None:  # noqa: ANN001, F811
    fake_zed.add_device(30000011)
    with ZedCamera("30000011", CameraRole.THIRD_PERSON, FAST) as cam:
        path = cam.start_recording(svo_path(tmp_path / "episode_0", "30000011"))
        for _ in range(5):
            cam.read()
        assert cam.stop_recording() == path
        lines = path.read_text().splitlines()
    assert path == tmp_path / "episode_0" / "recordings" / "SVO" / "30000011.svo"
    assert lines[0] == "fake SVO H265" and len(lines) - 1 >= 5  # one SVO frame per grab


def test_serial_must_be_digits() -> None:
    from robot.errors import ConfigError

    with pytest.raises(ConfigError, match="digits"):
        ZedCamera("ZED-1", CameraRole.WRIST)


def test_missing_pyzed_gives_an_install_hint(no_sdks) -> None:  # noqa: ANN001, F811
    with pytest.raises(MissingDependencyError, match="get_python_api.py"):
        ZedCamera("30000012", CameraRole.WRIST, FAST).connect()


def test_a_camera_that_opens_but_never_delivers_fails_connect_and_is_closed(fake_zed) -> None:  # noqa: ANN001, F811
    device = fake_zed.add_device(30000013)
    device.drop_next(10_000)
    cam = ZedCamera("30000013", CameraRole.WRIST, FAST)
    with pytest.raises(CameraError, match="30000013.*grabs failed in a row"):
        cam.connect()
    assert not cam.is_connected and not device.in_use
