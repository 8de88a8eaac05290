"""The pyzed ZED driver against the fake ``pyzed.sl`` (tests/fakes/pyzed/sl.py).

Every test whose outcome depends on time steps the fake cameras and reads them on a :class:`fakes.clock.FakeClock`
(``stepped``): a frame exists when the test delivers it, and ages only when the test advances the clock. Waiting
is only ever for a condition (a frame captured, a failure reported), with a generous deadline that is not part of
any assertion. Tests marked with the ``capture`` fixture run once with the camera grabbed by a thread of the test
process and once by a capture process (the fake's hub gives the child the test's devices and clock).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from fakes.fixtures import fake_zed, loopback_only, no_sdks  # noqa: F401 - fixtures

from robot import CameraError, MissingDependencyError
from robot.types import CameraFrame, CameraRole
from robot.zed import ZedCamera, ZedConfig, bgra_to_rgb, depth_to_metres, scale_intrinsics, svo_path

# VGA @ 100 fps keeps the fake's frames small and frequent, so the tests are quick. A thread unless a test says
# otherwise: a capture process costs an interpreter start.
FAST = ZedConfig(resolution="VGA", fps=100, open_timeout_s=10.0, max_consecutive_failures=5, capture="thread")


@pytest.fixture(params=["thread", "process"])
def capture(request) -> str:  # noqa: ANN001
    """Run the test with the camera grabbed by a thread, then by a capture process."""
    return request.param


def fast(capture: str, **changes) -> ZedConfig:  # noqa: ANN003
    return dataclasses.replace(FAST, capture=capture, **changes)


def _wait_for(predicate, timeout: float = 10.0) -> None:  # noqa: ANN001
    """Wait for a condition; the deadline only keeps a broken test from hanging."""
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError("condition not reached")
        time.sleep(0.002)


@pytest.fixture
def stepped(fake_zed):  # noqa: ANN001, ANN201, F811
    """``(clock, open_camera)``: ``open_camera(serial, ...)`` is a context manager that yields a connected
    (device, camera) pair, both on ``clock``, with the camera's first frame delivered."""
    from fakes.clock import FakeClock

    clock = FakeClock()

    @contextlib.contextmanager
    def open_camera(
        serial: int, config: ZedConfig = FAST, role: CameraRole = CameraRole.WRIST, **device_kwargs
    ) -> Iterator[tuple]:  # noqa: ANN003
        device = fake_zed.add_device(serial, clock=clock, **device_kwargs)
        cam = ZedCamera(str(serial), role, config, clock=clock, wall_clock=clock)
        device.deliver(1)
        cam.connect()
        try:
            yield device, cam
        finally:
            device.release()  # the capture thread may sit in a grab waiting for a frame
            cam.disconnect()

    return clock, open_camera


def _grabs(cam: ZedCamera) -> int:
    return cam.frames_captured + cam.grab_failures + cam.frames_rejected


def step(device, cam: ZedCamera, n: int = 1) -> None:  # noqa: ANN001
    """Deliver ``n`` frames, one at a time, each handled by the driver (used, failed or rejected) before the next."""
    for _ in range(n):
        done = _grabs(cam) + 1
        device.deliver(1)
        _wait_for(lambda done=done: _grabs(cam) >= done)


def while_stepping(device, cam: ZedCamera, fn: Callable[[], object]) -> object:  # noqa: ANN001
    """Run ``fn`` (which the capture thread serves between two grabs) with exactly one frame grabbed before it
    is served; returns its result. Deterministic: ``fn``'s request is queued while the capture thread is blocked
    in a grab, so the thread grabs the one frame stepped, then serves the request before its next grab."""
    _wait_for(lambda: device.grabs_waiting > 0)
    out: list = []
    errors: list = []
    worker = threading.Thread(target=lambda: _capture(fn, out, errors), daemon=True)
    worker.start()
    # The camera's request queue is private; a test peeking at it is how it knows the request is in.
    _wait_for(lambda: cam._requests.qsize() > 0 or not worker.is_alive())
    step(device, cam)
    worker.join(timeout=5.0)
    assert not worker.is_alive(), "the capture thread did not serve the request after its grab"
    if errors:
        raise errors[0]
    return out[0]


