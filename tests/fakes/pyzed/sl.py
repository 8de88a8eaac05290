"""A stand-in for ``pyzed.sl`` (stereolabs/zed-python-api) with the calls the ZED driver makes.

Names, signatures and defaults follow ``src/pyzed/sl.pyx`` of zed-python-api at ``v4.0.8`` (what
``get_sdk_version()`` reports by default) and, where :data:`SDK_VERSION` is set to a 5.x, ``v5.4.0``:
``Camera`` (``open``, ``close``, ``is_opened``, ``grab``, ``retrieve_image``, ``retrieve_measure``,
``get_timestamp``, ``get_camera_information``, ``enable_recording``, ``disable_recording``, static
``get_device_list`` and ``get_sdk_version``), ``InitParameters`` (4.0.8: ``camera_resolution=RESOLUTION.AUTO``,
``depth_mode=DEPTH_MODE.PERFORMANCE``, ``depth_stabilization=1``, ``enable_image_validity_check=False``; 5.4:
``DEPTH_MODE.NEURAL``, ``depth_stabilization=30`` and the validity check on; both
``coordinate_units=UNIT.MILLIMETER``: a driver that forgets to ask for metres gets millimetres, and
``async_grab_camera_recovery=False``), ``RuntimeParameters``, ``RecordingParameters``, ``Mat`` (``get_data`` gives
BGRA uint8 images and float32 depth), ``Resolution`` and the enums. ``str()`` of an ``ERROR_CODE`` or ``MODEL`` is
the SDK's ``toString`` ("CAMERA NOT DETECTED", "ZED 2", "ZED Mini"), not the member's name. The IMAGE timestamp is
when the SDK extracted the frame from the USB stream, after the exposure (``latency_s``).

The GIL, as the wrapper's source has it: up to 5.0.0-ea ``Camera.grab`` calls the C++ ``grab`` with the GIL held
(no ``with nogil`` anywhere in ``sl.pyx`` before 5.0.2; 21 blocks in 5.0.2, ``grab``, ``retrieve_*`` and
``get_timestamp`` among them). So a grab under an SDK older than 5.0.2 holds the GIL while it waits for the next
frame and while it computes the depth (``compute_s``): it sleeps in C through ``ctypes.PyDLL``, and no other
Python thread of the process runs meanwhile. From 5.0.2 on it waits with the GIL released.

Warnings, as the SDK signals them: ``ERROR_CODE`` has the SDK's negative values for warnings (4.0.8:
``CORRUPTED_FRAME`` -2 and ``CAMERA_REBOOTING`` -1; 4.2 adds ``SENSORS_DATA_REQUIRED`` -3 and
``CONFIGURATION_FALLBACK`` -4; 5.x ``POTENTIAL_CALIBRATION_ISSUE`` -5 and ``SENSOR_CONFIGURATION_CHANGED`` -6;
every failure is positive, and 5.x maps a C value it does not know to ``FAILURE``). 5.x's ``ERROR_CODE`` orders
by value (``err <= ERROR_CODE.SUCCESS``: success or a warning); 4.x's does not (a ``TypeError``). What a
warning grab delivers: ``CORRUPTED_FRAME`` a new frame whose colours are invalid (5.x: "green/purple images";
4.x reports it only with ``enable_image_validity_check``, off by default there); ``CAMERA_REBOOTING`` no new
frame at all (the IMAGE timestamp and the retrieved image stay those of the last frame; with
``async_grab_camera_recovery`` off the grab instead blocks through the reboot and returns the next frame); the
others a good new frame.

Cameras are :class:`FakeZedDevice` objects registered by serial with :func:`add_device`. Each sees a flat
wall ``wall_depth_m`` in front of it (depth is exactly that, in the units asked for, except a few
invalid pixels: NaN, +inf and -inf as the SDK reports them), and the left image is a constant colour with a
known BGR order. By default ``grab()`` paces itself to the camera's frame rate on the wall clock; a device made
with ``clock=`` (a :class:`fakes.clock.FakeClock`) is stepped instead: each :meth:`FakeZedDevice.deliver` lets
one grab return, dated by that clock, so no test depends on the scheduler (a stepped grab waits for its
delivery with the GIL released, whatever the version: the test thread must run to deliver). Fault switches on
the device: ``unplug()`` (grab returns CAMERA_NOT_DETECTED), ``drop_next(n)`` (n grabs fail with FAILURE),
``warn_next(n, code)`` (n grabs return a warning code, delivering what the SDK delivers with it),
``raise_next(n)`` (n grabs raise), ``stall()`` / ``resume()`` (grab blocks: frames stop arriving),
``refuse_open`` and ``open_error`` (open fails; with ``open_error`` the failed camera keeps the device claimed
until it is closed, as the SDK's does).

Other processes: a driver that grabs in a child process (``robot.zed``'s ``capture="process"``) imports this
module there by name. The first :func:`add_device` of a process starts a hub (a thread serving a Unix socket in
a temporary folder, named in the environment that children inherit); a ``Camera`` made in a child of that
process is a proxy of a ``Camera`` in the hub, so the devices, their fault switches, stepped deliveries, clocks
and ``SDK_VERSION`` are the parent's, while the child's grab waits (and holds its own GIL) in the child. Images
and depth are made in the child from a small description of the frame, so no frame crosses the socket.
"""

