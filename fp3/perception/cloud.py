"""Depth images to FP3's per-view point clouds: back-projection, base-frame transform, crop, FPS, colour.

Frames and units: depth is metres along the optical axis (planar z) in the OpenCV camera frame (x right,
y down, z forward); ``T_base_cam`` maps camera-frame points into the Panda base frame; output xyz is metres in
the base frame and rgb is in [0, 1]. A cloud is float32 ``(N, 6)``: ``x, y, z, r, g, b``.

What differs from the released FP3 (``policy_wrapper.get_pointcloud`` / ``convert_droid.py``), on purpose:
invalid depth (NaN, inf, <= 0) and points outside the crop box are *removed* before FPS instead of being
overwritten by a black point at the base origin (which FP3 then samples and feeds to the encoder as if it were
a real surface at the robot's base). :mod:`fp3.perception.released` keeps the released behaviour for
comparison and for reading the released files.

Fewer than ``N`` valid points (the rule, also in docs/data.md): the ``M < N`` valid points are all kept, in FPS
order, and the cloud is filled up to ``N`` by repeating that FPS order cyclically (point ``i`` of the output is
FPS point ``i mod M``). Repeats add no geometry that is not there, unlike a zero fill. With no valid point at all
the cloud is ``N`` zero rows (xyz at the base origin, black), the released fill. Either way
:attr:`ViewCloud.n_valid` says how many distinct points there are and :attr:`ViewCloud.padded` is True.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]


@dataclasses.dataclass(frozen=True)
class StatisticalOutlierConfig:
    """open3d's statistical outlier removal (``remove_statistical_outlier``), an optional perception step
    against stereo depth's flying pixels (the ones between a near and a far surface at a depth edge).

    A point is removed when its mean distance to its ``nb_neighbors`` nearest points exceeds the cloud's mean
    of that figure by more than ``std_ratio`` of its standard deviation. Its cost and its effect on a twin
    cloud with the ZED-like depth-noise model are measured in bench/perception.py (docs/data.md).

    Attributes:
        nb_neighbors: neighbours per point (open3d's ``nb_neighbors``).
        std_ratio: the threshold in standard deviations (open3d's ``std_ratio``); smaller removes more.
    """

    nb_neighbors: int = 20
    std_ratio: float = 2.0

    def __post_init__(self) -> None:
        if self.nb_neighbors < 1:
            raise ValueError(f"outlier_removal.nb_neighbors must be >= 1, got {self.nb_neighbors}")
        if not self.std_ratio > 0:
            raise ValueError(f"outlier_removal.std_ratio must be > 0, got {self.std_ratio}")


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """How a depth image becomes one FP3 view cloud.

    Attributes:
        n_points: points per view (FP3 paper and DESIGN: 4000; the released converter wrote 8000).
        crop_min: lower corner (m, base frame) of the workspace box; points outside are removed. Default: the
            released FP3's box, within 1 m of the base origin on every axis.
        crop_max: upper corner (m, base frame) of the box.
        fps_h: fpsample ``bucket_fps_kdline_sampling`` tree height; ``None`` picks it from the point count
            (h = 7 as released for about 50k points; see :func:`default_fps_height`).
        voxel_size: if > 0, points are first reduced to one per voxel of this edge (m) before FPS, which bounds
            the extra coverage error by ``voxel_size * sqrt(3)``; 0 (default) runs FPS on every valid point.
            Worth it only for high-resolution depth (e.g. 1280x720), see docs/data.md.
        pixel_stride: if > 1, only every ``pixel_stride``-th pixel in each image direction is back-projected
            (K is scaled to match). 1 (default) uses every pixel; 2 or 4 make 1280x720 depth cost about what
            640x360 or 320x180 does, at a small coverage cost (measured in bench/perception.py).
        seed: seeds the FPS start point, so a cloud is a deterministic function of its inputs.
        outlier_removal: if given, open3d's statistical outlier removal runs on the in-box points before FPS
            (which otherwise favours isolated points: a flying pixel is far from everything); None (default)
            keeps every point, as released. A dict (a config read back from JSON) is accepted.
    """

    n_points: int = 4000
    crop_min: tuple[float, float, float] = (-1.0, -1.0, -1.0)
    crop_max: tuple[float, float, float] = (1.0, 1.0, 1.0)
    fps_h: int | None = None
    voxel_size: float = 0.0
    pixel_stride: int = 1
    seed: int = 0
    outlier_removal: StatisticalOutlierConfig | None = None

    def __post_init__(self) -> None:
        if isinstance(self.outlier_removal, Mapping):  # asdict -> JSON -> back (extra.json, convert settings)
            object.__setattr__(self, "outlier_removal", StatisticalOutlierConfig(**self.outlier_removal))
        if self.n_points < 1:
            raise ValueError(f"perception.n_points must be >= 1, got {self.n_points}")
        if len(self.crop_min) != 3 or len(self.crop_max) != 3:
            raise ValueError("perception.crop_min and crop_max must have 3 numbers each (x, y, z in metres)")
        if any(lo >= hi for lo, hi in zip(self.crop_min, self.crop_max)):
            raise ValueError(
                f"perception.crop_min {self.crop_min} must be below crop_max {self.crop_max} on every axis"
            )
        if self.pixel_stride < 1:
            raise ValueError(f"perception.pixel_stride must be >= 1, got {self.pixel_stride}")
        if self.voxel_size < 0:
            raise ValueError(f"perception.voxel_size must be >= 0, got {self.voxel_size}")


@dataclasses.dataclass(frozen=True)
class ViewCloud:
    """One view's cloud and what went into it.

    Attributes:
        points: (N, 6) float32, xyz (m, base frame) + rgb in [0, 1].
        n_valid: distinct points in ``points`` (min of N and the valid, in-box points).
        n_in_box: valid points inside the crop box before FPS.
        padded: True when fewer than N valid points remained and the rule in the module docstring filled it.
        n_outliers: in-box points that the outlier removal took out before FPS (0 without it).
    """

    points: F32
    n_valid: int
    n_in_box: int
    padded: bool
    n_outliers: int = 0


@functools.lru_cache(maxsize=16)
def _ray_grid(height: int, width: int, fx: float, fy: float, cx: float, cy: float) -> tuple[F32, F32]:
    """Per-pixel (u - cx) / fx and (v - cy) / fy, cached per image size and intrinsics (live frames repeat K)."""
    u = (np.arange(width, dtype=np.float32) - np.float32(cx)) / np.float32(fx)
    v = (np.arange(height, dtype=np.float32) - np.float32(cy)) / np.float32(fy)
    xr = np.broadcast_to(u[None, :], (height, width)).ravel()
    yr = np.broadcast_to(v[:, None], (height, width)).ravel()
    xr.flags.writeable = False
    yr.flags.writeable = False
    return xr, yr


def valid_depth_mask(depth: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """True where depth is usable: finite and > 0 (NaN, +-inf, 0 and negative are invalid)."""
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0)


def backproject(depth: npt.ArrayLike, K: npt.ArrayLike) -> tuple[F32, npt.NDArray[np.intp]]:
    """Valid pixels of a planar depth image as camera-frame points.

    Args:
        depth: (H, W) metres along the optical axis; NaN, inf and non-positive values are invalid.
        K: (3, 3) OpenCV intrinsics of that image (skew ignored, as ZED's rectified K has none).

    Returns:
        points: (M, 3) float32 in the camera frame (x right, y down, z forward), m.
        index: (M,) flat pixel indices (row-major) of those points, to pick their colours.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {d.shape}")
    Km = np.asarray(K, dtype=np.float64)
    if Km.shape != (3, 3) or not np.all(np.isfinite(Km)) or Km[0, 0] <= 0 or Km[1, 1] <= 0:
        raise ValueError(f"K must be a finite (3, 3) intrinsics matrix with fx, fy > 0, got {Km.tolist()}")
    h, w = d.shape
    xr, yr = _ray_grid(h, w, float(Km[0, 0]), float(Km[1, 1]), float(Km[0, 2]), float(Km[1, 2]))
    flat = d.reshape(-1)
    index = np.flatnonzero(valid_depth_mask(flat))
    z = flat[index].astype(np.float32, copy=False)
    pts = np.empty((index.size, 3), dtype=np.float32)
    np.multiply(xr[index], z, out=pts[:, 0])
    np.multiply(yr[index], z, out=pts[:, 1])
    pts[:, 2] = z
    return pts, index


def transform_points(T_base_cam: npt.ArrayLike, points_cam: npt.ArrayLike) -> F32:
    """Points (M, 3) in the camera frame to the base frame with the 4x4 ``T_base_cam``, float32."""
    T = np.asarray(T_base_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("T_base_cam must be a finite (4, 4) pose")
    p = np.asarray(points_cam, dtype=np.float32)
    return p @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)


def crop_mask(
    points: npt.ArrayLike, crop_min: tuple[float, float, float], crop_max: tuple[float, float, float]
) -> npt.NDArray[np.bool_]:
    """True for points (M, >=3) inside the closed box [crop_min, crop_max] on every axis (base frame, m)."""
    p = np.asarray(points)
    lo = np.asarray(crop_min, dtype=p.dtype)
    hi = np.asarray(crop_max, dtype=p.dtype)
    return np.all((p[:, :3] >= lo) & (p[:, :3] <= hi), axis=1)


def default_fps_height(n: int) -> int:
    """fpsample's kd-line height for ``n`` points: about 2**h buckets of 300-500 points (h=7 near 50k, as
    released), within fpsample's bound 2**h <= n."""
    h = int(np.clip(np.round(np.log2(max(n, 2) / 400.0)), 1, 9))
    while h > 1 and 2**h > n:
        h -= 1
    return h


def voxel_representatives(points: npt.ArrayLike, voxel_size: float) -> npt.NDArray[np.intp]:
    """Indices of one point per occupied voxel (edge ``voxel_size`` m), so every input point lies within
    ``voxel_size * sqrt(3)`` of a returned one. Sorted ascending."""
    p = np.asarray(points, dtype=np.float32)[:, :3]
    if p.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    q = np.floor((p - p.min(axis=0)) / np.float32(voxel_size)).astype(np.int64)
    dims = q.max(axis=0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def statistical_inliers(
    points: npt.ArrayLike, *, nb_neighbors: int = 20, std_ratio: float = 2.0
) -> npt.NDArray[np.intp]:
    """Indices (ascending) of the points (M, >=3) that open3d's statistical outlier removal keeps (see
    :class:`StatisticalOutlierConfig`); every index when there are too few points to judge."""
    p = np.asarray(points)[:, :3]
    if p.shape[0] <= nb_neighbors:
        return np.arange(p.shape[0], dtype=np.intp)
    from robot.cloud_io import to_open3d  # open3d is imported only when the step is configured

    _, kept = to_open3d(p).remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    return np.sort(np.asarray(kept, dtype=np.intp))


def farthest_point_indices(
    points: npt.ArrayLike, n: int, *, seed: int = 0, h: int | None = None, voxel_size: float = 0.0
) -> npt.NDArray[np.intp]:
    """Farthest point sampling with fpsample (exact bucket FPS); returns up to ``n`` indices in FPS order.

    Fewer than ``n`` input points: every point is returned, still in FPS order (the caller pads). The start
    point is drawn from ``seed``, so the result is deterministic. ``voxel_size`` > 0 first keeps one point per
    voxel (see :func:`voxel_representatives`).
    """
    import fpsample  # imported here so `import fp3` stays light

    p = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float32)
    m = p.shape[0]
    if m == 0:
        return np.zeros(0, dtype=np.intp)
    base = None
    if voxel_size > 0:
        base = voxel_representatives(p, voxel_size)
        p = np.ascontiguousarray(p[base])
        m = p.shape[0]
    start = int(np.random.default_rng(seed).integers(m))
    k = min(n, m)
    if m <= 2:
        idx = np.array([start, 1 - start][:k], dtype=np.intp)
    else:
        hh = default_fps_height(m) if h is None else h
        while hh > 1 and 2**hh > m:
            hh -= 1
        idx = np.asarray(fpsample.bucket_fps_kdline_sampling(p, k, hh, start_idx=start), dtype=np.intp)
    return idx if base is None else base[idx]


def pad_by_repeat(points: F32, n: int) -> F32:
    """The documented fill rule: ``M`` points in FPS order to ``n`` rows (row i = point i mod M); zeros if M=0."""
    m = points.shape[0]
    if m >= n:
        return points[:n]
    if m == 0:
        return np.zeros((n, points.shape[1]), dtype=np.float32)
    return points[np.arange(n) % m]


def cloud_from_depth(
    *,
    depth: npt.ArrayLike,
    rgb: npt.ArrayLike,
    K: npt.ArrayLike,
    T_base_cam: npt.ArrayLike,
    config: PerceptionConfig | None = None,
    seed: int | None = None,
) -> ViewCloud:
    """One view: back-project, move to the base frame, drop invalid and out-of-box points, FPS to N, colour.

    Args:
        depth: (H, W) float metres (planar z), NaN/inf/<=0 invalid.
        rgb: (H, W, 3) uint8 (or float in [0, 1]) of the same pixels.
        K: (3, 3) intrinsics of ``depth``.
        T_base_cam: (4, 4) camera pose in the base frame at the exposure.
        config: crop box, N and FPS settings.
        seed: overrides ``config.seed`` for this call (the converter seeds per step).
    """
    cfg = config or PerceptionConfig()
    rgb_a = np.asarray(rgb)
    d = np.asarray(depth)
    if rgb_a.shape[:2] != d.shape or rgb_a.ndim != 3 or rgb_a.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) matching depth {d.shape}, got {rgb_a.shape}")
    if cfg.pixel_stride > 1:
        s = cfg.pixel_stride
        d = d[::s, ::s]
        rgb_a = rgb_a[::s, ::s]
        # pixel u' of the strided image is pixel s*u' of the full one: fx, fy, cx, cy scale by 1/s
        K = np.diag([1.0 / s, 1.0 / s, 1.0]) @ np.asarray(K, dtype=np.float64)
    pts_cam, pix = backproject(d, K)
    pts = transform_points(T_base_cam, pts_cam)
    keep = crop_mask(pts, cfg.crop_min, cfg.crop_max)
    pts = pts[keep]
    pix = pix[keep]
    n_in_box = int(pts.shape[0])
    if cfg.outlier_removal is not None:
        inl = statistical_inliers(
            pts, nb_neighbors=cfg.outlier_removal.nb_neighbors, std_ratio=cfg.outlier_removal.std_ratio
        )
        pts, pix = pts[inl], pix[inl]
    idx = farthest_point_indices(
        pts, cfg.n_points, seed=cfg.seed if seed is None else seed, h=cfg.fps_h, voxel_size=cfg.voxel_size
    )
    colours = rgb_a.reshape(-1, 3)[pix[idx]]
    if colours.dtype == np.uint8:
        colours = colours.astype(np.float32) * np.float32(1.0 / 255.0)
    else:
        colours = np.clip(colours.astype(np.float32), 0.0, 1.0)
    cloud = np.concatenate([pts[idx], colours], axis=1).astype(np.float32, copy=False)
    n_valid = cloud.shape[0]
    return ViewCloud(
        points=pad_by_repeat(cloud, cfg.n_points),
        n_valid=int(n_valid),
        n_in_box=n_in_box,
        padded=n_valid < cfg.n_points,
        n_outliers=n_in_box - int(pts.shape[0]),
    )


def cloud_from_frame(
    frame, T_base_cam: npt.ArrayLike, config: PerceptionConfig | None = None, *, seed: int | None = None
) -> ViewCloud:
    """:func:`cloud_from_depth` for a ``robot.CameraFrame``."""
    return cloud_from_depth(
        depth=frame.depth, rgb=frame.rgb, K=frame.K, T_base_cam=T_base_cam, config=config, seed=seed
    )


def clouds_from_frames(
    frames: Mapping, T_base_cam: Mapping, config: PerceptionConfig | None = None, *, seed: int | None = None
) -> dict[str, ViewCloud]:
    """Every view: ``{role name: ViewCloud}`` from ``{role: CameraFrame}`` and ``{role: T_base_cam}``.

    Role keys may be ``robot.CameraRole`` members or their string values; the result is keyed by the string
    (``"wrist"``, ``"third_person"``).
    """
    out: dict[str, ViewCloud] = {}
    for role, frame in frames.items():
        name = getattr(role, "value", role)
        if role not in T_base_cam:
            raise KeyError(f"no T_base_cam for camera role {name!r}")
        out[str(name)] = cloud_from_frame(frame, T_base_cam[role], config, seed=seed)
    return out


def clouds_from_observation(
    observation, config: PerceptionConfig | None = None, *, seed: int | None = None
) -> dict[str, F32]:
    """What the live runner feeds FP3: ``{role name: (N, 6) float32}`` for a ``robot.Observation``."""
    views = clouds_from_frames(observation.frames, observation.T_base_cam, config, seed=seed)
    return {role: v.points for role, v in views.items()}


def fuse(clouds: Mapping[str, npt.ArrayLike] | list, n_points: int | None = None, *, seed: int = 0) -> F32:
    """Fuse several base-frame clouds into one: concatenate, then FPS to ``n_points`` (default: all points).

    FP3 itself encodes each view separately; the fused cloud is what the viewer shows and what a single-cloud
    policy (DP3) takes. Rows that repeat (padding) are merged before FPS.
    """
    parts = list(clouds.values()) if isinstance(clouds, Mapping) else list(clouds)
    if not parts:
        return np.zeros((0, 6), dtype=np.float32)
    allp = np.concatenate([np.asarray(p, dtype=np.float32) for p in parts], axis=0)
    allp = np.unique(allp, axis=0)
    if n_points is None:
        return allp
    idx = farthest_point_indices(allp, n_points, seed=seed)
    return pad_by_repeat(allp[idx], n_points)


@dataclasses.dataclass(frozen=True)
class PointDropout:
    """FP3's point-dropout augmentation, as a *training-time* transform only.

    For each cloud a ratio r ~ U(0, max_ratio) is drawn and each point is dropped with probability r; a dropped
    point is overwritten by the cloud's first point (kept, not removed, so the shape stays (N, 6)), as the
    released encoder does. The released code also ran it at inference (no ``training`` gate); here it is only
    applied where a training dataset asks for it.

    Attributes:
        max_ratio: upper bound of the dropout ratio (FP3: 0.8).
    """

    max_ratio: float = 0.8

    def __call__(self, cloud: npt.ArrayLike, rng: np.random.Generator) -> F32:
        c = np.array(cloud, dtype=np.float32, copy=True)
        if c.shape[0] == 0:
            return c
        r = rng.uniform(0.0, self.max_ratio)
        drop = rng.random(c.shape[0]) < r
        drop[0] = False
        c[drop] = c[0]
        return c


def _view_job(
    depth: np.ndarray,
    rgb: np.ndarray,
    K: np.ndarray,
    T: np.ndarray,
    config: PerceptionConfig,
    seed: int | None,
) -> ViewCloud:
    return cloud_from_depth(depth=depth, rgb=rgb, K=K, T_base_cam=T, config=config, seed=seed)


class ParallelPerception:
    """:func:`clouds_from_observation` with the views of a tick computed at the same time in worker processes.

    FPS holds the GIL, so threads do not overlap; a persistent process pool does (the first view runs in the
    calling process, the others in ``len(views) - 1`` workers). Worth it where cores are free (the robot
    workstation); on a busy 2-core machine it gains little (bench/perception.py measures it). Use as a context
    manager, or call :meth:`close`.
    """

    def __init__(self, config: PerceptionConfig | None = None, *, workers: int = 1) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.config = config or PerceptionConfig()
        # forkserver: workers never inherit the caller's threads, CUDA context or open files
        ctx = multiprocessing.get_context("forkserver")
        self._pool = ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx)
        # start the workers now, not on the first control tick
        list(self._pool.map(int, range(max(1, workers))))

    def views(self, observation, *, seed: int | None = None) -> dict[str, ViewCloud]:
        items = [
            (getattr(r, "value", r), f, observation.T_base_cam[r]) for r, f in observation.frames.items()
        ]
        futures = [
            (name, self._pool.submit(_view_job, f.depth, f.rgb, f.K, T, self.config, seed))
            for name, f, T in items[1:]
        ]
        out = {}
        if items:
            name, f, T = items[0]
            out[str(name)] = cloud_from_depth(
                depth=f.depth, rgb=f.rgb, K=f.K, T_base_cam=T, config=self.config, seed=seed
            )
        for name, fut in futures:
            out[str(name)] = fut.result()
        return out

    def __call__(self, observation, *, seed: int | None = None) -> dict[str, F32]:
        """``{role name: (N, 6) float32}``, the same clouds as :func:`clouds_from_observation`."""
        return {r: v.points for r, v in self.views(observation, seed=seed).items()}

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> ParallelPerception:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
