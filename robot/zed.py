"""The real ZED 2 / ZED mini cameras, through the ZED SDK's Python API (``pyzed.sl``).

Each camera is opened by serial and grabbed continuously, keeping only the newest frame, so
:meth:`ZedCamera.read` hands the control loop a frame without waiting for the USB link or the depth computation.
``pyzed`` is imported when a camera connects, never at ``import robot``.

Where the grabbing runs (``ZedConfig.capture``): pyzed before 5.0.2 calls the SDK's ``grab`` with the GIL held
(zed-python-api's ``sl.pyx`` has no ``with nogil`` before 5.0.2), for the whole wait for the next frame and the
depth computation: a camera at 60 fps holds the GIL almost all the time, and two of them starve the 15 Hz loop,
the Franka sender and its RPC time-outs. So by default (``"auto"``) a camera whose SDK reports a version before
5.0.2 is grabbed in a child process of its own (``"process"``): it opens the camera, grabs and converts each
frame into shared memory; ``read()`` copies the newest one out (nothing is sent per frame: the loop's process is
not woken at the camera's rate). From 5.0.2 (``grab``, ``retrieve_*`` and ``get_timestamp`` release the GIL) each
camera is grabbed by a thread of this process (``"thread"``). Either can be forced.

Frames and units: the left rectified image (rgb uint8) and the SDK's DEPTH measure of the left eye, in metres
(``UNIT.METER`` is requested explicitly: SDK 4.0 defaults to millimetres, a trap DROID fell into), NaN where the
SDK reports no depth (NaN, +inf too far, -inf too close). ``K`` is the factory calibration of the left eye for
rectified images, scaled to the retrieve resolution.

Timestamps: the SDK's ``TIME_REFERENCE.IMAGE`` time is when it extracted the frame from the USB stream, not the
exposure. As DROID does (``zed_camera.py``: ``estimated_capture = received - 2.5 frames``), a frame is dated by
that time less ``capture_latency_frames`` frame periods, moved onto this machine's monotonic clock; the
extraction time is kept as ``ZedFrame.received_ns``.

Return codes: negative ``ERROR_CODE`` values are warnings in SDK 4 and 5, positive ones failures (5.x maps a code
it does not know to ``FAILURE``). Two warnings mean the grab has no good new frame: ``CORRUPTED_FRAME`` (its
colours are invalid; the SDK checks only with ``enable_image_validity_check``, which is off by default in 4.x and
asked for here) and ``CAMERA_REBOOTING`` (no new frame; asked for with ``async_grab_camera_recovery``, so that a
rebooting camera's grab returns instead of blocking). Such a frame is rejected: counted
(``ZedCamera.frames_rejected``), never returned, so ``read()`` keeps returning the last good frame, which ages
and goes stale. The other warnings (``SENSORS_DATA_REQUIRED``, ``CONFIGURATION_FALLBACK``, ...) come with a good
frame, which is used, marked with the warning and counted. A camera whose grabs fail or are rejected
``max_consecutive_failures`` times in a row is reported by serial (its ``read()`` raises
:class:`~robot.errors.CameraError` until frames flow again); the other cameras keep running, each with its own
``sl.Camera``. A camera whose ``open()`` fails is closed before the error is raised (the SDK keeps a half-opened
device claimed). SDK 5 records ``.svo2`` files; ``start_recording`` names them so.
"""

from __future__ import annotations

import atexit
import dataclasses
import importlib
import logging
import math
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Callable
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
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
CAPTURE_MODES = ("auto", "thread", "process")

#: The first pyzed whose ``grab`` releases the GIL (``with nogil`` in ``sl.pyx``).
NOGIL_PYZED = (5, 0, 2)

#: Warnings whose grab has no good new frame, and what they mean (zed-python-api ``sl.pyx``, 5.x's wording).
REJECTED_WARNINGS: dict[str, str] = {
    "CORRUPTED_FRAME": "the image is corrupted with invalid colors: a serious hardware or driver issue",
    "CAMERA_REBOOTING": "the camera is rebooting: no new frame",
}

#: Frames a camera's capture process keeps in shared memory (read() copies the newest one out).
_SHM_SLOTS = 4
#: The longest connect() waits for a capture process to open its camera.
_PROCESS_OPEN_TIMEOUT_S = 60.0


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
        capture: where the camera is grabbed: ``"process"`` (a child process per camera, frames through shared
            memory), ``"thread"`` (a thread of this process), or ``"auto"``: ``"process"`` when the SDK reports
            a version before 5.0.2, whose pyzed holds the GIL for the whole of every grab, ``"thread"`` from
            5.0.2. A pyzed wheel older than its SDK (built for 5.0.0 or 5.0.1, on a 5.0.2 SDK) needs
            ``"process"`` set by hand: re-run ``get_python_api.py`` after upgrading the SDK.
        image_validity_check: ask the SDK to check every image for corruption (``enable_image_validity_check``;
            off by default in 4.x, on in 5.x), so that a corrupted frame is flagged and rejected.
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
    capture: str = "auto"
    image_validity_check: bool = True

    def __post_init__(self) -> None:
        if self.capture not in CAPTURE_MODES:
            raise ConfigError(f"cameras.capture must be one of {CAPTURE_MODES}, got {self.capture!r}")
        if not isinstance(self.image_validity_check, bool):
            raise ConfigError(
                f"cameras.image_validity_check must be true or false, got {self.image_validity_check!r}"
            )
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


