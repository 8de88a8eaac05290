"""Reads a ZED ``.svo`` recording (DROID's raw episodes) through pyzed: left image, depth and intrinsics.

pyzed (the ZED SDK's Python API) is imported only here and only when an SVO is read; without it a clear error
says how to install it. Settings follow the released converter (``svo_reader.py``): playback not in real time,
``DEPTH_MODE.ULTRA``, metres, images and depth retrieved at a resize resolution (320 x 180 there). Each frame's
image timestamp (ms) is returned so the caller can match it with a step's ``frame_received``, as DROID's
``SVOReader.read_camera`` (droid/camera_utils/recording_readers/svo_reader.py) does
(:class:`fp3.data.frames.SvoSource` finds each step's frame by it).
"""

from __future__ import annotations

import os

import numpy as np

from fp3.data.errors import EpisodeFormatError


def _import_pyzed():
    try:
        from pyzed import sl
    except ImportError as e:
        from robot.errors import MissingDependencyError

        raise MissingDependencyError(
            "reading DROID's .svo recordings needs the ZED SDK's Python API (pyzed): install the ZED SDK from "
            "https://www.stereolabs.com/developers/release and run its get_python_api.py in this environment"
        ) from e
    return sl


class SvoReader:
    """Random access to one SVO file's frames.

    Args:
        path: the ``<serial>.svo`` file.
        resolution: (width, height) of the returned image and depth; K is scaled to match.
        depth_mode: name of a ``pyzed.sl.DEPTH_MODE`` member (the released converter used ULTRA).
    """

    def __init__(
        self, path: str | os.PathLike, *, resolution: tuple[int, int] = (320, 180), depth_mode: str = "ULTRA"
    ) -> None:
        sl = _import_pyzed()
        self.sl = sl
        self.path = str(path)
        init = sl.InitParameters()
        init.set_from_svo_file(self.path)
        init.svo_real_time_mode = False
        init.camera_image_flip = sl.FLIP_MODE.OFF
        init.depth_mode = getattr(sl.DEPTH_MODE, depth_mode)
        init.coordinate_units = sl.UNIT.METER
        self.cam = sl.Camera()
        err = self.cam.open(init)
        if err != sl.ERROR_CODE.SUCCESS:
            raise EpisodeFormatError(f"{self.path}: the ZED SDK cannot open this SVO ({err})")
        self.width, self.height = int(resolution[0]), int(resolution[1])
        info = self.cam.get_camera_information()
        conf = info.camera_configuration
        left = conf.calibration_parameters.left_cam
        native_w, native_h = int(conf.resolution.width), int(conf.resolution.height)
        sx, sy = self.width / native_w, self.height / native_h
        self.K = np.array(
            [[left.fx * sx, 0.0, left.cx * sx], [0.0, left.fy * sy, left.cy * sy], [0.0, 0.0, 1.0]]
        )
        self.n_frames = int(self.cam.get_svo_number_of_frames())
        self._image = sl.Mat()
        self._depth = sl.Mat()
        self._runtime = sl.RuntimeParameters()
        self._next = 0  # the frame the next grab returns (an opened SVO starts at frame 0)

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 m with NaN invalid, K (3, 3)) of frame ``index``."""
        return self.read_with_timestamp(index)[:3]

    def read_with_timestamp(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int | None]:
        """:meth:`read` plus the frame's image timestamp in ms (``get_timestamp(TIME_REFERENCE.IMAGE)``), or
        None when the SDK build has no timestamps."""
        sl = self.sl
        if not 0 <= index < self.n_frames:
            raise EpisodeFormatError(f"{self.path}: frame {index} not in the SVO ({self.n_frames} frames)")
        # our own count of the frame the next grab returns, not get_svo_position(): StereoLabs' export samples
        # (and DROID's svo2depth.py) read it after a grab as that frame's index, its API text as the number of
        # frames read; either way reading frames in order must not seek (an H.265 seek decodes from a keyframe)
        if self._next != index:
            self.cam.set_svo_position(index)
        self._next = -1
        err = self.cam.grab(self._runtime)
        if err != sl.ERROR_CODE.SUCCESS:
            raise EpisodeFormatError(f"{self.path}: grab failed at frame {index} ({err})")
        self._next = index + 1
        res = sl.Resolution(self.width, self.height)
        self.cam.retrieve_image(self._image, sl.VIEW.LEFT, sl.MEM.CPU, res)
        self.cam.retrieve_measure(self._depth, sl.MEASURE.DEPTH, sl.MEM.CPU, res)
        bgra = np.asarray(self._image.get_data())
        rgb = np.ascontiguousarray(bgra[..., 2::-1][..., :3]).astype(np.uint8)
        depth = np.array(self._depth.get_data(), dtype=np.float32)
        depth[~np.isfinite(depth)] = np.nan
        stamp = None
        if hasattr(sl, "TIME_REFERENCE") and hasattr(self.cam, "get_timestamp"):
            stamp = int(self.cam.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_milliseconds())
        return rgb, depth, self.K.copy(), stamp

    def close(self) -> None:
        self.cam.close()