from __future__ import annotations

import atexit
import ctypes
import dataclasses
import enum
import os
import re
import shutil
import tempfile
import threading
import time
from multiprocessing.connection import Client, Connection, Listener
from pathlib import Path
from typing import Any

import numpy as np

#: What ``Camera.get_sdk_version()`` returns; tests set "5.4.0" for SDK 5 behaviour.
SDK_VERSION = "4.0.8"

#: The first wrapper version whose ``grab`` releases the GIL (``with nogil``).
NOGIL_VERSION = (5, 0, 2)


_CHILD_VERSION: str | None = None


def _version() -> str:
    """This process's SDK version: :data:`SDK_VERSION`, or (asked once) the hub's in a child process."""
    global _CHILD_VERSION
    if _remote_hub() is None:
        return SDK_VERSION
    if _CHILD_VERSION is None:
        _CHILD_VERSION = str(_hub_call(None, "version"))
    return _CHILD_VERSION


def _parse(version: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", version)[:3])


def _sdk_major() -> int:
    return _parse(_version())[0]


def grab_releases_gil() -> bool:
    """Whether this version's ``grab`` waits with the GIL released (from 5.0.2: ``with nogil``)."""
    return _parse(_version()) >= NOGIL_VERSION


_LIBC: Any = None

#: Seconds this process's grabs have spent holding the GIL (only an SDK before 5.0.2 holds it).
gil_held_s = 0.0


def hold_gil_sleep(seconds: float) -> None:
    """Sleep in C through ``ctypes.PyDLL`` (which does not release the GIL): no other Python thread runs."""
    global _LIBC, gil_held_s
    gil_held_s += max(seconds, 0.0)
    if _LIBC is None:
        _LIBC = ctypes.PyDLL(None)  # the process's own symbols: libc's usleep
    us = int(seconds * 1e6)
    while us > 0:
        chunk = min(us, 999_999)  # usleep takes less than a second
        _LIBC.usleep(ctypes.c_uint(chunk))
        us -= chunk


def _sdk_wait(seconds: float) -> None:
    """How the SDK's grab waits: holding the GIL before 5.0.2, releasing it from 5.0.2 on."""
    if seconds <= 0:
        return
    if grab_releases_gil():
        time.sleep(seconds)
    else:
        hold_gil_sleep(seconds)


class _Enum(enum.Enum):
    def __str__(self) -> str:  # pyzed prints most enum values by name
        return self.name

    def __repr__(self) -> str:
        return self.name


class ERROR_CODE(_Enum):
    SENSOR_CONFIGURATION_CHANGED = -6
    POTENTIAL_CALIBRATION_ISSUE = -5
    CONFIGURATION_FALLBACK = -4
    SENSORS_DATA_REQUIRED = -3
    CORRUPTED_FRAME = -2
    CAMERA_REBOOTING = -1
    SUCCESS = 0
    FAILURE = 1
    NO_GPU_COMPATIBLE = 2
    NOT_ENOUGH_GPU_MEMORY = 3
    CAMERA_NOT_DETECTED = 4
    SENSORS_NOT_INITIALIZED = 5
    SENSORS_NOT_AVAILABLE = 6
    INVALID_RESOLUTION = 7
    LOW_USB_BANDWIDTH = 8
    CALIBRATION_FILE_NOT_AVAILABLE = 9
    INVALID_CALIBRATION_FILE = 10
    INVALID_SVO_FILE = 11
    SVO_RECORDING_ERROR = 12
    END_OF_SVOFILE_REACHED = 13
    SVO_UNSUPPORTED_COMPRESSION = 14
    INVALID_COORDINATE_SYSTEM = 15
    INVALID_FIRMWARE = 16
    INVALID_FUNCTION_PARAMETERS = 17
    CUDA_ERROR = 18
    CAMERA_NOT_INITIALIZED = 19
    NVIDIA_DRIVER_OUT_OF_DATE = 20
    INVALID_FUNCTION_CALL = 21
    CORRUPTED_SDK_INSTALLATION = 22
    INCOMPATIBLE_SDK_VERSION = 23
    INVALID_AREA_FILE = 24
    INCOMPATIBLE_AREA_FILE = 25
    CAMERA_FAILED_TO_SETUP = 26
    CAMERA_DETECTION_ISSUE = 27
    CANNOT_START_CAMERA_STREAM = 28
    NO_GPU_DETECTED = 29
    PLANE_NOT_FOUND = 30
    MODULE_NOT_COMPATIBLE_WITH_CAMERA = 31
    MOTION_SENSORS_REQUIRED = 32
    MODULE_NOT_COMPATIBLE_WITH_CUDA_VERSION = 33

    def __str__(self) -> str:  # sl.pyx: toString(<c_ERROR_CODE>...), the SDK's words
        return self.name.replace("_", " ")

    def __repr__(self) -> str:
        return str(self)

    # 5.x orders the codes by value (``err <= SUCCESS``: success or a warning); 4.x's plain Enum does not.
    def _order(self, other: object) -> tuple[int, int] | None:
        if not isinstance(other, ERROR_CODE) or _sdk_major() < 5:
            return None
        return self.value, other.value

    def __lt__(self, other: object) -> bool:
        pair = self._order(other)
        return NotImplemented if pair is None else pair[0] < pair[1]

    def __le__(self, other: object) -> bool:
        pair = self._order(other)
        return NotImplemented if pair is None else pair[0] <= pair[1]

    def __gt__(self, other: object) -> bool:
        pair = self._order(other)
        return NotImplemented if pair is None else pair[0] > pair[1]

    def __ge__(self, other: object) -> bool:
        pair = self._order(other)
        return NotImplemented if pair is None else pair[0] >= pair[1]


class RESOLUTION(_Enum):
    HD2K = 0
    HD1080 = 1
    HD720 = 2
    VGA = 3
    AUTO = 4


class DEPTH_MODE(_Enum):
    NONE = 0
    PERFORMANCE = 1
    QUALITY = 2
    ULTRA = 3
    NEURAL = 4


class UNIT(_Enum):
    MILLIMETER = 0
    CENTIMETER = 1
    METER = 2
    INCH = 3
    FOOT = 4


class COORDINATE_SYSTEM(_Enum):
    IMAGE = 0
    LEFT_HANDED_Y_UP = 1
    RIGHT_HANDED_Y_UP = 2
    RIGHT_HANDED_Z_UP = 3
    LEFT_HANDED_Z_UP = 4
    RIGHT_HANDED_Z_UP_X_FWD = 5


class VIEW(_Enum):
    LEFT = 0
    RIGHT = 1
    LEFT_GRAY = 2
    RIGHT_GRAY = 3
    LEFT_UNRECTIFIED = 4
    RIGHT_UNRECTIFIED = 5
    LEFT_UNRECTIFIED_GRAY = 6
    RIGHT_UNRECTIFIED_GRAY = 7
    SIDE_BY_SIDE = 8
    DEPTH = 9
    CONFIDENCE = 10
    NORMALS = 11
    DEPTH_RIGHT = 12
    NORMALS_RIGHT = 13


class MEASURE(_Enum):
    DISPARITY = 0
    DEPTH = 1
    CONFIDENCE = 2
    XYZ = 3
    XYZRGBA = 4
    XYZBGRA = 5
    XYZARGB = 6
    XYZABGR = 7
    NORMALS = 8
    DISPARITY_RIGHT = 9
    DEPTH_RIGHT = 10
    XYZ_RIGHT = 11
    XYZRGBA_RIGHT = 12
    XYZBGRA_RIGHT = 13
    XYZARGB_RIGHT = 14
    XYZABGR_RIGHT = 15
    NORMALS_RIGHT = 16
    DEPTH_U16_MM = 17
    DEPTH_U16_MM_RIGHT = 18


class MEM(_Enum):
    CPU = 0
    GPU = 1


class FLIP_MODE(_Enum):
    OFF = 0
    ON = 1
    AUTO = 2


class SVO_COMPRESSION_MODE(_Enum):
    LOSSLESS = 0
    H264 = 1
    H265 = 2
    H264_LOSSLESS = 3
    H265_LOSSLESS = 4


class TIME_REFERENCE(_Enum):
    IMAGE = 0
    CURRENT = 1


class MODEL(_Enum):
    ZED = 0
    ZED_M = 1
    ZED2 = 2
    ZED2i = 3
    ZED_X = 4
    ZED_XM = 5

    def __str__(self) -> str:  # sl.pyx: toString(<c_MODEL>...)
        return {
            "ZED": "ZED",
            "ZED_M": "ZED Mini",
            "ZED2": "ZED 2",
            "ZED2i": "ZED 2i",
            "ZED_X": "ZED X",
            "ZED_XM": "ZED X Mini",
        }[self.name]

    def __repr__(self) -> str:
        return str(self)


class CAMERA_STATE(_Enum):
    AVAILABLE = 0
    NOT_AVAILABLE = 1


#: Native size and frame rates of each mode (ZED 2 / ZED mini).
_MODES = {
    RESOLUTION.HD2K: ((2208, 1242), (15,)),
    RESOLUTION.HD1080: ((1920, 1080), (30, 15)),
    RESOLUTION.HD720: ((1280, 720), (60, 30, 15)),
    RESOLUTION.VGA: ((672, 376), (100, 60, 30, 15)),
}

#: The factory calibration of the fake cameras' left eye at HD720 (rectified: no distortion).
HD720_LEFT = {"fx": 700.0, "fy": 701.0, "cx": 641.5, "cy": 362.25}

#: The fake left image's colour, as the camera delivers it (B, G, R, A).
BGRA = (30, 120, 210, 255)


class Resolution:
    def __init__(self, width: int = 0, height: int = 0) -> None:
        self.width = int(width)
        self.height = int(height)

    def area(self) -> int:
        return self.width * self.height


@dataclasses.dataclass
class CameraParameters:
    fx: float
    fy: float
    cx: float
    cy: float
    disto: list[float]
    image_size: Resolution
    h_fov: float = 0.0
    v_fov: float = 0.0


@dataclasses.dataclass
class CalibrationParameters:
    left_cam: CameraParameters
    right_cam: CameraParameters
    stereo_transform: Any = None

    def get_camera_baseline(self) -> float:
        return 0.12


@dataclasses.dataclass
class CameraConfiguration:
    resolution: Resolution
    fps: float
    calibration_parameters: CalibrationParameters
    calibration_parameters_raw: CalibrationParameters
    firmware_version: int = 1523


@dataclasses.dataclass
class CameraInformation:
    serial_number: int
    camera_model: MODEL
    camera_configuration: CameraConfiguration


@dataclasses.dataclass
class DeviceProperties:
    serial_number: int
    camera_model: MODEL
    camera_state: CAMERA_STATE
    id: int
    path: str


class Timestamp:
    def __init__(self, ns: int = 0) -> None:
        self._ns = int(ns)

    def get_nanoseconds(self) -> int:
        return self._ns

    def get_microseconds(self) -> int:
        return self._ns // 1000

    def get_milliseconds(self) -> int:
        return self._ns // 1_000_000

    def get_seconds(self) -> int:
        return self._ns // 1_000_000_000


class InitParameters:
    """The SDK's defaults (4.0.8, or 5.4 when :data:`SDK_VERSION` is 5.x); every field is a settable attribute.

    ``enable_image_validity_check``: 4.0.8 False, 5.4 True (an int there); ``async_grab_camera_recovery``: False
    in both (a rebooting camera's grab blocks until it is back or times out).
    """

    def __init__(
        self,
        camera_resolution: RESOLUTION = RESOLUTION.AUTO,
        camera_fps: int = 0,
        svo_real_time_mode: bool = False,
        depth_mode: DEPTH_MODE | None = None,
        coordinate_units: UNIT = UNIT.MILLIMETER,
        coordinate_system: COORDINATE_SYSTEM = COORDINATE_SYSTEM.IMAGE,
        sdk_verbose: int = 0,
        sdk_gpu_id: int = -1,
        depth_minimum_distance: float = -1.0,
        depth_maximum_distance: float = -1.0,
        camera_disable_self_calib: bool = False,
        camera_image_flip: FLIP_MODE = FLIP_MODE.AUTO,
        enable_right_side_measure: bool = False,
        depth_stabilization: int | None = None,
        enable_image_validity_check: bool | int | None = None,
        async_grab_camera_recovery: bool = False,
        grab_compute_capping_fps: float = 0.0,
        **kwargs: Any,
    ) -> None:
        sdk5 = _sdk_major() >= 5
        if enable_image_validity_check is None:
            enable_image_validity_check = 1 if sdk5 else False
        self.enable_image_validity_check = enable_image_validity_check
        self.async_grab_camera_recovery = async_grab_camera_recovery
        self.grab_compute_capping_fps = grab_compute_capping_fps
        if depth_mode is None:
            depth_mode = DEPTH_MODE.NEURAL if sdk5 else DEPTH_MODE.PERFORMANCE
        if depth_stabilization is None:
            depth_stabilization = 30 if sdk5 else 1
        self.camera_resolution = camera_resolution
        self.camera_fps = camera_fps
        self.svo_real_time_mode = svo_real_time_mode
        self.depth_mode = depth_mode
        self.coordinate_units = coordinate_units
        self.coordinate_system = coordinate_system
        self.sdk_verbose = sdk_verbose
        self.sdk_gpu_id = sdk_gpu_id
        self.depth_minimum_distance = depth_minimum_distance
        self.depth_maximum_distance = depth_maximum_distance
        self.camera_disable_self_calib = camera_disable_self_calib
        self.camera_image_flip = camera_image_flip
        self.enable_right_side_measure = enable_right_side_measure
        self.depth_stabilization = depth_stabilization
        for key, value in kwargs.items():
            setattr(self, key, value)
        self._serial: int | None = None
        self._svo: str | None = None
        self._camera_id: int | None = None

    def set_from_serial_number(self, serial_number: int) -> None:
        if not isinstance(serial_number, int):
            raise TypeError("serial_number must be an int")
        self._serial = serial_number

    def set_from_camera_id(self, id: int) -> None:  # noqa: A002 - the SDK's name
        self._camera_id = id

    def set_from_svo_file(self, svo_input_filename: str) -> None:
        self._svo = svo_input_filename

    def set_from_stream(self, sender_ip: str, port: int = 30000) -> None:
        raise NotImplementedError("the fake has no network streaming")


class RuntimeParameters:
    def __init__(
        self,
        enable_depth: bool = True,
        enable_fill_mode: bool = False,
        confidence_threshold: int = 100,
        texture_confidence_threshold: int = 100,
        **kwargs: Any,
    ) -> None:
        self.enable_depth = enable_depth
        self.enable_fill_mode = enable_fill_mode
        self.confidence_threshold = confidence_threshold
        self.texture_confidence_threshold = texture_confidence_threshold


class RecordingParameters:
    def __init__(
        self,
        video_filename: str = "myRecording.svo",
        compression_mode: SVO_COMPRESSION_MODE = SVO_COMPRESSION_MODE.H264,
        target_framerate: int = 0,
        bitrate: int = 0,
        transcode_streaming_input: bool = False,
    ) -> None:
        self.video_filename = video_filename
        self.compression_mode = compression_mode
        self.target_framerate = target_framerate
        self.bitrate = bitrate
        self.transcode_streaming_input = transcode_streaming_input


class Mat:
    def __init__(self) -> None:
        self._data: np.ndarray | None = None

    def get_data(self, memory_type: MEM = MEM.CPU, deep_copy: bool = False) -> np.ndarray:
        if self._data is None:
            raise RuntimeError("Mat is empty")
        return self._data.copy() if deep_copy else self._data

    def get_width(self) -> int:
        return 0 if self._data is None else int(self._data.shape[1])

    def get_height(self) -> int:
        return 0 if self._data is None else int(self._data.shape[0])


# The fake devices ---------------------------------------------------------------------------------

_UNIT_PER_METRE = {
    UNIT.MILLIMETER: 1000.0,
    UNIT.CENTIMETER: 100.0,
    UNIT.METER: 1.0,
    UNIT.INCH: 1 / 0.0254,
    UNIT.FOOT: 1 / 0.3048,
}

#: The colour (B, G, R, A) of a frame the SDK flags CORRUPTED_FRAME: "invalid colors (green/purple images)".
CORRUPTED_BGRA = (255, 0, 255, 255)


class FakeZedDevice:
    """One plugged-in camera and its fault switches.

    Attributes:
        serial: the serial number.
        model: ``MODEL.ZED2`` or ``MODEL.ZED_M``...
        wall_depth_m: the depth (m) of the flat wall every pixel sees.
        latency_s: how long before its IMAGE timestamp (the extraction from the USB stream) the frame was exposed.
        compute_s: how long a grab computes (rectification, depth) once its frame is there; with the GIL held
            before SDK 5.0.2, as the frame wait.
        clock: None (paced on the wall clock) or a ``FakeClock``: stepped by :meth:`deliver`, dated by it.
        copy_to_child: a child process that opens this camera works on a copy of the device made then, with no
            call to the hub per grab (for benchmarks: the hub's calls cost the parent time the real SDK does not);
            fault switches, counters and ``in_use`` then stay the parent's and do not reach the copy.
        grabs: grabs that returned a new frame so far; ``exposure_ns``: the true exposure time of the last one;
        ``opened_with``: the InitParameters of the last ``open``.
    """

    def __init__(
        self,
        serial: int,
        *,
        model: MODEL = MODEL.ZED2,
        wall_depth_m: float = 1.25,
        latency_s: float = 0.01,
        compute_s: float = 0.002,
        clock: Any = None,
        copy_to_child: bool = False,
    ) -> None:
        if copy_to_child and clock is not None:
            raise ValueError("a device copied to a child process is paced by the wall clock: no clock=")
        self.serial = int(serial)
        self.copy_to_child = copy_to_child
        self.model = model
        self.wall_depth_m = wall_depth_m
        self.latency_s = latency_s
        self.compute_s = compute_s
        self.clock = clock
        self.refuse_open = False
        self.open_error: ERROR_CODE | None = None
        self.plugged = True
        self._drop = 0
        self._warn: list[ERROR_CODE] = []
        self._raise = 0
        self._deliverable = 0
        self._step = threading.Condition()
        self._running = threading.Event()
        self._running.set()
        self.grabs = 0
        # Stepped devices: how many grabs are blocked now waiting for a delivery (lets a test know the
        # capture thread sits in a grab, not between two).
        self.grabs_waiting = 0
        self.exposure_ns = 0
        self.opened_with: InitParameters | None = None
        self.in_use = False

    def unplug(self) -> None:
        self.plugged = False

    def plug(self) -> None:
        self.plugged = True

    def drop_next(self, n: int) -> None:
        """The next ``n`` grabs fail (FAILURE) without a frame."""
        self._drop = n

    def warn_next(self, n: int, code: ERROR_CODE = ERROR_CODE.CORRUPTED_FRAME) -> None:
        """The next ``n`` grabs return the negative (warning) ``code``, with what the SDK delivers with it:
        CORRUPTED_FRAME a new frame of invalid colours, CAMERA_REBOOTING no new frame (or, with
        ``async_grab_camera_recovery`` off, a grab that blocks ``n`` frame periods and then delivers), the others
        a good new frame."""
        if code.value >= 0:
            raise ValueError(f"{code.name} is not a warning")
        self._warn = [code] * n

    def release(self) -> None:
        """Stepped devices: every grab from now on returns at once (lets a capture thread finish)."""
        self.deliver(10**9)

    def deliver(self, n: int = 1) -> None:
        """Stepped devices (``clock=``): let ``n`` more grabs return."""
        if self.clock is None:
            raise RuntimeError("deliver() is for a device made with clock=")
        with self._step:
            self._deliverable += n
            self._step.notify_all()

    def raise_next(self, n: int) -> None:
        self._raise = n

    def stall(self) -> None:
        """grab() blocks until :meth:`resume` (a camera that stops delivering frames)."""
        self._running.clear()

    def resume(self) -> None:
        self._running.set()


_DEVICES: dict[int, FakeZedDevice] = {}


def add_device(serial: int, **kwargs: Any) -> FakeZedDevice:
    if _remote_hub() is None:
        _start_hub()
    device = FakeZedDevice(serial, **kwargs)
    _DEVICES[device.serial] = device
    return device


def reset() -> None:
    global SDK_VERSION
    for device in _DEVICES.values():
        device.resume()
    _DEVICES.clear()
    SDK_VERSION = "4.0.8"


def _left_params(size: tuple[int, int]) -> CameraParameters:
    sx, sy = size[0] / 1280.0, size[1] / 720.0
    p = HD720_LEFT
    return CameraParameters(
        fx=p["fx"] * sx,
        fy=p["fy"] * sy,
        cx=p["cx"] * sx,
        cy=p["cy"] * sy,
        disto=[0.0] * 5,
        image_size=Resolution(*size),
    )


@dataclasses.dataclass(frozen=True)
class _Frame:
    """What a grab delivered, small enough to cross the hub's socket: the retrieved image and depth are made
    from it where the ``Camera`` is."""

    image_ns: int
    bgra: tuple[int, int, int, int]
    depth: float  # in the units the camera was opened with


def _device_list() -> list[DeviceProperties]:
    return [
        DeviceProperties(
            serial_number=d.serial,
            camera_model=d.model,
            camera_state=CAMERA_STATE.NOT_AVAILABLE if d.in_use else CAMERA_STATE.AVAILABLE,
            id=i,
            path=f"/dev/video{2 * i}",
        )
        for i, d in enumerate(_DEVICES.values())
        if d.plugged
    ]


class _DeviceSide:
    """The part of a ``Camera`` that touches the devices: in this process, or in the hub for a child's camera."""

    def __init__(self) -> None:
        self.device: FakeZedDevice | None = None
        self.init: InitParameters | None = None
        self.size = (0, 0)
        self.fps = 0
        self.recording: Path | None = None
        self.recorded = 0

    def open(self, init: InitParameters) -> tuple[ERROR_CODE, int, tuple[int, int], bool]:
        device = (
            _DEVICES.get(init._serial) if init._serial is not None else next(iter(_DEVICES.values()), None)
        )
        if device is None or not device.plugged or device.refuse_open:
            return ERROR_CODE.CAMERA_NOT_DETECTED, 0, (0, 0), False
        if device.in_use:
            return ERROR_CODE.CAMERA_DETECTION_ISSUE, 0, (0, 0), False
        if device.open_error is not None:
            # The SDK claimed the device before the setup failed; it stays claimed until close().
            self.device = device
            device.in_use = True
            return device.open_error, 0, (0, 0), False
        size, rates = _MODES.get(init.camera_resolution, _MODES[RESOLUTION.HD720])
        fps = init.camera_fps if init.camera_fps in rates else rates[min(1, len(rates) - 1)]
        self.device, self.init, self.size, self.fps = device, init, size, fps
        device.in_use = True
        device.opened_with = init
        return ERROR_CODE.SUCCESS, fps, size, device.clock is not None

    def close(self) -> None:
        if self.device is not None:
            self.device.in_use = False
        self.device = None
        self.recording = None

    def child_copy(self, serial: int | None) -> dict[str, Any] | None:
        """The hub: what a child needs to make its own copy of a ``copy_to_child`` device, else None."""
        device = _DEVICES.get(serial) if serial is not None else None
        if device is None or not device.copy_to_child:
            return None
        return {
            "serial": device.serial,
            "model": device.model,
            "wall_depth_m": device.wall_depth_m,
            "latency_s": device.latency_s,
            "compute_s": device.compute_s,
        }

    def require(self) -> FakeZedDevice:
        if self.device is None:
            raise RuntimeError("camera not opened")
        return self.device

    def wait_delivery(self) -> bool:
        """Stepped devices: wait (GIL released) for the test to deliver a frame; False if closed meanwhile."""
        device = self.device
        if device is None:
            return False
        with device._step:
            device.grabs_waiting += 1
            try:
                while device._deliverable <= 0:
                    device._step.wait(timeout=0.01)
                    if self.device is None:
                        return False
            finally:
                device.grabs_waiting -= 1
            device._deliverable -= 1
        return True

    def now_ns(self) -> int:
        device = self.device
        return device.clock() if device is not None and device.clock is not None else time.time_ns()

    def outcome(self, stepped_wait: bool) -> tuple[ERROR_CODE, _Frame | None, float, float]:
        """One grab's result once its frame period has passed: (code, the new frame or None, seconds the grab
        computes, seconds it blocks more: a rebooting camera without async recovery)."""
        device = self.device
        if device is None:
            return ERROR_CODE.CAMERA_NOT_INITIALIZED, None, 0.0, 0.0
        if stepped_wait and device.clock is not None and not self.wait_delivery():
            return ERROR_CODE.CAMERA_NOT_INITIALIZED, None, 0.0, 0.0
        while not device._running.wait(timeout=0.01):
            if self.device is None:
                return ERROR_CODE.CAMERA_NOT_INITIALIZED, None, 0.0, 0.0
        if device._raise > 0:
            device._raise -= 1
            raise RuntimeError(f"fake ZED {device.serial}: grab raised (fault switch)")
        if not device.plugged:
            return ERROR_CODE.CAMERA_NOT_DETECTED, None, 0.0, 0.0
        if device._drop > 0:
            device._drop -= 1
            return ERROR_CODE.FAILURE, None, 0.0, 0.0
        assert self.init is not None
        code, bgra, block_s = ERROR_CODE.SUCCESS, BGRA, 0.0
        if device._warn:
            code = device._warn.pop()
            if code is ERROR_CODE.CAMERA_REBOOTING:
                if self.init.async_grab_camera_recovery:
                    return code, None, 0.0, 0.0  # no new frame: the last one stays in the buffers
                # Without async recovery the grab blocks through the reboot and returns the next frame.
                block_s = (len(device._warn) + 1) / max(self.fps, 1)
                device._warn.clear()
                code = ERROR_CODE.SUCCESS
            elif code is ERROR_CODE.CORRUPTED_FRAME:
                if not self.init.enable_image_validity_check:
                    code = ERROR_CODE.SUCCESS  # not checked: the bad frame is handed out as good
                bgra = CORRUPTED_BGRA
        # IMAGE time: when the frame was taken off the USB stream, latency_s after its exposure.
        image_ns = self.now_ns()
        device.exposure_ns = image_ns - int(device.latency_s * 1e9)
        device.grabs += 1
        if self.recording is not None:
            self.recorded += 1
            with self.recording.open("a") as f:
                f.write(f"frame {self.recorded} {image_ns}\n")
        depth = device.wall_depth_m * _UNIT_PER_METRE[self.init.coordinate_units]
        return code, _Frame(image_ns, bgra, depth), device.compute_s, block_s

    def information(self, resizer: Resolution | None) -> CameraInformation:
        device = self.require()
        size = _out_size(self.size, resizer)
        left = _left_params(size)
        calib = CalibrationParameters(left_cam=left, right_cam=dataclasses.replace(left))
        config = CameraConfiguration(
            resolution=Resolution(*size),
            fps=float(self.fps),
            calibration_parameters=calib,
            calibration_parameters_raw=calib,
        )
        return CameraInformation(
            serial_number=device.serial, camera_model=device.model, camera_configuration=config
        )

    def init_parameters(self) -> InitParameters:
        assert self.init is not None
        return self.init

    def enable_recording(self, record: RecordingParameters) -> ERROR_CODE:
        self.require()
        path = Path(record.video_filename)
        if not path.parent.is_dir():
            return ERROR_CODE.SVO_RECORDING_ERROR
        path.write_text(f"fake SVO {record.compression_mode.name}\n")
        self.recording = path
        self.recorded = 0
        return ERROR_CODE.SUCCESS

    def disable_recording(self) -> None:
        self.recording = None


def _out_size(size: tuple[int, int], resolution: Resolution | None) -> tuple[int, int]:
    if resolution is None or resolution.width == 0 or resolution.height == 0:
        return size
    return resolution.width, resolution.height


class Camera:
    def __init__(self) -> None:
        hub = _remote_hub()
        self._side: _DeviceSide | None = _DeviceSide() if hub is None else None
        self._conn: Connection | None = None  # to the hub, in a child process
        self._opened = False
        self._size = (0, 0)
        self._fps = 0
        self._stepped = False
        self._next_frame = 0.0
        self._frame: _Frame | None = None
        self._templates: dict[tuple, np.ndarray] = {}

    def _call(self, method: str, *args: Any) -> Any:
        """A device-side call: here, or in the hub for a camera made in a child process."""
        if self._side is not None:
            return getattr(self._side, method)(*args)
        if self._conn is None:
            self._conn = _hub_connect()
        return _hub_call(self._conn, method, *args)

    @staticmethod
    def get_device_list() -> list[DeviceProperties]:
        return _device_list() if _remote_hub() is None else _hub_call(None, "devices")

    @staticmethod
    def get_sdk_version() -> str:
        return _version()

    def open(self, py_init: InitParameters | None = None) -> ERROR_CODE:
        init = py_init or InitParameters()
        if self._side is None:
            copy = self._call("child_copy", init._serial)
            if copy is not None:  # this process works on its own copy of the device: no more hub calls
                _DEVICES[copy["serial"]] = FakeZedDevice(**copy)
                self._side = _DeviceSide()
                if self._conn is not None:
                    self._conn.close()
                    self._conn = None
        err, fps, size, stepped = self._call("open", init)
        if err is ERROR_CODE.SUCCESS:
            self._opened, self._fps, self._size, self._stepped = True, fps, size, stepped
            self._next_frame = time.monotonic()
        return err

    def is_opened(self) -> bool:
        return self._opened

    def close(self) -> None:
        self._opened = False
        self._fps = 0
        self._call("close")
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def grab(self, py_runtime: RuntimeParameters | None = None) -> ERROR_CODE:
        if not self._opened or self._fps <= 0:
            return ERROR_CODE.CAMERA_NOT_INITIALIZED
        if not self._stepped:
            # Pace to the frame rate, as the SDK does (grab waits for the next frame): with the GIL held
            # before 5.0.2.
            period = 1.0 / self._fps
            _sdk_wait(self._next_frame - time.monotonic())
            self._next_frame = max(self._next_frame + period, time.monotonic())
        code, frame, compute_s, block_s = self._call("outcome", self._stepped)
        if frame is not None:
            _sdk_wait(block_s + compute_s)  # rectification and depth (and a reboot waited through)
            self._frame = frame
        return code

    def retrieve_image(
        self,
        py_mat: Mat,
        view: VIEW = VIEW.LEFT,
        type: MEM = MEM.CPU,  # noqa: A002
        resolution: Resolution | None = None,
    ) -> ERROR_CODE:
        if not self._opened:
            raise RuntimeError("camera not opened")
        if view is not VIEW.LEFT:
            return ERROR_CODE.INVALID_FUNCTION_PARAMETERS
        w, h = _out_size(self._size, resolution)
        bgra = self._frame.bgra if self._frame is not None else BGRA
        py_mat._data = self._copy_into(py_mat._data, ("image", w, h, bgra), (h, w, 4), np.uint8, bgra)
        return ERROR_CODE.SUCCESS

    def retrieve_measure(
        self,
        py_mat: Mat,
        measure: MEASURE = MEASURE.DEPTH,
        type: MEM = MEM.CPU,  # noqa: A002
        resolution: Resolution | None = None,
    ) -> ERROR_CODE:
        if not self._opened:
            raise RuntimeError("camera not opened")
        if measure is not MEASURE.DEPTH:
            return ERROR_CODE.INVALID_FUNCTION_PARAMETERS
        w, h = _out_size(self._size, resolution)
        value = self._frame.depth if self._frame is not None else 0.0
        py_mat._data = self._copy_into(py_mat._data, ("depth", w, h, value), (h, w), np.float32, value)
        return ERROR_CODE.SUCCESS

    def _copy_into(
        self, buffer: np.ndarray | None, key: tuple, shape: tuple[int, ...], dtype: Any, value: Any
    ) -> np.ndarray:
        """The retrieved data, copied into the Mat's buffer when it fits (the SDK copies each frame from the
        GPU into the Mat it was given, allocating only when the Mat does not match)."""
        template = self._templates.get(key)
        if template is None:
            template = np.empty(shape, dtype)
            template[...] = value
            if dtype == np.float32:
                # The SDK's invalid values: NaN (occlusion), +inf (too far), -inf (too close).
                template[0, 0], template[0, 1], template[0, 2] = np.nan, np.inf, -np.inf
            self._templates = {key: template, **{k: v for k, v in self._templates.items() if k[0] != key[0]}}
        if buffer is None or buffer.shape != template.shape or buffer.dtype != template.dtype:
            buffer = np.empty_like(template)
        np.copyto(buffer, template)
        return buffer

    def get_timestamp(self, time_reference: TIME_REFERENCE) -> Timestamp:
        if time_reference is TIME_REFERENCE.IMAGE:
            return Timestamp(self._frame.image_ns if self._frame is not None else 0)
        return Timestamp(self._call("now_ns"))

    def get_camera_information(self, resizer: Resolution | None = None) -> CameraInformation:
        return self._call("information", resizer)

    def get_init_parameters(self) -> InitParameters:
        return self._call("init_parameters")

    def enable_recording(self, record: RecordingParameters) -> ERROR_CODE:
        return self._call("enable_recording", record)

    def disable_recording(self) -> None:
        self._call("disable_recording")


# The hub: this process's devices for cameras made in its child processes ----------------------------

_HUB_ENV = "FAKE_PYZED_HUB"
_hub_listener: Listener | None = None


def _remote_hub() -> tuple[str, bytes] | None:
    """(address, key) of the parent's hub when this is a child process of a process with fake devices."""
    spec = os.environ.get(_HUB_ENV)
    if not spec:
        return None
    pid, address, key = spec.split("|")
    if int(pid) == os.getpid():
        return None
    return address, bytes.fromhex(key)


def _start_hub() -> None:
    global _hub_listener
    if _hub_listener is not None:
        return
    folder = tempfile.mkdtemp(prefix="fake-pyzed-")
    key = os.urandom(16)
    address = os.path.join(folder, "hub")
    _hub_listener = Listener(address, family="AF_UNIX", authkey=key)
    atexit.register(_stop_hub, _hub_listener, folder)
    threading.Thread(
        target=_hub_accept, args=(_hub_listener, folder), name="fake-pyzed-hub", daemon=True
    ).start()
    os.environ[_HUB_ENV] = f"{os.getpid()}|{address}|{key.hex()}"


def _stop_hub(listener: Listener, folder: str) -> None:
    """At this process's end: close the hub (which removes its socket), then its folder."""
    try:
        listener.close()
    except OSError:
        pass
    shutil.rmtree(folder, ignore_errors=True)


def _hub_accept(listener: Listener, folder: str) -> None:
    try:
        while True:
            try:
                conn = listener.accept()
            except OSError:
                return
            except Exception:  # noqa: BLE001 - a client that failed the handshake
                continue
            threading.Thread(
                target=_hub_serve, args=(conn,), name="fake-pyzed-hub-client", daemon=True
            ).start()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _hub_serve(conn: Connection) -> None:
    side = _DeviceSide()
    try:
        while True:
            try:
                method, args = conn.recv()
            except (EOFError, OSError):
                return
            try:
                if method == "version":
                    result: Any = SDK_VERSION
                elif method == "devices":
                    result = _device_list()
                else:
                    result = getattr(side, method)(*args)
                reply: tuple[str, Any] = ("ok", result)
            except Exception as exc:  # noqa: BLE001 - raised again in the child
                reply = ("raise", f"{type(exc).__name__}: {exc}")
            try:
                conn.send(reply)
            except (EOFError, OSError):
                return
    finally:
        side.close()  # the child is gone: its camera is closed, as the SDK's process exit closes it
        conn.close()


def _hub_connect() -> Connection:
    hub = _remote_hub()
    assert hub is not None
    return Client(hub[0], family="AF_UNIX", authkey=hub[1])


def _hub_call(conn: Connection | None, method: str, *args: Any) -> Any:
    own = conn is None
    if conn is None:
        conn = _hub_connect()
    try:
        conn.send((method, args))
        status, result = conn.recv()
    finally:
        if own:
            conn.close()
    if status == "raise":
        raise RuntimeError(result)
    return result