def depth_to_metres(
    depth: npt.ArrayLike, unit: str, out: npt.NDArray[np.float32] | None = None
) -> npt.NDArray[np.float32]:
    """The SDK's depth in ``unit`` (a ``UNIT`` name) as float32 metres, NaN wherever it is not a valid distance
    (NaN, +inf, -inf or <= 0). A new array (the SDK reuses its buffers), or written into ``out``."""
    if unit not in METRES_PER_UNIT:
        raise ValueError(f"unknown depth unit {unit!r}; expected one of {sorted(METRES_PER_UNIT)}")
    scale = np.float32(METRES_PER_UNIT[unit])
    d = np.empty(np.shape(depth), np.float32) if out is None else out
    np.multiply(np.asarray(depth, dtype=np.float32), scale, out=d)
    # Without boolean masks of each kind (3.5 times faster at 1280x720): x + 0 * x is NaN for +-inf and NaN,
    # x itself otherwise; then <= 0.
    with np.errstate(invalid="ignore"):
        np.add(d, np.multiply(d, 0, out=np.empty_like(d)), out=d)
    np.copyto(d, np.float32(np.nan), where=np.less_equal(d, 0))
    return d


_CV2: Any = None


def _cv2() -> Any:
    """OpenCV if it imports (its BGRA -> RGB is 30 times numpy's strided copy at 1280x720), else None."""
    global _CV2
    if _CV2 is None:
        try:
            import cv2
        except ImportError:
            _CV2 = False
        else:
            _CV2 = cv2
    return _CV2 or None


def bgra_to_rgb(bgra: npt.ArrayLike, out: npt.NDArray[np.uint8] | None = None) -> npt.NDArray[np.uint8]:
    """The SDK's (H, W, 4) BGRA uint8 image as a new (H, W, 3) RGB array, or written into ``out``."""
    a = np.asarray(bgra)
    if a.ndim != 3 or a.shape[2] != 4 or a.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 4) uint8 BGRA image, got {a.shape} {a.dtype}")
    cv2 = _cv2()
    if cv2 is not None and a.flags.c_contiguous and (out is None or out.flags.c_contiguous):
        if out is None:
            return cv2.cvtColor(a, cv2.COLOR_BGRA2RGB)
        cv2.cvtColor(a, cv2.COLOR_BGRA2RGB, dst=out)
        return out
    if out is None:
        return np.ascontiguousarray(a[:, :, 2::-1])
    np.copyto(out, a[:, :, 2::-1])
    return out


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


def parse_version(text: str) -> tuple[int, ...]:
    """``"4.0.8"`` -> (4, 0, 8); ``"5.0.0-ea"`` -> (5, 0, 0); () when there is no number."""
    return tuple(int(x) for x in re.findall(r"\d+", str(text))[:3])


def sdk_version(sl: Any) -> str:
    try:
        return str(sl.Camera.get_sdk_version())
    except Exception:  # noqa: BLE001 - an SDK that cannot say is treated as an old one
        return ""


def sdk_major(sl: Any) -> int:
    version = parse_version(sdk_version(sl))
    return version[0] if version else 0


def grab_releases_gil(version: str) -> bool:
    """Whether pyzed of this SDK version releases the GIL in ``grab`` (5.0.2 on; unknown: no)."""
    parsed = parse_version(version)
    return bool(parsed) and parsed >= NOGIL_PYZED


def resolve_capture(capture: str, version: str) -> str:
    """``ZedConfig.capture`` made concrete: ``"auto"`` is ``"process"`` before pyzed 5.0.2, else ``"thread"``."""
    if capture != "auto":
        return capture
    return "thread" if grab_releases_gil(version) else "process"


def _enum(sl: Any, enum_name: str, member: str) -> Any:
    enum = getattr(sl, enum_name)
    try:
        return getattr(enum, member)
    except AttributeError:
        raise ConfigError(
            f"this ZED SDK ({sl.Camera.get_sdk_version()}) has no {enum_name}.{member}"
        ) from None


# What every capture layout shares ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _CameraInfo:
    """What an opened camera says about itself (crosses the pipe from a capture process)."""

    model: str
    sensor_size: tuple[int, int]
    sensor_fps: float
    K_sensor: tuple[tuple[float, ...], ...]
    size: tuple[int, int]
    sdk_version: str


