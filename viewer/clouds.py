"""Display clouds straight from camera frames, for when the policy did not hand over the clouds it used.

This is a viewer-side, display-only back-projection (stride subsampling, no FPS, no crop box): the policy's
own clouds come from ``fp3.perception``. It runs in the viewer thread, never in the control loop.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from robot.geometry import FloatArray
from robot.types import CameraFrame


def display_cloud(
    frame: CameraFrame, T_base_cam: FloatArray, *, max_points: int = 20000, max_depth: float = 3.0
) -> npt.NDArray[np.float32]:
    """(N, 6) float32: xyz in the base frame (m) and rgb in [0, 1] of the valid pixels of ``frame``.

    N is the number of pixels on the stride grid, the same for every frame of a camera: when fewer pixels are
    valid, valid points repeat (cyclically) to fill it; with none valid the cloud is N zero rows.

    Args:
        frame: depth in metres along the optical axis (OpenCV camera frame), NaN where invalid.
        T_base_cam: (4, 4) the camera's pose in the base frame at the frame's instant.
        max_points: about this many points at most, by a regular pixel stride.
        max_depth: depths at or beyond this (m) are dropped (the renderer's far plane, sky).
    """
    h, w = frame.depth.shape
    stride = max(1, int(np.ceil(np.sqrt(h * w / max(max_points, 1)))))
    depth = frame.depth[::stride, ::stride]
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    valid = np.isfinite(depth) & (depth > 0) & (depth < max_depth)
    z = depth[valid].astype(np.float64)
    K = frame.K
    x = (u[valid] - K[0, 2]) / K[0, 0] * z
    y = (v[valid] - K[1, 2]) / K[1, 1] * z
    p_cam = np.stack([x, y, z], axis=1)
    p_base = p_cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]
    rgb = frame.rgb[::stride, ::stride][valid].astype(np.float32) / 255.0
    cloud = np.concatenate([p_base.astype(np.float32), rgb], axis=1)
    # A constant length per camera lets the viewer update the points in place; a new length would re-create
    # the node, which the browser fades in (a washed-out scene at 15 Hz). Repeat valid points to fill.
    n = depth.size
    if len(cloud) == 0:
        return np.zeros((n, 6), dtype=np.float32)
    return cloud[np.arange(n) % len(cloud)]