def _capture(fn, out: list, errors: list) -> None:  # noqa: ANN001
    try:
        out.append(fn())
    except BaseException as exc:  # noqa: BLE001
        errors.append(exc)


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
    config = ZedConfig(
        resolution="VGA",
        fps=100,
        depth_mode="QUALITY",
        depth_minimum_distance=0.2,
        depth_maximum_distance=3.0,
    )
    with ZedCamera("30000001", CameraRole.THIRD_PERSON, dataclasses.replace(config, capture="thread")) as cam:
        frame = cam.read()
    init = device.opened_with
    assert init._serial == 30000001
    assert init.coordinate_units is fake_zed.UNIT.METER  # SDK 4.0's default would be millimetres
    assert init.depth_mode is fake_zed.DEPTH_MODE.QUALITY
    assert init.camera_resolution is fake_zed.RESOLUTION.VGA and init.camera_fps == 100
    assert init.depth_minimum_distance == 0.2 and init.depth_maximum_distance == 3.0
    assert init.camera_image_flip is fake_zed.FLIP_MODE.OFF
    assert init.depth_stabilization == 0  # explicit (DROID's), not the SDK's version-dependent default
    assert (
        isinstance(frame, CameraFrame)
        and frame.serial == "30000001"
        and frame.role is CameraRole.THIRD_PERSON
    )
    assert not device.in_use  # closed on exit


def test_frame_content_units_intrinsics_and_timestamp(stepped, capture: str) -> None:  # noqa: ANN001
    clock, open_camera = stepped
    with open_camera(30000002, fast(capture), wall_depth_m=1.25, latency_s=0.01) as (device, cam):
        assert cam.capture_mode == capture
        clock.advance(0.5)
        t_grab = clock()
        step(device, cam)
        frame = cam.read()
    assert frame.rgb.shape == (376, 672, 3) and frame.depth.shape == (376, 672)
    b, g, r, _ = stepped_bgra()
    assert frame.rgb[100, 100].tolist() == [r, g, b]
    valid = np.isfinite(frame.depth)
    assert valid.sum() == 376 * 672 - 3  # the SDK's NaN, +inf and -inf pixels became NaN
    np.testing.assert_allclose(frame.depth[valid], 1.25)
    p = stepped_hd720()
    sx, sy = 672 / 1280, 376 / 720
    np.testing.assert_allclose(
        frame.K, [[p["fx"] * sx, 0, p["cx"] * sx], [0, p["fy"] * sy, p["cy"] * sy], [0, 0, 1]]
    )
    # The IMAGE timestamp is the extraction; the capture is estimated 2.5 frames (25 ms at 100 fps) before it,
    # as DROID does. (The fake's true exposure was 10 ms before the extraction: an estimate, not a measurement.)
    assert frame.received_ns == t_grab
    assert frame.sdk_timestamp_ns == t_grab  # the SDK's own number (its wall clock: the fake's is this one)
    assert frame.timestamp_ns == t_grab - 25_000_000
    assert device.exposure_ns == t_grab - 10_000_000
    assert frame.age_ns == 25_000_000 and not frame.stale


def stepped_bgra() -> tuple[int, int, int, int]:
    from fakes.pyzed import sl

    return sl.BGRA


def stepped_hd720() -> dict[str, float]:
    from fakes.pyzed import sl

    return sl.HD720_LEFT


def test_retrieve_size_scales_the_intrinsics(stepped) -> None:  # noqa: ANN001
    _, open_camera = stepped
    config = ZedConfig(resolution="VGA", fps=100, retrieve_size=(336, 188), open_timeout_s=10.0)
    with open_camera(30000003, config) as (_, cam):
        frame = cam.read()
    assert frame.rgb.shape == (188, 336, 3) and frame.depth.shape == (188, 336)
    p = stepped_hd720()
    np.testing.assert_allclose(frame.K[0, 0], p["fx"] * 336 / 1280)
    np.testing.assert_allclose(frame.K[1, 2], p["cy"] * 188 / 720)