def _open_camera(sl: Any, serial: str, role: CameraRole, cfg: ZedConfig) -> tuple[Any, _CameraInfo]:
    """Open camera ``serial`` as ``cfg`` says; a failed open is closed and raised as a CameraError."""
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
    if hasattr(init, "enable_image_validity_check"):  # 4.0.8 on
        init.enable_image_validity_check = cfg.image_validity_check
    if hasattr(init, "async_grab_camera_recovery"):
        # A rebooting camera's grab then returns CAMERA_REBOOTING at once (rejected, counted, reported) instead
        # of blocking until the camera is back: in a 4.x thread, with the GIL held all that time.
        init.async_grab_camera_recovery = True
    init.set_from_serial_number(int(serial))
    cam = sl.Camera()
    err = cam.open(init)
    if is_warning(err):
        log.warning("camera %s: open() warns %s (%s); going on", serial, code_name(err), err)
    elif err != sl.ERROR_CODE.SUCCESS:
        try:
            cam.close()  # a failed open can leave the device claimed
        except Exception as exc:  # noqa: BLE001 - the open error is the one to report
            log.warning("camera %s: close after the failed open: %s", serial, exc)
        try:
            seen = [str(d.serial_number) for d in sl.Camera.get_device_list()]
        except Exception:  # noqa: BLE001 - only for the message
            seen = []
        raise CameraError(
            f"camera {serial} ({role.value}): open failed with {code_name(err)}. Cameras this machine "
            f"sees: "
            f"{seen or 'none'}. Check that it is plugged directly into the workstation (no hub or extension; a "
            f"ZED mini's USB-C cable works one way round), that the serial is right (ZED_Explorer lists it), "
            f"and that no other process has it open."
        )
    info = cam.get_camera_information()
    conf = getattr(info, "camera_configuration", info)  # SDK 3.8 has the fields on info itself
    resolution = getattr(conf, "resolution", None) or info.camera_resolution
    sensor_size = (int(resolution.width), int(resolution.height))
    left = conf.calibration_parameters.left_cam
    K = intrinsics_matrix(left.fx, left.fy, left.cx, left.cy)
    size = tuple(cfg.retrieve_size) if cfg.retrieve_size is not None else sensor_size
    return cam, _CameraInfo(
        model=str(getattr(info, "camera_model", "")),
        sensor_size=sensor_size,
        sensor_fps=float(getattr(conf, "fps", None) or getattr(info, "camera_fps", 0.0)),
        K_sensor=tuple(tuple(float(v) for v in row) for row in K),
        size=(int(size[0]), int(size[1])),
        sdk_version=sdk_version(sl),
    )


def _start_recording(sl: Any, cam: Any, serial: str, path: str, compression: str) -> None:
    params = sl.RecordingParameters(path, _enum(sl, "SVO_COMPRESSION_MODE", compression))
    err = cam.enable_recording(params)
    if err != sl.ERROR_CODE.SUCCESS:
        raise CameraError(f"camera {serial}: enable_recording({path}) failed with {err}")


