"""The real ZED 2 / ZED mini cameras, through the ZED SDK's Python API (``pyzed.sl``).

Each camera is opened by serial and read by its own capture thread, which grabs continuously and keeps only the
newest frame, so :meth:`ZedCamera.read` hands the control loop a frame without waiting for the USB link or the
depth computation. ``pyzed`` is imported when a camera connects, never at ``import robot``.

Frames and units: the left rectified image (rgb uint8) and the SDK's DEPTH measure of the left eye, in metres
(``UNIT.METER`` is requested explicitly: SDK 4.0 defaults to millimetres, a trap DROID fell into), NaN where the
SDK reports no depth (NaN, +inf too far, -inf too close). ``K`` is the factory calibration of the left eye for
rectified images, scaled to the retrieve resolution.

Timestamps: the SDK's ``TIME_REFERENCE.IMAGE`` time is when it extracted the frame from the USB stream, not the
exposure. As DROID does (``zed_camera.py``: ``estimated_capture = received - 2.5 frames``), a frame is dated by
that time less ``capture_latency_frames`` frame periods, moved onto this machine's monotonic clock; the
extraction time is kept as ``ZedFrame.received_ns``.

Return codes: negative ``ERROR_CODE`` values are warnings in SDK 4 and 5 (``CORRUPTED_FRAME``,
``CAMERA_REBOOTING``, ``SENSORS_DATA_REQUIRED``, ``CONFIGURATION_FALLBACK``, ...): the grab still delivered a
frame, which is used, marked with the warning and counted. Positive codes are failures: a camera whose grab fails
``max_consecutive_failures`` times in a row is reported by serial (its ``read()`` raises
:class:`~robot.errors.CameraError` until frames flow again); the other cameras keep running, each in its own
thread with its own ``sl.Camera``. A camera whose ``open()`` fails is closed before the error is raised (the SDK
keeps a half-opened device claimed). SDK 5 records ``.svo2`` files; ``start_recording`` names them so.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from robot.camera import Camera
from robot.errors import CameraError, ConfigError, MissingDependencyError
from robot.geometry import FloatArray
from robot.types import CameraFrame, CameraRole

log = logging.getLogger(__name__)

PYZED_INSTALL_HINT = (
    "the ZED driver needs the ZED SDK and its Python API (pyzed), which is not on PyPI: install the ZED SDK "
    "(https://www.stereolabs.com/developers/release, needs CUDA), then run `python /usr/local/zed/get_python_api.py` "
    "with this environment's python. See docs/hardware.md. Without cameras, use `--cameras sim`."
)

#: Metres per unit of the SDK's ``UNIT`` names.
METRES_PER_UNIT: dict[str, float] = {
    "MILLIMETER": 1e-3,
    "CENTIMETER": 1e-2,
    "METER": 1.0,
    "INCH": 0.0254,
    "FOOT": 0.3048,
}

RESOLUTIONS = ("HD2K", "HD1080", "HD720", "VGA")
DEPTH_MODES = ("PERFORMANCE", "QUALITY", "ULTRA", "NEURAL")
SVO_COMPRESSIONS = ("LOSSLESS", "H264", "H265", "H264_LOSSLESS", "H265_LOSSLESS")


@dataclasses.dataclass(frozen=True)
class ZedConfig:
    """How every ZED is opened and read.

    Attributes:
        resolution: sensor mode (``HD2K`` 2208x1242@15, ``HD1080`` @30/15, ``HD720`` @60/30/15, ``VGA``).
        fps: sensor frame rate. DROID records at 60: with the SDK's latency of about 2.5 frames a frame is then
            40-60 ms old when read, well inside the staleness bound of two 15 Hz ticks (133 ms). At 15 fps (what
            the released FP3 runner used) every frame arrives about 170 ms old and is marked stale. Lower it if the
            USB controller cannot carry every camera (three ZEDs at HD720@60 fail on some).
        depth_mode: ``ULTRA`` (the released FP3's training depth), ``NEURAL`` (fewest holes, most GPU; SDK 5's
            default), ``QUALITY``, or ``PERFORMANCE`` (SDK 4.0's default, cheapest).
        depth_minimum_distance: closest depth (m) the SDK reports (ZED mini: 0.1 m, ZED 2: about 0.3 m).
        depth_maximum_distance: farthest depth (m), or None for the SDK's default.
        retrieve_size: (width, height) the image and depth are retrieved at, or None for the sensor's size;
            the intrinsics are scaled to it.
        control_hz: the control rate; a frame older than two control ticks is marked stale.
        read_timeout_s: the longest ``read()`` waits for a frame newer than the last one it returned.
        open_timeout_s: how long ``connect()`` waits for the first frame.
        max_consecutive_failures: grabs failing in a row before the camera is reported as failed.
        svo_compression: codec of the SVO recordings (DROID: H265).
        depth_stabilization: the SDK's depth stabilisation (temporal filtering of depth; 0 off, else its
            strength 1-100). Explicit because the SDK's default differs between versions (4.x: 1, on; 5.x: 30)
            and it smears depth on a moving wrist camera; DROID turns it off, as the default 0 does.
        capture_latency_frames: frames between exposure and the SDK's IMAGE timestamp, subtracted to estimate
            the capture time (DROID's 2.5).
    """

    resolution: str = "HD720"
    fps: int = 60
    depth_mode: str = "ULTRA"
    depth_minimum_distance: float = 0.1
    depth_maximum_distance: float | None = None
    retrieve_size: tuple[int, int] | None = None
    control_hz: float = 15.0
    read_timeout_s: float = 0.02
    open_timeout_s: float = 5.0
    max_consecutive_failures: int = 10
    svo_compression: str = "H265"
    depth_stabilization: int = 0
    capture_latency_frames: float = 2.5

    def __post_init__(self) -> None:
        if self.resolution not in RESOLUTIONS:
            raise ConfigError(f"cameras.resolution must be one of {RESOLUTIONS}, got {self.resolution!r}")
        if self.depth_mode not in DEPTH_MODES:
            raise ConfigError(f"cameras.depth_mode must be one of {DEPTH_MODES}, got {self.depth_mode!r}")
        if self.svo_compression not in SVO_COMPRESSIONS:
            raise ConfigError(
                f"cameras.svo_compression must be one of {SVO_COMPRESSIONS}, got {self.svo_compression!r}"
            )
        if not isinstance(self.fps, int) or self.fps not in (15, 30, 60, 100):
            raise ConfigError(f"cameras.fps must be 15, 30, 60 or 100, got {self.fps!r}")
        if not (math.isfinite(self.depth_minimum_distance) and self.depth_minimum_distance > 0):
            raise ConfigError(
                f"cameras.depth_minimum_distance must be a positive distance (m), got "
                f"{self.depth_minimum_distance}"
            )
        if (
            self.depth_maximum_distance is not None
            and not self.depth_maximum_distance > self.depth_minimum_distance
        ):
            raise ConfigError("cameras.depth_maximum_distance must exceed depth_minimum_distance")
        if self.retrieve_size is not None:
            if len(self.retrieve_size) != 2 or not all(
                isinstance(v, int) and v > 0 for v in self.retrieve_size
            ):
                raise ConfigError(
                    f"cameras.retrieve_size must be [width, height] in pixels, got {self.retrieve_size}"
                )
        for name in ("control_hz", "read_timeout_s", "open_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"cameras.{name} must be positive, got {value}")
        if not isinstance(self.max_consecutive_failures, int) or self.max_consecutive_failures < 1:
            raise ConfigError(
                f"cameras.max_consecutive_failures must be >= 1, got {self.max_consecutive_failures}"
            )
        stab = self.depth_stabilization
        if not isinstance(stab, int) or isinstance(stab, bool) or not 0 <= stab <= 100:
            raise ConfigError(f"cameras.depth_stabilization must be 0 (off) to 100, got {stab!r}")
        if not (math.isfinite(self.capture_latency_frames) and 0 <= self.capture_latency_frames <= 10):
            raise ConfigError(
                f"cameras.capture_latency_frames must be in [0, 10], got {self.capture_latency_frames}"
            )

    @property
    def capture_latency_ns(self) -> int:
        """The estimated exposure-to-IMAGE-timestamp latency (ns) at the configured frame rate."""
        return int(round(self.capture_latency_frames * 1e9 / self.fps))

    @property
    def stale_after_ns(self) -> int:
        """A frame older than this (two control ticks) is stale."""
        return int(round(2e9 / self.control_hz))


@dataclasses.dataclass(frozen=True)
class ZedFrame(CameraFrame):
    """A :class:`~robot.types.CameraFrame` that also says how old it was when read.

    Attributes:
        stale: the frame was older than two control ticks when ``read()`` returned it.
        age_ns: its age (ns) at that moment.
        sequence: the capture thread's frame counter (consecutive reads with the same value got the same frame).
        received_ns: the SDK's IMAGE timestamp (extraction from the USB stream) on the monotonic clock;
            ``timestamp_ns`` is the estimated exposure, ``capture_latency_frames`` earlier.
        sdk_timestamp_ns: that IMAGE timestamp as the SDK gives it (its wall clock): the number an SVO
            recorded meanwhile carries for this frame, which DROID's episodes store as ``frame_received`` (ms).
        warning: the SDK's warning code for this frame's grab (``CORRUPTED_FRAME``...), or "".
    """

    stale: bool = False
    age_ns: int = 0
    sequence: int = 0
    received_ns: int = 0
    sdk_timestamp_ns: int = 0
    warning: str = ""


def scale_intrinsics(K: npt.ArrayLike, from_size: tuple[int, int], to_size: tuple[int, int]) -> FloatArray:
    """Pinhole intrinsics of an image resized from ``from_size`` to ``to_size`` (both (width, height) pixels).

    Focal lengths and the principal point scale with the image, axis by axis, as the ZED SDK scales its
    ``CameraParameters`` for a retrieve resolution.
    """
    K = np.asarray(K, dtype=np.float64)
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    out = K.copy()
    out[0, 0] *= sx
    out[0, 2] *= sx
    out[1, 1] *= sy
    out[1, 2] *= sy
    return out


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> FloatArray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def depth_to_metres(depth: npt.ArrayLike, unit: str) -> npt.NDArray[np.float32]:
    """The SDK's depth in ``unit`` (a ``UNIT`` name) as float32 metres, NaN wherever it is not a valid distance
    (NaN, +inf, -inf or <= 0). Always a new array: the SDK reuses its buffers."""
    if unit not in METRES_PER_UNIT:
        raise ValueError(f"unknown depth unit {unit!r}; expected one of {sorted(METRES_PER_UNIT)}")
    d = np.asarray(depth, dtype=np.float32) * np.float32(METRES_PER_UNIT[unit])
    d[~(np.isfinite(d) & (d > 0))] = np.nan
    return d


def bgra_to_rgb(bgra: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """The SDK's (H, W, 4) BGRA uint8 image as a new (H, W, 3) RGB array."""
    a = np.asarray(bgra)
    if a.ndim != 3 or a.shape[2] != 4 or a.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 4) uint8 BGRA image, got {a.shape} {a.dtype}")
    return np.ascontiguousarray(a[:, :, 2::-1])