def test_reads_return_new_frames_and_never_repeat_while_frames_flow(stepped, capture: str) -> None:  # noqa: ANN001
    _, open_camera = stepped
    with open_camera(30000004, fast(capture)) as (device, cam):
        seqs = [cam.read().sequence]
        for _ in range(5):
            step(device, cam)
            seqs.append(cam.read().sequence)
    assert seqs == [1, 2, 3, 4, 5, 6]


def test_read_does_not_block_and_marks_old_frames_stale(stepped) -> None:  # noqa: ANN001
    clock, open_camera = stepped
    config = fast("thread", control_hz=50.0, read_timeout_s=0.01)  # stale after 40 ms
    with open_camera(30000005, config, role=CameraRole.THIRD_PERSON) as (device, cam):
        first = cam.read()
        assert not first.stale and first.age_ns == 25_000_000  # 2.5 frames at 100 fps
        clock.advance(0.030)  # no new frame for 30 ms more: 55 ms old
        t = time.monotonic()
        again = [cam.read() for _ in range(3)]
        waited = time.monotonic() - t
        clock.advance(0.5)
        step(device, cam)
        fresh = cam.read()
    # A read that waited for the next frame would wait for ever here (none is delivered); three reads of 10 ms.
    assert waited < 2.0
    assert all(f.sequence == first.sequence and f.stale and f.age_ns == 55_000_000 for f in again)
    assert not fresh.stale and fresh.sequence == first.sequence + 1 and cam.n_stale == 3


def test_a_few_dropped_or_raising_grabs_are_tolerated(stepped, capture: str) -> None:  # noqa: ANN001
    _, open_camera = stepped
    with open_camera(30000006, fast(capture)) as (device, cam):
        first = cam.read().sequence
        device.drop_next(3)
        device.raise_next(1)
        step(device, cam, 4)
        assert cam.grab_failures == 4 and cam.failure is None
        step(device, cam)
        frame = cam.read()
        assert frame.sequence == first + 1 and cam.failure is None


@pytest.mark.parametrize(
    "code, sdk",
    [
        ("CONFIGURATION_FALLBACK", "4.2.0"),
        ("SENSORS_DATA_REQUIRED", "4.2.0"),
        ("POTENTIAL_CALIBRATION_ISSUE", "5.4.0"),
        ("SENSOR_CONFIGURATION_CHANGED", "5.4.0"),
    ],
)
def test_warnings_that_come_with_a_good_frame_mark_it(stepped, code: str, sdk: str) -> None:  # noqa: ANN001
    from fakes.pyzed import sl

    sl.SDK_VERSION = sdk
    _, open_camera = stepped
    with open_camera(30000014, fast("thread", max_consecutive_failures=2)) as (device, cam):
        first = cam.read().sequence
        device.warn_next(3, getattr(sl.ERROR_CODE, code))
        step(device, cam, 3)
        frame = cam.read()
        assert cam.failure is None and cam.grab_failures == 0 and cam.grab_warnings == 3
        assert cam.frames_rejected == 0
        assert frame.sequence == first + 3 and frame.warning == code
        assert np.isfinite(frame.depth).sum() > 0
        step(device, cam)
        assert cam.read().warning == ""


