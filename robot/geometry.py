"""Pose helpers. Poses are 4x4 float64 homogeneous matrices ``T_<to>_<from>``.

Euler angles follow DROID: extrinsic "xyz" as scipy's lowercase convention.
The 6D rotation is the released FP3's: the first two *rows* of R, flattened.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]


def make_pose(R: npt.ArrayLike, p: npt.ArrayLike) -> FloatArray:
    """The 4x4 pose with rotation ``R`` (3x3) and translation ``p`` (3)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    T[:3, 3] = np.asarray(p, dtype=np.float64)
    return T


def invert_pose(T: FloatArray) -> FloatArray:
    """``T_b_a`` from ``T_a_b``, using the rotation's transpose."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: FloatArray, points: npt.ArrayLike) -> FloatArray:
    """Apply ``T_b_a`` to (N, 3) points in frame a, giving points in frame b."""
    pts = np.asarray(points)
    return pts @ T[:3, :3].T + T[:3, 3]


def pose_from_cartesian_position(cartesian_position: npt.ArrayLike) -> FloatArray:
    """DROID's 6-number ``cartesian_position`` (xyz, extrinsic Euler "xyz") as a 4x4 pose."""
    c = np.asarray(cartesian_position, dtype=np.float64)
    return make_pose(Rotation.from_euler("xyz", c[3:6]).as_matrix(), c[:3])


def cartesian_position_from_pose(T: FloatArray) -> FloatArray:
    """A 4x4 pose as DROID's ``cartesian_position``: xyz (m) + extrinsic Euler "xyz" (rad)."""
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_euler("xyz")])


def rotation_to_6d(R: npt.ArrayLike) -> FloatArray:
    """The released FP3's 6D rotation: the first two rows of R, flattened. Works on (..., 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def rotation_from_6d(r6: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`rotation_to_6d` by Gram-Schmidt on the two rows (the third is their cross product)."""
    r6 = np.asarray(r6, dtype=np.float64)
    a = r6[..., 0:3]
    b = r6[..., 3:6]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-2)


def rotation_angle(R: FloatArray) -> float:
    """The angle (rad) of rotation matrix ``R``, in [0, pi]."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_error(T_a: FloatArray, T_b: FloatArray) -> tuple[float, float]:
    """(translation distance in m, rotation angle in rad) between two poses."""
    dp = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    return dp, rotation_angle(T_a[:3, :3].T @ T_b[:3, :3])


def is_rotation(R: FloatArray, atol: float = 1e-6) -> bool:
    """Whether R is a proper rotation (orthonormal, determinant +1) within ``atol``."""
    return bool(np.allclose(R.T @ R, np.eye(3), atol=atol) and abs(np.linalg.det(R) - 1.0) < atol)