def _import_sl() -> Any:
    try:
        import pyzed.sl as sl
    except ImportError as exc:
        raise MissingDependencyError(PYZED_INSTALL_HINT) from exc
    return sl


def code_name(code: Any) -> str:
    """An SDK enum value by its member name (``CAMERA_NOT_DETECTED``; its ``str()`` is the SDK's prose)."""
    return str(getattr(code, "name", code))


def is_warning(code: Any) -> bool:
    """Negative ``ERROR_CODE`` values are warnings in SDK 4 and 5: the call did its work."""
    value = getattr(code, "value", None)
    return isinstance(value, int) and value < 0


def sdk_major(sl: Any) -> int:
    try:
        return int(str(sl.Camera.get_sdk_version()).split(".")[0])
    except (ValueError, AttributeError):
        return 0


def _enum(sl: Any, enum_name: str, member: str) -> Any:
    enum = getattr(sl, enum_name)
    try:
        return getattr(enum, member)
    except AttributeError:
        raise ConfigError(
            f"this ZED SDK ({sl.Camera.get_sdk_version()}) has no {enum_name}.{member}"
        ) from None


class ZedCamera(Camera):
    """One ZED, opened by serial, read by a capture thread that keeps the newest frame.

    Args:
        serial: the camera's serial number (``ZED_Explorer`` lists it), as a string of digits.
        role: ``third_person`` (the ZED 2) or ``wrist`` (the ZED mini).
        config: how it is opened and read.
        clock: monotonic ns (``time.monotonic_ns``); tests pass a fake clock.
        wall_clock: wall-clock ns (``time.time_ns``), the SDK's time base; the same fake clock in tests.
    """

    def __init__(
        self,
        serial: str,
        role: CameraRole,
        config: ZedConfig | None = None,
        *,
        clock: Callable[[], int] | None = None,
        wall_clock: Callable[[], int] | None = None,
    ) -> None:
        serial = str(serial).strip()
        if not serial.isdigit():
            raise ConfigError(f"ZED serial numbers are digits, got {serial!r}")
        super().__init__(serial=serial, role=CameraRole(role))
        self.config = config or ZedConfig()
        self._clock = clock or time.monotonic_ns
        self._wall_clock = wall_clock or time.time_ns
        self.grab_warnings = 0
        self._sl: Any = None
        self._cam: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._latest: ZedFrame | None = None
        self._sequence = 0
        self._last_read_sequence = -1
        self._failure: CameraError | None = None
        self._requests: queue.Queue[tuple[Callable[[], None], threading.Event, list[BaseException]]] = (
            queue.Queue()
        )
        self.frames_captured = 0
        self.grab_failures = 0
        self.n_stale = 0
        self.model = ""
        self.sensor_size: tuple[int, int] = (0, 0)
        self.size: tuple[int, int] = (0, 0)
        self.sensor_fps = 0.0
        self.K: FloatArray = np.eye(3)
        self.recording: Path | None = None

    # Lifecycle -----------------------------------------------------------------------------------

    def _connect(self) -> None:
        sl = _import_sl()
        cfg = self.config
        init = sl.InitParameters()
        init.camera_resolution = _enum(sl, "RESOLUTION", cfg.resolution)
        init.camera_fps = cfg.fps
        init.depth_mode = _enum(sl, "DEPTH_MODE", cfg.depth_mode)
        init.coordinate_units = sl.UNIT.METER
        init.depth_minimum_distance = cfg.depth_minimum_distance
        if cfg.depth_maximum_distance is not None:
            init.depth_maximum_distance = cfg.depth_maximum_distance
        init.camera_image_flip = sl.FLIP_MODE.OFF
        init.depth_stabilization = cfg.depth_stabilization
        init.set_from_serial_number(int(self.serial))
        cam = sl.Camera()
        err = cam.open(init)
        if is_warning(err):
            log.warning("camera %s: open() warns %s (%s); going on", self.serial, code_name(err), err)
        elif err != sl.ERROR_CODE.SUCCESS:
            try:
                cam.close()  # a failed open can leave the device claimed
            except Exception as exc:  # noqa: BLE001 - the open error is the one to report
                log.warning("camera %s: close after the failed open: %s", self.serial, exc)
            try:
                seen = [str(d.serial_number) for d in sl.Camera.get_device_list()]
            except Exception:  # noqa: BLE001 - only for the message
                seen = []
            raise CameraError(
                f"camera {self.serial} ({self.role.value}): open failed with {code_name(err)}. Cameras this machine "
                f"sees: "
                f"{seen or 'none'}. Check that it is plugged directly into the workstation (no hub or extension; a "
                f"ZED mini's USB-C cable works one way round), that the serial is right (ZED_Explorer lists it), "
                f"and that no other process has it open."
            )
        self._sl, self._cam = sl, cam
        info = cam.get_camera_information()
        conf = getattr(info, "camera_configuration", info)  # SDK 3.8 has the fields on info itself
        resolution = getattr(conf, "resolution", None) or info.camera_resolution
        self.sensor_size = (int(resolution.width), int(resolution.height))
        self.sensor_fps = float(getattr(conf, "fps", None) or getattr(info, "camera_fps", 0.0))
        left = conf.calibration_parameters.left_cam
        K_sensor = intrinsics_matrix(left.fx, left.fy, left.cx, left.cy)
        self.size = tuple(cfg.retrieve_size) if cfg.retrieve_size is not None else self.sensor_size  # type: ignore[assignment]
        self.K = scale_intrinsics(K_sensor, self.sensor_size, self.size)
        self.model = str(getattr(info, "camera_model", ""))
        self._stop.clear()
        self._failure = None
        self._latest = None
        self._last_read_sequence = -1
        self._thread = threading.Thread(target=self._capture_loop, name=f"zed-{self.serial}", daemon=True)
        self._thread.start()
        with self._cond:
            self._cond.wait_for(
                lambda: self._latest is not None or self._failure is not None, timeout=cfg.open_timeout_s
            )
            first, failure = self._latest, self._failure
        if first is None:
            self._shutdown()
            raise failure or CameraError(
                f"camera {self.serial} ({self.role.value}) opened but delivered no frame within "
                f"{cfg.open_timeout_s:.1f} s; check its USB link (try a lower resolution or fps)."
            )
        log.info(
            "camera %s (%s, %s): %dx%d @ %.0f fps, retrieved at %dx%d",
            self.serial,
            self.role.value,
            self.model,
            *self.sensor_size,
            self.sensor_fps,
            *self.size,
        )

    def _disconnect(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        cam, self._cam = self._cam, None
        if cam is not None:
            try:
                if self.recording is not None:
                    cam.disable_recording()
                cam.close()
            except Exception as exc:  # noqa: BLE001 - closing must not raise
                log.warning("camera %s: error while closing: %s", self.serial, exc)
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            if self._thread.is_alive():
                log.warning("camera %s: capture thread did not stop", self.serial)
        self._thread = None
        self.recording = None

    # Capture -------------------------------------------------------------------------------------

    def _capture_loop(self) -> None:
        sl, cam, cfg = self._sl, self._cam, self.config
        runtime = sl.RuntimeParameters()
        image, depth = sl.Mat(), sl.Mat()
        res = sl.Resolution(*self.size) if cfg.retrieve_size is not None else sl.Resolution(0, 0)
        failures = 0
        while not self._stop.is_set():
            self._serve_requests()
            try:
                err = cam.grab(runtime)
                warning = code_name(err) if is_warning(err) else ""
                if err != sl.ERROR_CODE.SUCCESS and not warning:
                    raise CameraError(f"grab returned {code_name(err)}")
                for what, code in (
                    ("retrieve_image", cam.retrieve_image(image, sl.VIEW.LEFT, sl.MEM.CPU, res)),
                    ("retrieve_measure", cam.retrieve_measure(depth, sl.MEASURE.DEPTH, sl.MEM.CPU, res)),
                ):
                    if code != sl.ERROR_CODE.SUCCESS and not is_warning(code):
                        raise CameraError(f"{what} returned {code_name(code)}")
                image_ns = int(cam.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds())
                frame = self._make_frame(image.get_data(), depth.get_data(), image_ns)
                if warning:
                    self.grab_warnings += 1
                    if self.grab_warnings == 1 or self.grab_warnings % 100 == 0:
                        log.warning(
                            "camera %s: grab warns %s (%d warnings so far); the frame is used",
                            self.serial,
                            warning,
                            self.grab_warnings,
                        )
                    frame = dataclasses.replace(frame, warning=warning)
            except Exception as exc:  # noqa: BLE001 - a failing grab is counted and reported, never fatal here
                if self._stop.is_set():
                    break
                failures += 1
                if failures >= cfg.max_consecutive_failures and self._failure is None:
                    self._fail(
                        CameraError(
                            f"camera {self.serial} ({self.role.value}): {failures} grabs failed in a row (last: {exc}). "
                            f"Check its USB cable (directly into the workstation, no hub; a ZED mini's USB-C plug works "
                            f"one way round) and that the USB controller can carry every camera (lower the resolution "
                            f"or fps). The other cameras keep running."
                        )
                    )
                # counted once handled: whoever sees this count (a test stepping the fake) sees the failure too
                self.grab_failures += 1
                # A failing grab often returns at once; do not spin on it.
                self._stop.wait(min(0.05, 1.0 / cfg.fps))
                continue
            if self._failure is not None:
                log.warning("camera %s: frames flow again after %d failed grabs", self.serial, failures)
            failures = 0
            with self._cond:
                self._failure = None
                self._sequence += 1
                self._latest = dataclasses.replace(frame, sequence=self._sequence)
                self.frames_captured += 1
                self._cond.notify_all()

    def _make_frame(self, bgra: np.ndarray, depth: np.ndarray, image_ns: int) -> ZedFrame:
        now_mono, now_wall = self._clock(), self._wall_clock()
        # The SDK dates images by the wall clock; move that onto the monotonic clock every reading uses.
        received = min(image_ns - (now_wall - now_mono) if image_ns > 0 else now_mono, now_mono)
        return ZedFrame(
            serial=self.serial,
            role=self.role,
            rgb=bgra_to_rgb(bgra),
            depth=depth_to_metres(depth, "METER"),
            K=self.K.copy(),
            timestamp_ns=received - self.config.capture_latency_ns,
            received_ns=received,
            sdk_timestamp_ns=max(0, image_ns),
        )

    def _fail(self, error: CameraError) -> None:
        with self._cond:
            self._failure = error
            self._cond.notify_all()
        log.error("%s", error)

    def _serve_requests(self) -> None:
        while True:
            try:
                fn, done, errors = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                fn()
            except BaseException as exc:  # noqa: BLE001 - handed back to the caller
                errors.append(exc)
            done.set()

    def _in_capture_thread(self, fn: Callable[[], None], what: str, timeout_s: float = 3.0) -> None:
        """Run ``fn`` between two grabs (the SDK object is used from one thread only)."""
        self.require_connected()
        done, errors = threading.Event(), []
        self._requests.put((fn, done, errors))
        if not done.wait(timeout_s):
            raise CameraError(f"camera {self.serial}: {what} did not complete within {timeout_s:.0f} s")
        if errors:
            raise errors[0]

    # Reading -------------------------------------------------------------------------------------

    def _read(self) -> ZedFrame:
        cfg = self.config
        with self._cond:
            self._cond.wait_for(
                lambda: (
                    self._failure is not None
                    or (self._latest is not None and self._latest.sequence != self._last_read_sequence)
                ),
                timeout=cfg.read_timeout_s,
            )
            failure, frame = self._failure, self._latest
        if failure is not None:
            raise CameraError(str(failure))
        if frame is None:
            raise CameraError(f"camera {self.serial} ({self.role.value}): no frame yet")
        self._last_read_sequence = frame.sequence
        age = self._clock() - frame.timestamp_ns
        stale = age > cfg.stale_after_ns
        if stale:
            self.n_stale += 1
            log.warning(
                "camera %s: newest frame is %.0f ms old (stale after %.0f ms)",
                self.serial,
                age / 1e6,
                cfg.stale_after_ns / 1e6,
            )
        return dataclasses.replace(frame, stale=stale, age_ns=int(age))

    @property
    def failure(self) -> CameraError | None:
        """The error the camera is failing with now, or None."""
        return self._failure

    # Recording -----------------------------------------------------------------------------------

    def start_recording(self, path: str | Path) -> Path:
        """Record an SVO (one frame per grab) to ``path`` until :meth:`stop_recording`; returns the path written,
        which SDK 5 makes ``.svo2`` (its recording format) where ``path`` says ``.svo``."""
        path = Path(path)
        if path.suffix == ".svo" and sdk_major(self._sl) >= 5:
            path = path.with_suffix(".svo2")
        if self.recording is not None:
            raise CameraError(f"camera {self.serial} is already recording to {self.recording}")
        path.parent.mkdir(parents=True, exist_ok=True)
        sl = self._sl

        def start() -> None:
            params = sl.RecordingParameters(
                str(path), _enum(sl, "SVO_COMPRESSION_MODE", self.config.svo_compression)
            )
            err = self._cam.enable_recording(params)
            if err != sl.ERROR_CODE.SUCCESS:
                raise CameraError(f"camera {self.serial}: enable_recording({path}) failed with {err}")

        self._in_capture_thread(start, "starting the SVO recording")
        self.recording = path
        return path

    def stop_recording(self) -> Path | None:
        """Stop the SVO recording; returns its path (None if none was running)."""
        path = self.recording
        if path is None:
            return None
        self._in_capture_thread(self._cam.disable_recording, "stopping the SVO recording")
        self.recording = None
        return path


def svo_path(episode_dir: str | Path, serial: str, *, sdk_major_version: int = 4) -> Path:
    """Where an episode's SVO of camera ``serial`` goes (DROID's layout: ``recordings/SVO/<serial>.svo``;
    ``.svo2`` from ZED SDK 5 on)."""
    suffix = ".svo2" if sdk_major_version >= 5 else ".svo"
    return Path(episode_dir) / "recordings" / "SVO" / f"{serial}{suffix}"