@pytest.mark.parametrize("code", ["CORRUPTED_FRAME", "CAMERA_REBOOTING"])
def test_frames_flagged_corrupted_or_rebooting_never_come_back_as_new_frames(  # noqa: ANN001
    stepped, capture: str, code: str
) -> None:
    """Issue 26, item 5: the last good frame stays the newest, ages and goes stale; a run of them is reported."""
    from fakes.pyzed import sl

    clock, open_camera = stepped
    config = fast(capture, max_consecutive_failures=4, control_hz=50.0)  # stale after 40 ms
    with open_camera(30000018, config) as (device, cam):
        # The SDK checks images and returns from a reboot only when asked: it is asked.
        assert device.opened_with.enable_image_validity_check
        assert device.opened_with.async_grab_camera_recovery
        good = cam.read()
        device.warn_next(3, getattr(sl.ERROR_CODE, code))
        clock.advance(0.05)
        step(device, cam, 3)
        again = cam.read()
        assert cam.frames_rejected == 3 and cam.frames_captured == 1 and cam.failure is None
        assert again.sequence == good.sequence and again.stale and again.age_ns == good.age_ns + 50_000_000
        b, g, r, _ = sl.BGRA
        assert again.rgb[100, 100].tolist() == [r, g, b] and again.warning == ""
        device.warn_next(4, getattr(sl.ERROR_CODE, code))
        step(device, cam, 4)  # 4 in a row: reported by serial, with the SDK's code
        with pytest.raises(CameraError, match=f"30000018.*4 grabs failed in a row.*{code}"):
            cam.read()
        step(device, cam)  # a good frame: the report clears and the frame is the newest
        fresh = cam.read()
        assert cam.failure is None and fresh.sequence == good.sequence + 1 and not fresh.stale
        assert fresh.rgb[100, 100].tolist() == [r, g, b]


def test_without_the_validity_check_the_sdk_hands_out_corrupted_frames_as_good(stepped) -> None:  # noqa: ANN001
    """Why the driver asks for ``enable_image_validity_check``: 4.x's default is off, and the frame is then SUCCESS."""
    from fakes.pyzed import sl

    _, open_camera = stepped
    with open_camera(30000019, fast("thread", image_validity_check=False)) as (device, cam):
        first = cam.read().sequence
        device.warn_next(1, sl.ERROR_CODE.CORRUPTED_FRAME)
        step(device, cam)
        frame = cam.read()
    assert frame.sequence == first + 1 and frame.warning == "" and cam.frames_rejected == 0
    assert frame.rgb[100, 100].tolist() == list(sl.CORRUPTED_BGRA[2::-1])


def test_unplugged_camera_is_reported_by_serial_and_the_other_keeps_running(stepped, capture: str) -> None:  # noqa: ANN001
    from fakes.pyzed import sl

    _, open_camera = stepped
    with (
        open_camera(30000007, fast(capture), model=sl.MODEL.ZED_M) as (wrist, a),
        open_camera(30000008, fast(capture), role=CameraRole.THIRD_PERSON) as (third, b),
    ):
        a.read(), b.read()
        wrist.unplug()
        step(wrist, a, 5)
        assert a.failure is not None
        with pytest.raises(CameraError) as info:
            a.read()
        message = str(info.value)
        assert (
            "30000007" in message
            and "5 grabs failed in a row" in message
            and "CAMERA_NOT_DETECTED" in message
        )
        seqs = []
        for _ in range(3):
            step(third, b)
            seqs.append(b.read().sequence)
        assert seqs == [2, 3, 4] and b.failure is None
        wrist.plug()  # frames flow again: the report clears
        step(wrist, a)
        assert a.failure is None and not a.read().stale


def test_a_camera_raising_on_every_grab_is_reported(stepped) -> None:  # noqa: ANN001
    _, open_camera = stepped
    with open_camera(30000009) as (device, cam):
        device.raise_next(1000)
        step(device, cam, 5)
        with pytest.raises(CameraError, match="30000009.*grab raised"):
            cam.read()


def test_open_failure_names_the_serial_and_the_cameras_seen(fake_zed, capture: str) -> None:  # noqa: ANN001, F811
    fake_zed.add_device(30000010)
    cam = ZedCamera("39999999", CameraRole.WRIST, fast(capture))
    with pytest.raises(CameraError) as info:
        cam.connect()
    assert (
        "39999999" in str(info.value)
        and "30000010" in str(info.value)
        and "CAMERA_NOT_DETECTED" in str(info.value)
    )
    assert not cam.is_connected