class _Grabber:
    """One camera's grab and retrieve calls, with the return codes sorted out."""

    def __init__(self, sl: Any, cam: Any, cfg: ZedConfig, size: tuple[int, int]) -> None:
        self.sl, self.cam = sl, cam
        self.runtime = sl.RuntimeParameters()
        self.image, self.depth = sl.Mat(), sl.Mat()
        self.res = sl.Resolution(*size) if cfg.retrieve_size is not None else sl.Resolution(0, 0)

    def grab(self) -> str:
        """Grab; returns "" or the warning of a frame to use. Raises :class:`_Rejected` for a frame flagged
        bad, CameraError for a failed grab."""
        err = self.cam.grab(self.runtime)
        if is_warning(err):
            name = code_name(err)
            if name in REJECTED_WARNINGS:
                raise _Rejected(name)
            return name
        if err != self.sl.ERROR_CODE.SUCCESS:
            raise CameraError(f"grab returned {code_name(err)}")
        return ""

    def retrieve(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The grabbed frame: BGRA image, depth in metres (the SDK's buffers) and the IMAGE timestamp (ns)."""
        sl, cam = self.sl, self.cam
        for what, code in (
            ("retrieve_image", cam.retrieve_image(self.image, sl.VIEW.LEFT, sl.MEM.CPU, self.res)),
            ("retrieve_measure", cam.retrieve_measure(self.depth, sl.MEASURE.DEPTH, sl.MEM.CPU, self.res)),
        ):
            if code != sl.ERROR_CODE.SUCCESS and not is_warning(code):
                raise CameraError(f"{what} returned {code_name(code)}")
        image_ns = int(cam.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds())
        return self.image.get_data(), self.depth.get_data(), image_ns


class _Rejected(Exception):  # noqa: N818 - not an error: a grab whose frame is not used
    def __init__(self, code: str) -> None:
        super().__init__(code)
        self.code = code


def _capture(
    grabber: _Grabber,
    fps: int,
    *,
    stopped: Callable[[], bool],
    serve: Callable[[], None],
    deliver: Callable[[np.ndarray, np.ndarray, int, str], None],
    bad: Callable[[str, str | None], None],
    wait: Callable[[float], object],
) -> None:
    """The grab loop of a capture thread or process: grab, hand good frames to ``deliver`` and report
    rejected frames and failures to ``bad(description, rejected_code or None)``."""
    backoff = min(0.05, 1.0 / fps)
    while not stopped():
        serve()
        if stopped():
            break
        t0 = time.monotonic()
        try:
            warning = grabber.grab()
            bgra, depth, image_ns = grabber.retrieve()
            deliver(bgra, depth, image_ns, warning)
        except _Rejected as rejected:
            bad(f"grab returned {rejected.code} ({REJECTED_WARNINGS[rejected.code]})", rejected.code)
            if time.monotonic() - t0 < backoff / 4:  # a grab that returns at once must not spin
                wait(backoff)
        except Exception as exc:  # noqa: BLE001 - a failing grab is counted and reported, never fatal here
            if stopped():
                break
            bad(str(exc), None)
            # A failing grab often returns at once; do not spin on it.
            wait(backoff)


class _ShmLayout:
    """Shared memory of a capture process: an int64 header, then ``slots`` frames, each an (H, W, 3) uint8 rgb
    and an (H, W) float32 depth in metres (NaN where invalid), converted by the capture process so that
    ``read()`` only copies them out: the loop's process spends a memcpy per camera and tick, nothing else.

    Header: per slot ``k`` at ``4 k``: its frame's sequence number (1, 2, ...; -1 while the slot is being
    written, 0 never written), the SDK's IMAGE timestamp (ns) and the warning's ``ERROR_CODE`` value (0: none).
    The newest frame is the slot with the highest sequence; nothing is sent per frame, so the loop's process is
    not woken at the camera's rate."""

    def __init__(self, size: tuple[int, int], slots: int) -> None:
        w, h = size
        self.size, self.slots = (w, h), slots

        def align(n: int) -> int:
            return (n + 63) // 64 * 64

        self.header = align(8 * 4 * slots)
        self.image = align(h * w * 3)
        self.slot = self.image + align(h * w * 4)
        self.total = self.header + slots * self.slot

    def views(self, buf: Any) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        w, h = self.size
        header = np.ndarray((self.slots, 4), np.int64, buffer=buf, offset=0)
        images = [
            np.ndarray((h, w, 3), np.uint8, buffer=buf, offset=self.header + k * self.slot)
            for k in range(self.slots)
        ]
        depths = [
            np.ndarray((h, w), np.float32, buffer=buf, offset=self.header + k * self.slot + self.image)
            for k in range(self.slots)
        ]
        return header, images, depths


def _attach_shared_memory(name: str) -> shared_memory.SharedMemory:
    """Attach the parent's shared memory without this process's resource tracker adopting it (it would
    unlink it when this process ends; the parent owns it)."""
    try:
        return shared_memory.SharedMemory(name=name, track=False)  # type: ignore[call-arg] # Python 3.13+
    except TypeError:
        pass
    shm = shared_memory.SharedMemory(name=name)
    try:
        from multiprocessing import resource_tracker

        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 - at worst a warning at exit
        pass
    return shm


def _capture_process_main(conn: Connection, sl_name: str, serial: str, role: str, cfg: ZedConfig) -> None:
    """A camera's capture process (``capture="process"``): open it, then grab into shared memory until told
    to stop. Messages to the parent: ("opened", info) | ("error", text), then ("frame", seq, slot, image_ns,
    warning), ("bad", description, rejected_code), ("reply", request, error), and ("closed",) at the end."""
    try:
        # Ctrl-C reaches the whole process group: the parent closes us.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:
        pass
    gone = threading.Event()  # the parent is gone (its end of the pipe closed)

    def send(message: tuple) -> None:
        if gone.is_set():
            return
        try:
            conn.send(message)
        except (OSError, EOFError):
            gone.set()

    try:
        sl = importlib.import_module(sl_name)
        cam, info = _open_camera(sl, serial, CameraRole(role), cfg)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        send(
            (
                "error",
                str(exc) if isinstance(exc, CameraError) else f"camera {serial}: {type(exc).__name__}: {exc}",
            )
        )
        conn.close()
        return
    shm: shared_memory.SharedMemory | None = None
    views: list[Any] = []
    recording = False
    try:
        send(("opened", info))
        message = conn.recv()
        if message[0] != "shm":
            return
        _, name, slots = message
        shm = _attach_shared_memory(name)
        layout = _ShmLayout(info.size, slots)
        header, images, depths = views = list(layout.views(shm.buf))
        grabber = _Grabber(sl, cam, cfg, info.size)
        stop = threading.Event()
        sequence = 0

        def serve() -> None:
            nonlocal recording
            while not stop.is_set():
                try:
                    if not conn.poll():
                        return
                    request = conn.recv()
                except (OSError, EOFError):
                    stop.set()
                    return
                if request[0] == "stop":
                    stop.set()
                    return
                _, rid, op, args = request
                error = None
                try:
                    if op == "start_recording":
                        _start_recording(sl, cam, serial, *args)
                        recording = True
                    elif op == "stop_recording":
                        cam.disable_recording()
                        recording = False
                except Exception as exc:  # noqa: BLE001 - handed back to the caller
                    error = str(exc)
                send(("reply", rid, error))

        def deliver(bgra: np.ndarray, depth: np.ndarray, image_ns: int, warning: str) -> None:
            nonlocal sequence
            sequence += 1
            slot = sequence % slots
            header[slot, 0] = -1
            bgra_to_rgb(bgra, out=images[slot])
            depth_to_metres(depth, "METER", out=depths[slot])
            header[slot, 1] = image_ns
            header[slot, 2] = getattr(sl.ERROR_CODE, warning).value if warning else 0
            header[slot, 0] = sequence
            if warning:
                send(("warning", warning))

        _capture(
            grabber,
            cfg.fps,
            stopped=lambda: stop.is_set() or gone.is_set(),
            serve=serve,
            deliver=deliver,
            bad=lambda description, code: send(("bad", description, code, sequence)),
            wait=stop.wait,
        )
    except (OSError, EOFError):
        pass  # the parent went away
    finally:
        try:
            if recording:
                cam.disable_recording()
            cam.close()
        except Exception as exc:  # noqa: BLE001 - closing must not raise
            log.warning("camera %s: error while closing: %s", serial, exc)
        views.clear()
        if shm is not None:
            header = images = depths = None  # noqa: F841 - no view of the buffer may outlive it
            try:
                shm.close()
            except BufferError:
                pass
        send(("closed",))
        conn.close()


def _capture_child(fd: int) -> None:
    """The entry point of a capture process (``python -c``): the socket ``fd`` is its line to the parent."""
    conn = Connection(fd)
    try:
        sl_name, serial, role, cfg = conn.recv()
    except (EOFError, OSError):
        return
    _capture_process_main(conn, sl_name, serial, role, cfg)


#: Capture processes still running: terminated at exit if their camera was never disconnected.
_CHILDREN: weakref.WeakSet[subprocess.Popen] = weakref.WeakSet()


@atexit.register
def _end_children() -> None:
    for process in list(_CHILDREN):
        if process.poll() is None:
            process.terminate()


class ZedCamera(Camera):
    """One ZED, opened by serial, grabbed continuously by a thread or a child process (``config.capture``);
    ``read()`` returns the newest good frame.

    Args:
        serial: the camera's serial number (``ZED_Explorer`` lists it), as a string of digits.
        role: ``third_person`` (the ZED 2) or ``wrist`` (the ZED mini).
        config: how it is opened and read.
        clock: monotonic ns (``time.monotonic_ns``); tests pass a fake clock.
        wall_clock: wall-clock ns (``time.time_ns``), the SDK's time base; the same fake clock in tests.

    Counters: ``frames_captured`` (good frames), ``grab_failures``, ``frames_rejected`` (grabs flagged
    CORRUPTED_FRAME or CAMERA_REBOOTING), ``grab_warnings`` (good frames that came with a warning), ``n_stale``.
    ``capture_mode`` is ``"thread"`` or ``"process"`` once connected.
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
        self._latest: ZedFrame | None = None  # capture="thread"; a capture process's are in shared memory
        self._sequence = 0
        self._frames = 0
        self._last_read_sequence = -1
        self._failure: CameraError | None = None
        self._failure_as_of = 0  # capture="process": the frames there were when it was reported
        self._bad_in_row = 0
        self._bad_mark: int | None = None
        self._requests: queue.Queue[tuple[Callable[[], None], threading.Event, list[BaseException]]] = (
            queue.Queue()
        )
        # capture="process"
        self._process: Any = None
        self._conn: Connection | None = None
        self._send_lock = threading.Lock()
        self._shm: shared_memory.SharedMemory | None = None
        self._views: tuple[np.ndarray, list[np.ndarray], list[np.ndarray]] | None = None
        self._replies: dict[int, list[Any]] = {}
        self._next_request = 0
        self._copied: ZedFrame | None = None
        self.capture_mode = ""
        self.sdk_version = ""
        self.grab_failures = 0
        self.frames_rejected = 0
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
        self._sl = sl
        self.sdk_version = sdk_version(sl)
        self.capture_mode = resolve_capture(cfg.capture, self.sdk_version)
        self._stop.clear()
        self._failure = None
        self._latest = None
        self._copied = None
        self._bad_in_row = 0
        self._bad_mark = None
        self._frames = 0
        self._last_read_sequence = -1
        if self.capture_mode == "thread":
            cam, info = _open_camera(sl, self.serial, self.role, cfg)
            self._cam = cam
            self._apply(info)
            self._thread = threading.Thread(target=self._capture_loop, name=f"zed-{self.serial}", daemon=True)
            self._thread.start()
        else:
            self._start_process(sl)
        deadline = time.monotonic() + cfg.open_timeout_s
        while True:
            failure, first = self._failure, self.frames_captured > 0
            remaining = deadline - time.monotonic()
            if first or failure is not None or remaining <= 0:
                break
            with self._cond:  # notified by a frame (capture thread) or a failure; a capture process is polled
                self._cond.wait(min(remaining, 0.005 if self._views is not None else remaining))
        if not first:
            self._shutdown()
            raise failure or CameraError(
                f"camera {self.serial} ({self.role.value}) opened but delivered no frame within "
                f"{cfg.open_timeout_s:.1f} s; check its USB link (try a lower resolution or fps)."
            )
        log.info(
            "camera %s (%s, %s): %dx%d @ %.0f fps, retrieved at %dx%d, grabbed in a %s (ZED SDK %s)",
            self.serial,
            self.role.value,
            self.model,
            *self.sensor_size,
            self.sensor_fps,
            *self.size,
            "child process" if self.capture_mode == "process" else "thread",
            self.sdk_version or "?",
        )

    @property
    def frames_captured(self) -> int:
        """Good frames so far (a capture process counts them in shared memory)."""
        if self._views is not None:
            return self._newest_slot()[0]
        return self._frames

    def _apply(self, info: _CameraInfo) -> None:
        self.model = info.model
        self.sensor_size = info.sensor_size
        self.sensor_fps = info.sensor_fps
        self.size = info.size
        self.K = scale_intrinsics(np.array(info.K_sensor), self.sensor_size, self.size)
        if info.sdk_version:
            self.sdk_version = info.sdk_version

    def _start_process(self, sl: Any) -> None:
        """Start the capture process, wait for it to open the camera, give it its shared memory.

        A fresh interpreter (``python -c``), never a fork (the parent may hold CUDA, locks and threads) and not
        multiprocessing's spawn either, which re-runs the caller's main script: a user's script without an
        ``if __name__ == "__main__":`` guard would open the cameras again in every child.
        """
        ours, theirs = socket.socketpair()
        code = (
            f"import sys; sys.path[:0] = {[p for p in sys.path if isinstance(p, str)]!r}; "
            f"from robot.zed import _capture_child; _capture_child({theirs.fileno()})"
        )
        try:
            process = subprocess.Popen([sys.executable, "-c", code], pass_fds=(theirs.fileno(),))
        finally:
            theirs.close()
        _CHILDREN.add(process)
        conn = Connection(ours.detach())
        self._process, self._conn = process, conn
        conn.send((sl.__name__, self.serial, self.role.value, self.config))
        deadline = time.monotonic() + _PROCESS_OPEN_TIMEOUT_S
        while not conn.poll(0.05):
            if process.poll() is not None and not conn.poll(0):
                self._shutdown()
                raise CameraError(
                    f"camera {self.serial} ({self.role.value}): its capture process ended (exit code "
                    f"{process.returncode}) before it opened the camera"
                )
            if time.monotonic() > deadline:
                self._shutdown()
                raise CameraError(
                    f"camera {self.serial} ({self.role.value}): its capture process did not open the camera "
                    f"within {_PROCESS_OPEN_TIMEOUT_S:.0f} s"
                )
        try:
            message = conn.recv()
        except (EOFError, OSError):
            message = ("error", f"camera {self.serial} ({self.role.value}): its capture process ended")
        if message[0] == "error":
            self._shutdown()
            raise CameraError(message[1])
        info: _CameraInfo = message[1]
        self._apply(info)
        layout = _ShmLayout(info.size, _SHM_SLOTS)
        self._shm = shared_memory.SharedMemory(create=True, size=layout.total)
        self._views = layout.views(self._shm.buf)
        self._views[0][:] = 0
        conn.send(("shm", self._shm.name, _SHM_SLOTS))
        self._thread = threading.Thread(
            target=self._receive, args=(conn, process), name=f"zed-{self.serial}-receiver", daemon=True
        )
        self._thread.start()

    def _disconnect(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        self._stop.set()
        if self._process is not None:
            self._shutdown_process()
            return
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

    def _shutdown_process(self) -> None:
        process, conn = self._process, self._conn
        try:
            with self._send_lock:
                conn.send(("stop",))
        except (OSError, EOFError, AttributeError):
            pass
        try:
            process.wait(timeout=3.0)  # it closes the camera (and its recording) first
        except subprocess.TimeoutExpired:
            log.warning("camera %s: capture process did not stop; terminating it", self.serial)
            process.terminate()
            try:
                process.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=2.0)
        _CHILDREN.discard(process)
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if conn is not None:
            conn.close()
        if self._views is not None:
            self._frames = self._newest_slot()[0]
        self._views = None
        if self._shm is not None:
            try:
                self._shm.close()
                self._shm.unlink()
            except (BufferError, FileNotFoundError) as exc:
                log.warning("camera %s: shared memory: %s", self.serial, exc)
        self._process = self._conn = self._shm = self._thread = None
        self.recording = None

    # Capture -------------------------------------------------------------------------------------

    def _capture_loop(self) -> None:
        """capture="thread": the grab loop, in a thread of this process."""
        _capture(
            _Grabber(self._sl, self._cam, self.config, self.size),
            self.config.fps,
            stopped=self._stop.is_set,
            serve=self._serve_requests,
            deliver=lambda bgra, depth, image_ns, warning: self._publish(
                self._make_frame(bgra, depth, image_ns, warning), warning
            ),
            bad=self._bad,
            wait=self._stop.wait,
        )

    def _receive(self, conn: Connection, process: Any) -> None:
        """capture="process": what the capture process says, in a thread of this process."""
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                break
            kind = message[0]
            if kind == "bad":
                _, description, code, frames = message
                self._bad(description, code, frames)
            elif kind == "warning":
                self._count_warning(message[1])
            elif kind == "reply":
                _, rid, error = message
                waiting = self._replies.get(rid)
                if waiting is not None:
                    waiting[1] = error
                    waiting[0].set()
            elif kind == "closed":
                break
        if not self._stop.is_set():
            try:
                process.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                pass
            self._fail(
                CameraError(
                    f"camera {self.serial} ({self.role.value}): its capture process ended (exit code "
                    f"{process.returncode}); the SDK may have crashed (a hub or a bad cable often makes it). "
                    f"Reconnect the camera."
                ),
                as_of=2**62,  # for good: no frame comes after this
            )

    def _stamp(self, image_ns: int) -> tuple[int, int]:
        """(received on the monotonic clock, the SDK's own stamp) of a frame the SDK dated ``image_ns``."""
        now_mono, now_wall = self._clock(), self._wall_clock()
        # The SDK dates images by the wall clock; move that onto the monotonic clock every reading uses.
        received = min(image_ns - (now_wall - now_mono) if image_ns > 0 else now_mono, now_mono)
        return received, max(0, image_ns)

    def _make_frame(self, bgra: np.ndarray, depth: np.ndarray, image_ns: int, warning: str = "") -> ZedFrame:
        received, sdk_ns = self._stamp(image_ns)
        return ZedFrame(
            serial=self.serial,
            role=self.role,
            rgb=bgra_to_rgb(bgra),
            depth=depth_to_metres(depth, "METER"),
            K=self.K.copy(),
            timestamp_ns=received - self.config.capture_latency_ns,
            received_ns=received,
            sdk_timestamp_ns=sdk_ns,
            warning=warning,
        )

    def _count_warning(self, warning: str) -> None:
        self.grab_warnings += 1
        if self.grab_warnings == 1 or self.grab_warnings % 100 == 0:
            log.warning(
                "camera %s: grab warns %s (%d warnings so far); the frame is used",
                self.serial,
                warning,
                self.grab_warnings,
            )

    def _publish(self, frame: ZedFrame, warning: str) -> None:
        """capture="thread": a good new frame becomes the newest."""
        if warning:
            self._count_warning(warning)
        if self._failure is not None:
            log.warning("camera %s: frames flow again after %d bad grabs", self.serial, self._bad_in_row)
        self._bad_in_row = 0
        with self._cond:
            self._failure = None
            self._sequence += 1
            self._latest = dataclasses.replace(frame, sequence=self._sequence)
            self._frames += 1
            self._cond.notify_all()

    def _bad(self, description: str, rejected: str | None, frames: int | None = None) -> None:
        """A grab that failed, or whose frame the SDK flagged bad (``rejected``: its code): no new frame.
        ``frames``: a capture process's count of good frames so far (good frames since the last bad grab end
        a run of bad ones)."""
        if frames is not None:
            if frames != self._bad_mark:
                self._bad_in_row = 0
            self._bad_mark = frames
        self._bad_in_row += 1
        n, cfg = self._bad_in_row, self.config
        if n >= cfg.max_consecutive_failures and self._current_failure() is None:
            self._fail(
                CameraError(
                    f"camera {self.serial} ({self.role.value}): {n} grabs failed in a row (last: {description}). "
                    f"Check its USB cable (directly into the workstation, no hub; a ZED mini's USB-C plug works "
                    f"one way round) and that the USB controller can carry every camera (lower the resolution "
                    f"or fps). The other cameras keep running."
                ),
                as_of=frames or 0,
            )
        # counted once handled: whoever sees this count (a test stepping the fake) sees the failure too
        if rejected is None:
            self.grab_failures += 1
            return
        self.frames_rejected += 1
        if self.frames_rejected == 1 or self.frames_rejected % 100 == 0:
            log.warning(
                "camera %s: %s; frame rejected (%d so far): read() keeps the last good frame, which ages",
                self.serial,
                description,
                self.frames_rejected,
            )

    def _current_failure(self) -> CameraError | None:
        """The failure reported, unless a capture process has delivered good frames since."""
        failure = self._failure
        if failure is None or self._views is None or self._newest_slot()[0] <= self._failure_as_of:
            return failure
        with self._cond:
            if self._failure is failure:
                self._failure = None
        log.warning("camera %s: frames flow again after %d bad grabs", self.serial, self._bad_in_row)
        return None

    def _fail(self, error: CameraError, as_of: int = 0) -> None:
        with self._cond:
            self._failure = error
            self._failure_as_of = as_of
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

    def _in_capture_process(self, op: str, args: tuple, what: str, timeout_s: float = 3.0) -> None:
        """Have the capture process run ``op`` between two grabs."""
        self.require_connected()
        with self._send_lock:
            rid = self._next_request
            self._next_request += 1
            waiting: list[Any] = [threading.Event(), None]
            self._replies[rid] = waiting
            assert self._conn is not None
            self._conn.send(("call", rid, op, args))
        try:
            if not waiting[0].wait(timeout_s):
                raise CameraError(f"camera {self.serial}: {what} did not complete within {timeout_s:.0f} s")
        finally:
            self._replies.pop(rid, None)
        if waiting[1] is not None:
            raise CameraError(waiting[1])

    # Reading -------------------------------------------------------------------------------------

    def _newest_slot(self) -> tuple[int, int]:
        """(sequence, slot) of a capture process's newest frame; (0, -1) before its first."""
        assert self._views is not None
        sequences = self._views[0][:, 0]
        slot = int(np.argmax(sequences))
        sequence = int(sequences[slot])
        return (sequence, slot) if sequence > 0 else (0, -1)

    def _warning_name(self, value: int) -> str:
        if value == 0:
            return ""
        try:
            return code_name(self._sl.ERROR_CODE(value))
        except (ValueError, AttributeError, TypeError):
            return f"ERROR_CODE {value}"

    def _copy_out(self, sequence: int, slot: int) -> ZedFrame:
        """A capture process's frame, copied out of shared memory (the newest if it was overwritten)."""
        copied = self._copied
        if copied is not None and copied.sequence == sequence:
            return copied
        assert self._views is not None
        header, images, depths = self._views
        for _ in range(8):
            if header[slot, 0] == sequence:
                image_ns, warning = int(header[slot, 1]), int(header[slot, 2])
                rgb, depth = images[slot].copy(), depths[slot].copy()
                if header[slot, 0] == sequence:  # not rewritten meanwhile
                    received, sdk_ns = self._stamp(image_ns)
                    frame = ZedFrame(
                        serial=self.serial,
                        role=self.role,
                        rgb=rgb,
                        depth=depth,
                        K=self.K.copy(),
                        timestamp_ns=received - self.config.capture_latency_ns,
                        received_ns=received,
                        sdk_timestamp_ns=sdk_ns,
                        warning=self._warning_name(warning),
                        sequence=sequence,
                    )
                    self._copied = frame
                    return frame
            sequence, slot = self._newest_slot()  # newer frames took its slot: take the newest
        raise CameraError(f"camera {self.serial}: its frames were overwritten faster than read() copied them")

    def _newest(self) -> tuple[CameraError | None, ZedFrame | None]:
        """Wait up to ``read_timeout_s`` for a frame read() has not returned yet; (failure, newest frame)."""
        cfg = self.config
        if self._views is None:
            with self._cond:
                self._cond.wait_for(
                    lambda: (
                        self._failure is not None
                        or (self._latest is not None and self._latest.sequence != self._last_read_sequence)
                    ),
                    timeout=cfg.read_timeout_s,
                )
                return self._failure, self._latest
        deadline = time.monotonic() + cfg.read_timeout_s
        while True:
            failure = self._current_failure()
            sequence, slot = self._newest_slot()
            remaining = deadline - time.monotonic()
            if (
                failure is not None
                or (sequence > 0 and sequence != self._last_read_sequence)
                or remaining <= 0
            ):
                break
            with self._cond:  # a failure notifies; frames are polled
                self._cond.wait(min(remaining, 0.002))
        if failure is not None or sequence == 0:
            return failure, None
        return None, self._copy_out(sequence, slot)

    def _read(self) -> ZedFrame:
        cfg = self.config
        failure, frame = self._newest()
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
        return self._current_failure()

    # Recording -----------------------------------------------------------------------------------

    def start_recording(self, path: str | Path) -> Path:
        """Record an SVO (one frame per grab) to ``path`` until :meth:`stop_recording`; returns the path written,
        which SDK 5 makes ``.svo2`` (its recording format) where ``path`` says ``.svo``."""
        path = Path(path)
        if path.suffix == ".svo" and (parse_version(self.sdk_version) or (0,))[0] >= 5:
            path = path.with_suffix(".svo2")
        if self.recording is not None:
            raise CameraError(f"camera {self.serial} is already recording to {self.recording}")
        path.parent.mkdir(parents=True, exist_ok=True)
        what = "starting the SVO recording"
        if self._process is not None:
            self._in_capture_process("start_recording", (str(path), self.config.svo_compression), what)
        else:
            sl, cam = self._sl, self._cam
            self._in_capture_thread(
                lambda: _start_recording(sl, cam, self.serial, str(path), self.config.svo_compression), what
            )
        self.recording = path
        return path

    def stop_recording(self) -> Path | None:
        """Stop the SVO recording; returns its path (None if none was running)."""
        path = self.recording
        if path is None:
            return None
        what = "stopping the SVO recording"
        if self._process is not None:
            self._in_capture_process("stop_recording", (), what)
        else:
            self._in_capture_thread(self._cam.disable_recording, what)
        self.recording = None
        return path


def svo_path(episode_dir: str | Path, serial: str, *, sdk_major_version: int = 4) -> Path:
    """Where an episode's SVO of camera ``serial`` goes (DROID's layout: ``recordings/SVO/<serial>.svo``;
    ``.svo2`` from ZED SDK 5 on)."""
    suffix = ".svo2" if sdk_major_version >= 5 else ".svo"
    return Path(episode_dir) / "recordings" / "SVO" / f"{serial}{suffix}"
