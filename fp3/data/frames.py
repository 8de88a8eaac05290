"""Camera frames of a raw episode, from whichever recording a DROID user holds, with the geometry checked.

Frame sources (``recordings/`` of an episode folder; DROID's names, reference/droid-stack.md 5.1):

- ``rgbd``: ``RGBD/<serial>.h5``, ours: rgb (T, H, W, 3) uint8, depth (T, H, W) with a ``units`` attribute
  (``"m"`` or ``"mm"``; files of our writer before that attribute are float32 metres), ``timestamp_ns`` (T,).
- ``svo``: ``SVO/<serial>.svo`` or ``.svo2`` through pyzed (the ZED SDK; :mod:`fp3.data.svo`).
- ``mp4-depth``: ``MP4/<serial>.mp4`` (left eye) + ``Depth/<serial>/<i>.png`` (uint16 millimetres, frame ``i``
  of the recording, as DROID's ``svo2depth.py`` names them; 0 is invalid). That script as committed writes
  micrometres wrapped modulo 2**16 (it asks the SDK for millimetres, then multiplies by 1000): such PNGs, values
  beyond a ZED's range, are refused (:data:`ZED_MAX_DEPTH_MM`), and so are PNGs of metres, nearly all nearer
  than any ZED measures (:data:`ZED_MIN_DEPTH_MM`).
- ``stereo-mp4``: ``MP4/<serial>-stereo.mp4``, the left and right rectified images side by side; depth comes
  from OpenCV's semi-global matching (:func:`stereo_depth`) with the baseline between the ``_left`` and
  ``_right`` extrinsics of ``trajectory.h5``. No ZED SDK, no GPU.

Geometry is checked, never guessed:

- **Intrinsics.** ``trajectory.h5`` holds K for the resolution the camera recorded at (DROID: 1280 x 720, the
  ``HD720`` of ``zed_camera.py``; ours: the stored frames' size, written as the ``intrinsics_resolution``
  attribute; ``intrinsics_resolution`` / ``fp3 convert --intrinsics-resolution W H`` says otherwise). A frame of
  another size gets K scaled to it (:func:`scale_intrinsics`, pixel-centre convention); a different aspect
  ratio, a principal point outside the frame, or a K that cannot be for the size it is taken to be for
  (:func:`implausible_intrinsics`: a K already for the stored frames, read as DROID's 1280 x 720) is refused.
- **Depth units** come from the source (the ``units`` attribute, the PNG format), never from the values.
- **Time.** A step's frame is the one whose timestamp equals the step's ``observation/timestamp/cameras/
  <serial>_frame_received`` (DROID's ``MP4Reader``/``SVOReader`` compare the same numbers); without frame
  timestamps (an MP4 without ``<serial>_timestamps.json``, depth PNGs) frame ``i`` is step ``i``, as DROID's
  ``RecordedMultiCameraWrapper`` reads them. Steps without a frame are dropped and counted by the converter.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from fp3.data.errors import EpisodeFormatError

RECORDINGS = Path("recordings")
RGBD_DIR = RECORDINGS / "RGBD"
SVO_DIR = RECORDINGS / "SVO"
MP4_DIR = RECORDINGS / "MP4"
DEPTH_DIR = RECORDINGS / "Depth"
#: the frame sources, best first (the order ``auto`` tries them in)
FRAME_SOURCES: tuple[str, ...] = ("rgbd", "svo", "mp4-depth", "stereo-mp4")
FRAME_CHOICES: tuple[str, ...] = ("auto", *FRAME_SOURCES)
#: the resolution DROID's cameras record at (``sl.RESOLUTION.HD720`` in droid/camera_utils/camera_readers/
#: zed_camera.py): the size its trajectory.h5 intrinsics are for
DROID_INTRINSICS_RESOLUTION: tuple[int, int] = (1280, 720)
DEPTH_UNITS = {"m": 1.0, "mm": 1e-3}
#: beyond any ZED's depth range (ZED 2: 20 m, 35-40 m with the NEURAL mode): a millimetre depth PNG with more than
#: :data:`PNG_BEYOND_RANGE_FRACTION` of its valid pixels past this is not millimetres (DROID's svo2depth.py as
#: committed writes micrometres wrapped modulo 2**16: it sets coordinate_units = MILLIMETER, then multiplies by 1000)
ZED_MAX_DEPTH_MM = 40_000
PNG_BEYOND_RANGE_FRACTION = 0.01
#: nearer than any ZED measures (ZED mini: 0.1 m, ZED 2: 0.3 m): a "millimetre" PNG whose valid pixels lie
#: within this nearly all (99th percentile) holds metres (a uint16 PNG of metres: 0, 1, 2 ... "mm")
ZED_MIN_DEPTH_MM = 100


class FrameMismatchError(EpisodeFormatError):
    """A step has no frame in the recording (its timestamp matches none, or the recording is shorter)."""


# ---------------------------------------------------------------------------------------------------- geometry


def scale_intrinsics(
    K: npt.ArrayLike, *, from_size: tuple[int, int], to_size: tuple[int, int], what: str = "frame"
) -> np.ndarray:
    """K for an image resized from ``from_size`` to ``to_size`` (both (width, height)).

    Pixel centres map as ``u' + 0.5 = (u + 0.5) * s`` (what ``cv2.resize`` does), so ``f' = f s`` and
    ``c' = (c + 0.5) s - 0.5``. Raises :class:`EpisodeFormatError` when the aspect ratios differ by more than
    one pixel (a crop, not a resize: no scale is right) or when K's principal point is not inside
    ``from_size`` (K belongs to another resolution).
    """
    K = np.asarray(K, dtype=np.float64)
    (w0, h0), (w1, h1) = (int(from_size[0]), int(from_size[1])), (int(to_size[0]), int(to_size[1]))
    cx, cy = K[0, 2], K[1, 2]
    if not (0 < cx < w0 and 0 < cy < h0):
        raise EpisodeFormatError(
            f"{what}: K's principal point ({cx:.1f}, {cy:.1f}) is outside the {w0}x{h0} image it is said to be "
            "for: the intrinsics belong to another resolution"
        )
    if why := implausible_intrinsics(K, (w0, h0)):
        raise EpisodeFormatError(f"{what}: {why}{_resolution_hint(K, (w0, h0), (w1, h1))}")
    if (w0, h0) == (w1, h1):
        return K.copy()
    sx, sy = w1 / w0, h1 / h0
    if abs(sx * h0 - h1) > 1.0:
        raise EpisodeFormatError(
            f"{what}: a {w1}x{h1} image cannot be a resize of the {w0}x{h0} image its K is for (aspect "
            f"{w1 / h1:.4f} vs {w0 / h0:.4f}); refusing to guess the intrinsics"
        )
    out = K.copy()
    out[0, 0], out[0, 1], out[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (cx + 0.5) * sx - 0.5
    out[1, 1], out[1, 2] = K[1, 1] * sy, (cy + 0.5) * sy - 0.5
    return out


#: a camera's principal point lies within this fraction of the image size of its centre (a ZED's rectified
#: images: within 2 %; a K for a quarter-size image read as DROID's 1280x720: 37 %)
MAX_PRINCIPAL_POINT_OFFSET = 0.15
#: the horizontal field of view (deg) a pinhole K may imply (ZED 2: 102 at HD720, ZED mini: 87; a K for
#: 320x180 read as 1280x720: 150)
FIELD_OF_VIEW_DEG = (20.0, 130.0)


def implausible_intrinsics(K: npt.ArrayLike, size: tuple[int, int]) -> str:
    """Why ``K`` cannot be the intrinsics of a ``size`` = (width, height) image ("" when it can be): a
    principal point far from the image's centre, or a field of view no camera of this kind has. What a K for
    another resolution looks like (DROID's files hold K for 1280x720: a K already for the stored 320x180
    frames, read as DROID's, was scaled again, fx 174 -> 43.6, and put the wrist cloud 111-240 mm off)."""
    K = np.asarray(K, dtype=np.float64)
    w, h = int(size[0]), int(size[1])
    fx, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    off = max(abs(cx - (w - 1) / 2) / w, abs(cy - (h - 1) / 2) / h)
    if off > MAX_PRINCIPAL_POINT_OFFSET:
        return (
            f"K's principal point ({cx:.1f}, {cy:.1f}) is {off:.0%} of the image off the centre of the {w}x{h} "
            f"image it is taken to be for (a camera's is within {MAX_PRINCIPAL_POINT_OFFSET:.0%})"
        )
    lo, hi = FIELD_OF_VIEW_DEG
    fov = math.degrees(2 * math.atan2(w / 2, fx)) if fx > 0 else float("nan")
    if not lo <= fov <= hi:
        return (
            f"K's fx {fx:.1f} gives the {w}x{h} image it is taken to be for a {fov:.0f} deg horizontal field of "
            f"view (a camera's: {lo:.0f}-{hi:.0f}; a ZED 2 at HD720: 102)"
        )
    return ""


def _resolution_hint(K: np.ndarray, assumed: tuple[int, int], frames: tuple[int, int]) -> str:
    """What to do about a K that is not for ``assumed``: name the resolution it looks like it is for."""
    guess = (round(2 * K[0, 2] + 1), round(2 * K[1, 2] + 1))
    out = ". The intrinsics belong to another resolution"
    if abs(guess[0] - frames[0]) <= 2 and abs(guess[1] - frames[1]) <= 2:
        out += (
            f": its principal point is the centre of the stored {frames[0]}x{frames[1]} frames, so K is for "
            f"them already; convert with --intrinsics-resolution {frames[0]} {frames[1]}"
        )
    else:
        out += f" (its principal point is the centre of a {guess[0]}x{guess[1]} image): give it with "
        out += "--intrinsics-resolution W H"
    return out + (
        f" (a file without an fp3_intrinsics_resolution attribute is read as DROID's, K for "
        f"{DROID_INTRINSICS_RESOLUTION[0]}x{DROID_INTRINSICS_RESOLUTION[1]})"
    )


def depth_to_metres(depth: np.ndarray, units: str, *, what: str) -> np.ndarray:
    """``depth`` in ``units`` ("m" or "mm") as float32 metres, NaN where invalid (non-finite, <= 0, and the
    integer maximum of integer depth, the sensor's "no reading")."""
    if units not in DEPTH_UNITS:
        raise EpisodeFormatError(
            f"{what}: unknown depth units {units!r} (expected one of {sorted(DEPTH_UNITS)})"
        )
    d = np.asarray(depth)
    invalid = None
    if np.issubdtype(d.dtype, np.integer):
        invalid = d == np.iinfo(d.dtype).max
    out = d.astype(np.float32) * np.float32(DEPTH_UNITS[units])
    bad = ~np.isfinite(out) | (out <= 0)
    if invalid is not None:
        bad |= invalid
    out[bad] = np.nan
    return out


def align_to_steps(
    step_stamps: npt.ArrayLike | None,
    frame_stamps: npt.ArrayLike | None,
    *,
    n_steps: int,
    n_frames: int,
    tolerance: float = 0.0,
) -> tuple[np.ndarray, str]:
    """For each step, the index of its frame in the recording, or -1; and how they were matched.

    With both timestamp lists (same units), step ``t`` takes the frame whose stamp is within ``tolerance`` of
    its own (DROID's readers demand equality: the stamps are the same SDK number); a step matching none, or
    matching a frame already taken, gets -1. Without frame stamps, frame ``t`` is step ``t`` (DROID's
    ``set_frame_index(i)``) and the steps past the recording's end get -1.
    """
    if frame_stamps is None or step_stamps is None:
        idx = np.arange(n_steps)
        idx[idx >= n_frames] = -1
        return idx, "index"
    fs, ss = np.asarray(frame_stamps).reshape(-1)[:n_frames], np.asarray(step_stamps).reshape(-1)[:n_steps]
    if not (np.issubdtype(fs.dtype, np.integer) and np.issubdtype(ss.dtype, np.integer)):
        fs, ss = fs.astype(np.float64), ss.astype(np.float64)  # nanosecond stamps stay exact as integers
    out = np.full(n_steps, -1, dtype=np.int64)
    # frames by stamp, in recording order: a repeated stamp (a camera that delivered the same image twice)
    # serves its steps in turn
    by_stamp: dict = {}
    for j, v in enumerate(fs.tolist()):
        by_stamp.setdefault(v, []).append(j)
    keys = np.array(sorted(by_stamp))
    for t, v in enumerate(ss.tolist()):
        if not keys.size:
            break
        p = int(np.searchsorted(keys, v))
        cands = [
            q
            for q in (p - 1, p)
            if 0 <= q < keys.size and abs(keys[q] - v) <= tolerance and by_stamp[keys[q]]
        ]
        if cands:
            q = min(cands, key=lambda q: abs(keys[q] - v))
            out[t] = by_stamp[keys[q]].pop(0)
    return out, "timestamps"


# ---------------------------------------------------------------------------------------------------- stereo


@dataclasses.dataclass(frozen=True)
class StereoConfig:
    """OpenCV semi-global matching (``cv2.StereoSGBM``) settings; the defaults are the ones ``bench/stereo.py``
    measured (docs/data.md, section 2).

    Attributes:
        min_depth: nearest depth (m) to resolve; sets the disparity search range ``f B / min_depth`` (rounded up
            to a multiple of 16, capped at ``max_disparities``).
        max_disparities: cap of the search range (cost grows linearly with it).
        block_size: matching window (odd); 5 keeps edges sharp at 720p, larger smooths weak texture.
        uniqueness: ``uniquenessRatio`` (percent): the best cost must beat the second best by this much.
        speckle_window, speckle_range: remove disparity blobs under this many pixels varying by more than
            ``speckle_range`` (in 1/16 px units times 16, as OpenCV takes it).
        lr_check: ``disp12MaxDiff`` (px): the left-right consistency check; -1 turns it off.
        mode: ``"sgbm"`` (5 directions), ``"3way"`` (faster) or ``"hh"`` (8 directions, slowest).
        min_texture: pixels whose 7 x 7 neighbourhood varies by less than this (standard deviation, grey
            levels) get no depth: semi-global matching invents disparities on blank surfaces and in empty sky.
        scale: match on images resized by this factor (1 = full size); depth is returned at full size.
    """

    min_depth: float = 0.2
    max_disparities: int = 512
    block_size: int = 5
    uniqueness: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    lr_check: int = 1
    mode: str = "sgbm"
    min_texture: float = 2.0
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"stereo block_size must be odd and positive, got {self.block_size}")
        if self.mode not in ("sgbm", "3way", "hh"):
            raise ValueError(f"stereo mode must be sgbm, 3way or hh, got {self.mode!r}")
        if not (self.min_depth > 0 and 0 < self.scale <= 1 and self.max_disparities >= 16):
            raise ValueError("stereo needs min_depth > 0, 0 < scale <= 1 and max_disparities >= 16")