def test_a_camera_whose_open_fails_is_closed(fake_zed, capture: str) -> None:  # noqa: ANN001, F811
    device = fake_zed.add_device(30000015)
    device.open_error = fake_zed.ERROR_CODE.CAMERA_FAILED_TO_SETUP  # the SDK claimed the device, then failed
    with pytest.raises(CameraError, match="30000015.*CAMERA_FAILED_TO_SETUP"):
        ZedCamera("30000015", CameraRole.WRIST, fast(capture)).connect()
    assert not device.in_use  # closed: the next open can have it
    device.open_error = None
    with ZedCamera("30000015", CameraRole.WRIST, fast(capture)) as cam:
        assert cam.read().serial == "30000015"


def test_depth_stabilisation_is_explicit_and_the_sdk_default_is_not_used(fake_zed) -> None:  # noqa: ANN001, F811
    device = fake_zed.add_device(30000016)
    assert fake_zed.InitParameters().depth_stabilization == 1  # SDK 4.x's default: on
    with ZedCamera("30000016", CameraRole.WRIST, FAST):
        pass
    assert device.opened_with.depth_stabilization == 0  # DROID's: off
    with ZedCamera("30000016", CameraRole.WRIST, fast("thread", depth_stabilization=30)):
        pass
    assert device.opened_with.depth_stabilization == 30
    from robot.errors import ConfigError

    with pytest.raises(ConfigError, match="depth_stabilization"):
        ZedConfig(depth_stabilization=101)


def test_the_fake_follows_the_sdks_defaults_and_strings(fake_zed) -> None:  # noqa: ANN001, F811
    init = fake_zed.InitParameters()
    assert (
        init.camera_resolution is fake_zed.RESOLUTION.AUTO
        and init.coordinate_units is fake_zed.UNIT.MILLIMETER
    )
    assert (
        fake_zed.ERROR_CODE.CORRUPTED_FRAME.value == -2 and fake_zed.ERROR_CODE.CAMERA_REBOOTING.value == -1
    )
    assert str(fake_zed.ERROR_CODE.CAMERA_NOT_DETECTED) == "CAMERA NOT DETECTED"
    assert str(fake_zed.MODEL.ZED2) == "ZED 2" and str(fake_zed.MODEL.ZED_M) == "ZED Mini"
    assert not init.enable_image_validity_check and not init.async_grab_camera_recovery
    with pytest.raises(TypeError):  # 4.x's ERROR_CODE is a plain Enum: no order
        assert fake_zed.ERROR_CODE.CORRUPTED_FRAME < fake_zed.ERROR_CODE.SUCCESS
    fake_zed.SDK_VERSION = "5.4.0"
    init5 = fake_zed.InitParameters()
    assert init5.depth_mode is fake_zed.DEPTH_MODE.NEURAL and init5.depth_stabilization == 30
    assert init5.enable_image_validity_check and not init5.async_grab_camera_recovery
    # 5.x orders the codes: warnings below SUCCESS, failures above
    assert fake_zed.ERROR_CODE.CORRUPTED_FRAME < fake_zed.ERROR_CODE.SUCCESS < fake_zed.ERROR_CODE.FAILURE


def test_svo_recording_per_episode(stepped, tmp_path: Path) -> None:  # noqa: ANN001
    _, open_camera = stepped
    with open_camera(30000011, role=CameraRole.THIRD_PERSON) as (device, cam):
        path = while_stepping(
            device, cam, lambda: cam.start_recording(svo_path(tmp_path / "episode_0", "30000011"))
        )
        step(device, cam, 5)
        stopped = while_stepping(device, cam, cam.stop_recording)
        lines = path.read_text().splitlines()
    assert stopped == path == tmp_path / "episode_0" / "recordings" / "SVO" / "30000011.svo"
    # One SVO frame per grab while recording: the 5 stepped and the one grabbed before the stop was served (the
    # one grabbed before the start was served is not in it).
    assert lines[0] == "fake SVO H265" and len(lines) - 1 == 5 + 1


