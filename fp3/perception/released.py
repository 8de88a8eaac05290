"""The released FP3 robot-time cloud pipeline (``droid/evaluation/policy_wrapper.py: get_pointcloud``), on CPU.

Kept as the baseline for ``bench/perception.py`` and for comparisons; not used by the live path. Differences
from :mod:`fp3.perception.cloud` (the released behaviour, see reference/fp3-architecture.md 5.3 and 9):
every pixel becomes a point; NaN/inf become 0 and points outside the +-1 m box are overwritten by an all-zero
row (a black point at the base origin) instead of being removed; FPS runs over all H*W points with
``fpsample.bucket_fps_kdline_sampling(..., h=7)`` and a random start. The released code sampled 8000 points;
``n_points`` makes the comparison at the same N.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def released_cloud(
    *,
    depth: npt.ArrayLike,
    rgb: npt.ArrayLike,
    K: npt.ArrayLike,
    T_base_cam: npt.ArrayLike,
    n_points: int = 8000,
    h: int = 7,
    seed: int = 0,
) -> npt.NDArray[np.float32]:
    """(n_points, 6) float32 as the released robot-time code makes it (ZED's XYZ replaced by back-projection)."""
    import fpsample

    d = np.asarray(depth, dtype=np.float32)
    Km = np.asarray(K, dtype=np.float64)
    H, W = d.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    # ZED's XYZ measure: NaN where depth is invalid, computed for every pixel.
    xyz = np.stack([(u - Km[0, 2]) / Km[0, 0] * d, (v - Km[1, 2]) / Km[1, 1] * d, d], axis=-1)
    rgb_f = np.asarray(rgb, dtype=np.float32) / 255.0
    pcd_camera = np.concatenate([xyz, rgb_f], axis=2).reshape(-1, 6)
    # transform_point_cloud: homogeneous float64 matmul, as released
    T = np.asarray(T_base_cam, dtype=np.float64)
    xyz_h = np.hstack((pcd_camera[:, :3], np.ones((pcd_camera.shape[0], 1))))
    xyz_world = np.matmul(T, xyz_h.T).T[:, :3]
    pcd_world = np.hstack((xyz_world, pcd_camera[:, 3:]))
    pcd_world = np.nan_to_num(pcd_world, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
    mask = (pcd_world[:, :3] < -1.0) | (pcd_world[:, :3] > 1.0)
    pcd_world[mask.any(axis=-1)] = 0.0
    start = int(np.random.default_rng(seed).integers(pcd_world.shape[0]))
    index = fpsample.bucket_fps_kdline_sampling(pcd_world[:, :3], n_points, h, start_idx=start)
    return pcd_world[index]