def stereo_depth(
    left: np.ndarray,
    right: np.ndarray,
    *,
    K: npt.ArrayLike,
    baseline: float,
    config: StereoConfig = StereoConfig(),
) -> np.ndarray:
    """Depth (H, W) float32 metres of the left image (NaN invalid) from a rectified pair and the left K.

    ``Z = f B / d`` with ``d`` the sub-pixel disparity (OpenCV's 1/16 px). The pair must be rectified (rows
    aligned, same K), as the ZED SDK exports them.
    """
    import cv2

    if left.shape != right.shape:
        raise EpisodeFormatError(f"stereo pair of different sizes: {left.shape} and {right.shape}")
    if not baseline > 0:
        raise EpisodeFormatError(f"stereo baseline must be positive, got {baseline} m")
    K = np.asarray(K, dtype=np.float64)
    h, w = left.shape[:2]
    s = config.scale
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY) if left.ndim == 3 else left
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY) if right.ndim == 3 else right
    if s != 1.0:
        size = (max(16, round(w * s)), max(16, round(h * s)))
        gl = cv2.resize(gl, size, interpolation=cv2.INTER_AREA)
        gr = cv2.resize(gr, size, interpolation=cv2.INTER_AREA)
    f = K[0, 0] * s
    n_disp = int(min(config.max_disparities, 16 * math.ceil(f * baseline / config.min_depth / 16)))
    n_disp = max(16, min(n_disp, 16 * ((gl.shape[1] - 1) // 16)))
    bs = config.block_size
    mode = {
        "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
        "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        "hh": cv2.STEREO_SGBM_MODE_HH,
    }
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=n_disp,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=config.lr_check,
        uniquenessRatio=config.uniqueness,
        speckleWindowSize=config.speckle_window,
        speckleRange=config.speckle_range,
        preFilterCap=63,
        mode=mode[config.mode],
    )
    disp = sgbm.compute(gl, gr).astype(np.float32) / 16.0
    valid = disp > 0.5
    if config.min_texture > 0:
        g = gl.astype(np.float32)
        mean = cv2.blur(g, (7, 7))
        var = cv2.blur(g * g, (7, 7)) - mean * mean
        valid &= var > config.min_texture**2
    depth = np.full(disp.shape, np.nan, dtype=np.float32)
    depth[valid] = (f * baseline / disp[valid]).astype(np.float32)
    if s != 1.0:
        # nearest keeps holes as holes; a smoothing resize would blend depth across object edges
        depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
    return depth


def stereo_baseline(T_base_left: np.ndarray, T_base_right: np.ndarray, *, what: str) -> float:
    """The baseline (m) of a rectified pair from the two eyes' poses; refuses poses that are not a rectified
    pair (the right eye must sit on the left eye's +x axis, as OpenCV's and the ZED's rectification put it)."""
    T_left_right = np.linalg.inv(T_base_left) @ T_base_right
    t = T_left_right[:3, 3]
    b = float(t[0])
    if not b > 0 or np.hypot(t[1], t[2]) > 0.1 * b:
        raise EpisodeFormatError(
            f"{what}: the right eye is at {np.round(t * 1000, 1).tolist()} mm in the left eye's frame; a rectified "
            "pair has it on +x (swapped or wrong _left/_right extrinsics?)"
        )
    return b


# ---------------------------------------------------------------------------------------------------- sources


def _read_json_list(path: Path) -> list | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise EpisodeFormatError(f"{path}: unreadable timestamps ({e})") from e
    if isinstance(data, dict):  # {"<index>": stamp}
        data = [data[k] for k in sorted(data, key=int)]
    return list(data)


class VideoReader:
    """Frames of an MP4 in order, through OpenCV; seeks only when asked to go back (forward steps decode)."""

    def __init__(self, path: Path) -> None:
        import cv2

        self.path = path
        self._cv2 = cv2
        self._cap = cv2.VideoCapture(str(path))
        if not self._cap.isOpened():
            raise EpisodeFormatError(f"{path}: OpenCV cannot open this video")
        self.n_frames = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._next = 0

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` as RGB (H, W, 3) uint8."""
        cv2 = self._cv2
        if index < self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            self._next = index
        while self._next < index:
            if not self._cap.grab():
                raise FrameMismatchError(f"{self.path}: the video ends at frame {self._next}")
            self._next += 1
        ok, bgr = self._cap.read()
        if not ok:
            raise FrameMismatchError(f"{self.path}: no frame {index} (the video ends at frame {self._next})")
        self._next += 1
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self._cap.release()


@dataclasses.dataclass(frozen=True)
class FrameData:
    """One frame as a source gives it: rgb, depth (float32 m, NaN invalid) and K, all at the same size."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray


class FrameSource:
    """One camera's recording. Subclasses set ``name``, ``n_frames``, ``frame_stamps`` (or None) and
    ``stamp_key`` (the trajectory.h5 timestamp key the stamps compare with), and implement ``read``."""

    name = ""
    stamp_key = "frame_received"
    stamp_tolerance = 0.0

    def __init__(self, episode: Path, serial: str) -> None:
        self.episode = episode
        self.serial = serial
        self.n_frames = 0
        self.frame_stamps: np.ndarray | None = None

    def read(
        self, index: int, *, K: np.ndarray, K_size: tuple[int, int] | None, step_stamp: float | None
    ) -> FrameData:
        """Frame ``index``; ``K`` is for ``K_size`` (None: for the recording's own frame size)."""
        raise NotImplementedError

    def close(self) -> None:
        pass


class RgbdSource(FrameSource):
    name = "rgbd"
    stamp_key = "timestamp_ns"

    def __init__(self, episode: Path, serial: str, *, ours: bool) -> None:
        import h5py

        super().__init__(episode, serial)
        self.path = episode / RGBD_DIR / f"{serial}.h5"
        try:
            self.f = h5py.File(self.path, "r")
        except OSError as e:
            raise EpisodeFormatError(f"{self.path}: cannot open as HDF5 ({e})") from e
        for key in ("rgb", "depth"):
            if key not in self.f:
                self.f.close()
                raise EpisodeFormatError(f"{self.path}: missing dataset {key!r}")
        self.n_frames = int(min(self.f["rgb"].shape[0], self.f["depth"].shape[0]))
        d = self.f["depth"]
        units = d.attrs.get("units")
        if isinstance(units, bytes):
            units = units.decode()
        if units is None:
            if np.issubdtype(d.dtype, np.floating) and ours:
                units = "m"  # our writer stored float32 metres before it wrote the attribute
            else:
                self.f.close()
                raise EpisodeFormatError(
                    f"{self.path}: depth ({d.dtype}) has no 'units' attribute ('m' or 'mm'); refusing to guess "
                    "them from the values"
                )
        self.units = str(units)
        if self.units not in DEPTH_UNITS:
            self.f.close()
            raise EpisodeFormatError(f"{self.path}: depth units {self.units!r} (expected 'm' or 'mm')")
        self.frame_stamps = np.asarray(self.f["timestamp_ns"][()]) if "timestamp_ns" in self.f else None

    def read(self, index, *, K, K_size, step_stamp) -> FrameData:
        if not 0 <= index < self.n_frames:
            raise FrameMismatchError(f"{self.path}: no frame {index} ({self.n_frames} frames)")
        rgb = np.asarray(self.f["rgb"][index])
        depth = depth_to_metres(np.asarray(self.f["depth"][index]), self.units, what=str(self.path))
        if depth.shape != rgb.shape[:2]:
            raise EpisodeFormatError(
                f"{self.path}: depth {depth.shape} and rgb {rgb.shape[:2]} differ in size"
            )
        size = (rgb.shape[1], rgb.shape[0])
        return FrameData(
            rgb, depth, scale_intrinsics(K, from_size=K_size or size, to_size=size, what=str(self.path))
        )

    def close(self) -> None:
        if self.f.id.valid:
            self.f.close()


class Mp4DepthSource(FrameSource):
    """``MP4/<serial>.mp4`` + ``Depth/<serial>/<i>.png``; the colour frame is resized to the depth's size."""

    name = "mp4-depth"

    def __init__(self, episode: Path, serial: str, *, depth_units: str = "mm") -> None:
        super().__init__(episode, serial)
        self.video_path = episode / MP4_DIR / f"{serial}.mp4"
        self.depth_dir = episode / DEPTH_DIR / serial
        self.video = VideoReader(self.video_path)
        pngs = {int(p.stem) for p in self.depth_dir.glob("*.png") if p.stem.isdigit()}
        self._pngs = pngs
        self.n_frames = self.video.n_frames
        self.depth_units = depth_units
        stamps = _read_json_list(episode / MP4_DIR / f"{serial}_timestamps.json")
        self.frame_stamps = None if stamps is None else np.asarray(stamps, dtype=np.float64)

    def read(self, index, *, K, K_size, step_stamp) -> FrameData:
        import cv2

        if index not in self._pngs:
            raise FrameMismatchError(f"{self.depth_dir}: no depth image {index}.png")
        p = self.depth_dir / f"{index}.png"
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise EpisodeFormatError(f"{p}: unreadable PNG")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise EpisodeFormatError(
                f"{p}: depth PNGs must be single-channel 16-bit (DROID's uint16 millimetres), got {raw.dtype} "
                f"with shape {raw.shape}"
            )
        if self.depth_units == "mm":
            valid = (raw > 0) & (raw < np.iinfo(np.uint16).max)
            beyond = float((raw[valid] > ZED_MAX_DEPTH_MM).mean()) if valid.any() else 0.0
            if beyond > PNG_BEYOND_RANGE_FRACTION:
                raise EpisodeFormatError(
                    f"{p}: {beyond:.0%} of its depths are beyond {ZED_MAX_DEPTH_MM // 1000} m, a ZED's range: not "
                    "millimetres. DROID's svo2depth.py as committed writes (millimetres x 1000) mod 65536 "
                    "(coordinate_units = MILLIMETER, then * 1000), which cannot be undone: export the depth again "
                    "with one of the two removed, or use the stereo MP4 (--frames stereo-mp4)"
                )
            near = float(np.percentile(raw[valid], 99)) if valid.any() else float("inf")
            if near < ZED_MIN_DEPTH_MM:
                raise EpisodeFormatError(
                    f"{p}: 99 % of its depths are under {ZED_MIN_DEPTH_MM} (its largest: {int(raw[valid].max())}); "
                    f"read as millimetres the whole frame would lie within {ZED_MIN_DEPTH_MM / 10:g} cm of the "
                    "camera, nearer than any ZED measures (ZED mini: 10 cm, ZED 2: 30 cm): the PNG holds metres "
                    "(whole metres in a uint16 cannot be used). Export the depth again in millimetres (DROID's "
                    "svo2depth.py with coordinate_units = MILLIMETER and no * 1000), or use the stereo MP4 "
                    "(--frames stereo-mp4)"
                )
        depth = depth_to_metres(raw, self.depth_units, what=str(p))
        rgb = self.video.read(index)
        dsize = (depth.shape[1], depth.shape[0])
        rgb_size = (rgb.shape[1], rgb.shape[0])
        K_rgb = scale_intrinsics(K, from_size=K_size or rgb_size, to_size=rgb_size, what=str(self.video_path))
        if (rgb.shape[1], rgb.shape[0]) != dsize:
            K_rgb = scale_intrinsics(
                K_rgb,
                from_size=(rgb.shape[1], rgb.shape[0]),
                to_size=dsize,
                what=f"{p} against {self.video_path}",
            )
            rgb = cv2.resize(rgb, dsize, interpolation=cv2.INTER_AREA)
        return FrameData(rgb, depth, K_rgb)

    def close(self) -> None:
        self.video.close()


class StereoMp4Source(FrameSource):
    """``MP4/<serial>-stereo.mp4``: left | right side by side, rectified; depth by :func:`stereo_depth`."""

    name = "stereo-mp4"

    def __init__(self, episode: Path, serial: str, *, baseline: float, config: StereoConfig) -> None:
        super().__init__(episode, serial)
        self.video_path = episode / MP4_DIR / f"{serial}-stereo.mp4"
        self.video = VideoReader(self.video_path)
        if self.video.width % 2:
            raise EpisodeFormatError(
                f"{self.video_path}: odd width {self.video.width} for a side-by-side pair"
            )
        self.n_frames = self.video.n_frames
        self.baseline = baseline
        self.config = config
        stamps = _read_json_list(episode / MP4_DIR / f"{serial}-stereo_timestamps.json")
        if stamps is None:
            stamps = _read_json_list(episode / MP4_DIR / f"{serial}_timestamps.json")
        self.frame_stamps = None if stamps is None else np.asarray(stamps, dtype=np.float64)

    def read(self, index, *, K, K_size, step_stamp) -> FrameData:
        sbs = self.video.read(index)
        w = sbs.shape[1] // 2
        left, right = sbs[:, :w], sbs[:, w:]
        K_img = scale_intrinsics(
            K, from_size=K_size or (w, sbs.shape[0]), to_size=(w, sbs.shape[0]), what=str(self.video_path)
        )
        depth = stereo_depth(left, right, K=K_img, baseline=self.baseline, config=self.config)
        return FrameData(np.ascontiguousarray(left), depth, K_img)

    def close(self) -> None:
        self.video.close()


class SvoSource(FrameSource):
    """A ZED recording through pyzed; a step's frame is the one whose SDK timestamp (ms) is the step's
    ``frame_received``, as DROID's ``SVOReader.read_camera`` checks.

    DROID grabs once per control step, so its SVO frame ``t`` is step ``t``'s (or a mismatch, dropped). A camera
    grabbed by its own thread at the camera's rate (our ZED driver, :mod:`robot.zed`) records frames between
    the steps too: reading in step order, frames older than the step's stamp are skipped, and a frame newer
    than it (the step's own was lost) is a mismatch kept for the next step. Without stamps (an SDK build that
    has none, or no ``frame_received``) frame ``t`` is step ``t``."""

    name = "svo"

    def __init__(self, episode: Path, serial: str, *, resolution: tuple[int, int]) -> None:
        from fp3.data.svo import SvoReader

        super().__init__(episode, serial)
        path = episode / SVO_DIR / f"{serial}.svo"
        if not path.is_file():
            path = path.with_suffix(".svo2")
        self.reader = SvoReader(path, resolution=resolution)
        self.n_frames = self.reader.n_frames
        self._index_of_stamp: dict[int, int] = {}  # the stamps seen so far -> their frame index
        self._next = 0  # the first frame no step has been matched to or passed over
        self._held: tuple[int, tuple] | None = None  # (index, frame) read, newer than its step: the next's?

    def read(self, index, *, K, K_size, step_stamp) -> FrameData:
        if step_stamp is None:
            return FrameData(*self.reader.read_with_timestamp(index)[:3])
        target = int(round(float(step_stamp)))
        if target in self._index_of_stamp:  # read before (random access, as fp3 view's slider does)
            rgb, depth, K_svo, _ = self._frame(self._index_of_stamp[target])
            return FrameData(rgb, depth, K_svo)
        j = self._next
        while j < self.n_frames:
            rgb, depth, K_svo, stamp = self._frame(j)
            if stamp is None:  # no stamps in this SDK build: frame t is step t
                return FrameData(*self.reader.read_with_timestamp(index)[:3])
            if stamp == target:
                self._next, self._held = j + 1, None
                return FrameData(rgb, depth, K_svo)
            if stamp > target:
                self._next, self._held = j, (j, (rgb, depth, K_svo, stamp))
                raise FrameMismatchError(
                    f"{self.reader.path}: no frame has the step's timestamp {target} ms (frame {j} has {stamp} ms)"
                )
            j += 1  # recorded between two steps
        self._next = j
        raise FrameMismatchError(
            f"{self.reader.path}: no frame has the step's timestamp {target} ms (the recording ends before it)"
        )

    def _frame(self, j: int) -> tuple:
        if self._held is not None and self._held[0] == j:
            return self._held[1]
        out = self.reader.read_with_timestamp(j)
        if out[3] is not None:
            self._index_of_stamp[int(out[3])] = j
        return out

    def close(self) -> None:
        self.reader.close()


def available_sources(episode: Path, serial: str) -> list[str]:
    """The frame sources whose files exist for ``serial`` (best first); ``svo`` only when pyzed imports."""
    out = []
    if (episode / RGBD_DIR / f"{serial}.h5").is_file():
        out.append("rgbd")
    if (episode / SVO_DIR / f"{serial}.svo").is_file() or (episode / SVO_DIR / f"{serial}.svo2").is_file():
        out.append("svo")
    if (episode / MP4_DIR / f"{serial}.mp4").is_file() and (episode / DEPTH_DIR / serial).is_dir():
        out.append("mp4-depth")
    if (episode / MP4_DIR / f"{serial}-stereo.mp4").is_file():
        out.append("stereo-mp4")
    return out


def pyzed_available() -> bool:
    try:
        from pyzed import sl  # noqa: F401
    except ImportError:
        return False
    return True


def choose_source(episode: Path, serial: str, wanted: str) -> str:
    """The source to read ``serial``'s frames from: ``wanted``, or for ``auto`` the best one present (an SVO
    counts only when pyzed is installed). Raises :class:`EpisodeFormatError` naming what is there."""
    if wanted not in FRAME_CHOICES:
        raise ValueError(f"--frames must be one of {', '.join(FRAME_CHOICES)}, got {wanted!r}")
    have = available_sources(episode, serial)
    if wanted != "auto":
        if wanted not in have:
            raise EpisodeFormatError(
                f"{episode}: no {wanted} recording for camera {serial} (found: {', '.join(have) or 'none'})"
            )
        return wanted
    usable = [s for s in have if s != "svo" or pyzed_available()]
    if not usable:
        if have:  # only an SVO, and no pyzed: let the SVO reader say how to install it
            return have[0]
        raise EpisodeFormatError(
            f"{episode}: no frames for camera {serial}: none of {RGBD_DIR}/{serial}.h5, {SVO_DIR}/{serial}.svo, "
            f"{MP4_DIR}/{serial}.mp4 + {DEPTH_DIR}/{serial}/, {MP4_DIR}/{serial}-stereo.mp4"
        )
    return usable[0]


def open_source(
    name: str,
    episode: Path,
    serial: str,
    *,
    ours: bool,
    svo_resolution: tuple[int, int],
    baseline: float | None,
    stereo: StereoConfig,
    png_depth_units: str = "mm",
) -> FrameSource:
    if name == "rgbd":
        return RgbdSource(episode, serial, ours=ours)
    if name == "svo":
        return SvoSource(episode, serial, resolution=svo_resolution)
    if name == "mp4-depth":
        return Mp4DepthSource(episode, serial, depth_units=png_depth_units)
    if name == "stereo-mp4":
        if baseline is None:
            raise EpisodeFormatError(
                f"{episode}: stereo-mp4 for {serial} needs observation/camera_extrinsics/{serial}_right (the baseline)"
            )
        return StereoMp4Source(episode, serial, baseline=baseline, config=stereo)
    raise ValueError(f"unknown frame source {name!r}")


def write_depth_png(path: str | os.PathLike, depth_m: np.ndarray) -> None:
    """Write float metres (NaN invalid) as DROID's uint16 millimetre PNG (0 invalid): tests and tools."""
    import cv2

    d = np.asarray(depth_m, dtype=np.float64) * 1000.0
    out = np.zeros(d.shape, np.uint16)
    ok = np.isfinite(d) & (d > 0) & (d < 65535)
    out[ok] = np.round(d[ok]).astype(np.uint16)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), out):
        raise OSError(f"cannot write {path}")


def write_video(
    path: str | os.PathLike, frames_rgb: list[np.ndarray] | np.ndarray, *, fps: float = 15.0
) -> None:
    """Write RGB frames as an MP4 (``mp4v``, what DROID's svo2mp4 uses): tests and tools."""
    import cv2

    frames = list(frames_rgb)
    h, w = frames[0].shape[:2]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not vw.isOpened():
        raise OSError(f"OpenCV cannot write {path}")
    for fr in frames:
        vw.write(cv2.cvtColor(np.ascontiguousarray(fr), cv2.COLOR_RGB2BGR))
    vw.release()