def test_sdk_5_records_svo2(stepped, tmp_path: Path) -> None:  # noqa: ANN001
    from fakes.pyzed import sl

    sl.SDK_VERSION = "5.4.0"
    _, open_camera = stepped
    with open_camera(30000017, role=CameraRole.THIRD_PERSON) as (device, cam):
        path = while_stepping(device, cam, lambda: cam.start_recording(svo_path(tmp_path / "ep", "30000017")))
        step(device, cam, 2)
        while_stepping(device, cam, cam.stop_recording)
    assert path == tmp_path / "ep" / "recordings" / "SVO" / "30000017.svo2" and path.is_file()
    assert svo_path(tmp_path, "1", sdk_major_version=5).suffix == ".svo2"


def test_serial_must_be_digits() -> None:
    from robot.errors import ConfigError

    with pytest.raises(ConfigError, match="digits"):
        ZedCamera("ZED-1", CameraRole.WRIST)


def test_missing_pyzed_gives_an_install_hint(no_sdks) -> None:  # noqa: ANN001, F811
    with pytest.raises(MissingDependencyError, match="get_python_api.py"):
        ZedCamera("30000012", CameraRole.WRIST, FAST).connect()


def test_a_camera_that_opens_but_never_delivers_fails_connect_and_is_closed(fake_zed, capture: str) -> None:  # noqa: ANN001, F811
    device = fake_zed.add_device(30000013)
    device.drop_next(10_000)
    cam = ZedCamera("30000013", CameraRole.WRIST, fast(capture))
    with pytest.raises(CameraError, match="30000013.*grabs failed in a row"):
        cam.connect()
    assert not cam.is_connected and not device.in_use


# The GIL: pyzed before 5.0.2 holds it for the whole grab ------------------------------------------------------


def _ticks_during(fn: Callable[[], object]) -> tuple[int, float]:
    """(stamps a Python thread took while ``fn`` ran, the seconds it ran): none if ``fn`` held the GIL."""
    stamps: list[float] = []
    stop = threading.Event()

    def tick() -> None:
        while not stop.is_set():
            stamps.append(time.perf_counter())
            time.sleep(0.0005)

    ticker = threading.Thread(target=tick, daemon=True)
    ticker.start()
    _wait_for(lambda: len(stamps) > 2)
    t0 = time.perf_counter()
    fn()
    t1 = time.perf_counter()
    stop.set()
    ticker.join()
    # 1 ms margins: a stamp the ticker took just before the call, or as the GIL came back
    return sum(1 for t in stamps if t0 + 0.001 < t < t1 - 0.001), t1 - t0


@pytest.mark.parametrize(
    "version, holds", [("4.0.8", True), ("5.0.0-ea", True), ("5.0.2", False), ("5.4.0", False)]
)
def test_the_fakes_grab_holds_the_gil_before_pyzed_5_0_2(fake_zed, version: str, holds: bool) -> None:  # noqa: ANN001, F811
    """zed-python-api: no ``with nogil`` in sl.pyx up to 5.0.0-ea, ``grab`` releases the GIL from 5.0.2."""
    fake_zed.SDK_VERSION = version
    fake_zed.add_device(30000030, compute_s=0.15)  # a long depth computation: a wide window to look into
    cam = fake_zed.Camera()
    init = fake_zed.InitParameters(camera_resolution=fake_zed.RESOLUTION.VGA, camera_fps=15)
    init.set_from_serial_number(30000030)
    assert cam.open(init) is fake_zed.ERROR_CODE.SUCCESS
    try:
        assert (
            cam.grab(fake_zed.RuntimeParameters()) is fake_zed.ERROR_CODE.SUCCESS
        )  # the first frame is there
        inside, took = _ticks_during(lambda: cam.grab(fake_zed.RuntimeParameters()))
    finally:
        cam.close()
    assert took > 0.15
    if holds:
        assert inside == 0  # no Python thread ran during the grab
    else:
        assert inside > 10


@pytest.mark.parametrize(
    "version, mode",
    [
        ("4.0.8", "process"),
        ("4.2.0", "process"),
        ("5.0.0-ea", "process"),
        ("5.0.2", "thread"),
        ("5.4.0", "thread"),
    ],
)
def test_auto_capture_grabs_in_a_child_process_before_pyzed_5_0_2(fake_zed, version: str, mode: str) -> None:  # noqa: ANN001, F811
    from robot.zed import resolve_capture

    assert resolve_capture("auto", version) == mode
    assert resolve_capture("auto", "") == "process"  # an SDK that cannot say: the safe layout
    assert resolve_capture("thread", "4.0.8") == "thread" and resolve_capture("process", "5.4.0") == "process"
    fake_zed.SDK_VERSION = version
    fake_zed.add_device(30000031)
    with ZedCamera("30000031", CameraRole.WRIST, dataclasses.replace(FAST, capture="auto")) as cam:
        assert cam.capture_mode == mode
        assert (cam._process is not None and cam._process.pid != os.getpid()) == (mode == "process")
        assert cam.read().rgb.shape == (376, 672, 3)


def test_two_cameras_at_60_fps_do_not_hold_the_loops_gil_under_pyzed_4(fake_zed) -> None:  # noqa: ANN001, F811
    """Issue 26, item 1: with the default layout, no grab of pyzed 4.x ever holds this process's GIL.

    The fake counts the seconds its grabs sleep with the GIL held, per process: with two cameras grabbed by
    threads here (what the driver did), that is nearly all of the time; with the default, none.
    """
    from fakes.pyzed import sl

    assert sl.SDK_VERSION == "4.0.8"
    fake_zed.add_device(30000032)
    fake_zed.add_device(30000033, model=sl.MODEL.ZED_M)
    config = ZedConfig(resolution="VGA", fps=60, retrieve_size=(168, 94))  # every other field the default
    held0 = sl.gil_held_s
    with (
        ZedCamera("30000032", CameraRole.THIRD_PERSON, config) as third,
        ZedCamera("30000033", CameraRole.WRIST, config) as wrist,
    ):
        n0 = third.frames_captured + wrist.frames_captured
        t0 = time.monotonic()
        _wait_for(lambda: third.frames_captured + wrist.frames_captured >= n0 + 30)
        for cam in (third, wrist):
            frame = cam.read()
            assert frame.rgb.shape == (94, 168, 3) and np.isfinite(frame.depth).any()
        elapsed = time.monotonic() - t0
    assert elapsed > 0.2  # 30 frames at 2 x 60 fps: the cameras ran
    assert sl.gil_held_s - held0 == 0.0


def test_a_capture_process_that_dies_is_reported_and_its_memory_freed(fake_zed) -> None:  # noqa: ANN001, F811
    fake_zed.add_device(30000034)
    cam = ZedCamera("30000034", CameraRole.WRIST, fast("process"))
    cam.connect()
    try:
        assert cam.read().serial == "30000034"
        name = cam._shm.name
        assert Path("/dev/shm", name.lstrip("/")).exists()
        cam._process.kill()  # as an SDK segfault would end it
        _wait_for(lambda: cam.failure is not None)
        with pytest.raises(CameraError, match="30000034.*capture process ended"):
            cam.read()
    finally:
        cam.disconnect()
    assert not Path("/dev/shm", name.lstrip("/")).exists()
    # the hub closes the dead child's camera when it sees the child's connection end: a thread of its own
    _wait_for(lambda: not fake_zed._DEVICES[30000034].in_use)


def test_svo_recording_in_a_capture_process(fake_zed, tmp_path: Path) -> None:  # noqa: ANN001, F811
    fake_zed.add_device(30000035)
    with ZedCamera("30000035", CameraRole.THIRD_PERSON, fast("process")) as cam:
        path = cam.start_recording(svo_path(tmp_path / "episode_0", "30000035"))
        with pytest.raises(CameraError, match="already recording"):
            cam.start_recording(path)
        n = cam.frames_captured
        _wait_for(lambda: cam.frames_captured >= n + 5)
        assert cam.stop_recording() == path and cam.recording is None
    lines = path.read_text().splitlines()
    assert lines[0] == "fake SVO H265" and len(lines) - 1 >= 5
