"""Point clouds to and from PLY / PCD files, and to open3d, with open3d imported only when used.

Any cloud the project shows or stores (a policy-input view, a fused cloud, a calibration check's cloud) is
``(N, 3)`` xyz or the project's ``(N, 6)`` xyz + rgb; :func:`write_cloud` writes either as ``.ply`` or
``.pcd`` (binary), and :func:`read_cloud` reads them back, so MeshLab, CloudCompare, PCL or open3d open what
the stack saw. Frames are whatever the caller's points are in (the project's clouds: the Panda base frame,
metres); a file does not record the frame, so name it in the file or folder name.

Precision: xyz is stored as float32 in PCD and as double in open3d's PLY, so float32 points read back
bit-exact; colours are stored as 8-bit per channel, so rgb in [0, 1] reads back within 0.5 / 255.

open3d is a dependency of the distribution but slow to import (1.7 s measured here), so it is imported in the
functions; where it is missing, :func:`require_open3d` raises :class:`~robot.errors.MissingDependencyError`
saying how to install it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from robot.errors import MissingDependencyError

F32 = npt.NDArray[np.float32]

#: the file types :func:`write_cloud` and :func:`read_cloud` handle (lower-case suffixes)
CLOUD_SUFFIXES = (".ply", ".pcd")


def require_open3d() -> Any:
    """The ``open3d`` module, or :class:`~robot.errors.MissingDependencyError` saying how to install it."""
    try:
        import open3d
    except ImportError as exc:  # a missing libusb-1.0 (CPU build) surfaces as ImportError too
        raise MissingDependencyError(
            f"open3d cannot be imported ({exc}): run `pip install open3d-cpu` (scripts/setup.sh installs it; "
            "on Debian its CPU build also needs `apt-get install libusb-1.0-0`)"
        ) from exc
    return open3d


def to_open3d(
    points_xyz: npt.ArrayLike,
    colors_rgb: npt.ArrayLike | None = None,
    *,
    normals: npt.ArrayLike | None = None,
) -> Any:
    """An ``open3d.geometry.PointCloud`` of ``(N, 3)`` points (optional ``(N, 3)`` rgb in [0, 1], normals)."""
    o3d = require_open3d()
    xyz = np.asarray(points_xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {xyz.shape}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    for name, values in (("colors", colors_rgb), ("normals", normals)):
        if values is None:
            continue
        v = np.asarray(values, dtype=np.float64)
        if v.shape != xyz.shape:
            raise ValueError(f"{name} must be {xyz.shape} like the points, got shape {v.shape}")
        setattr(pcd, name, o3d.utility.Vector3dVector(v))
    return pcd


def _split(
    points_xyz: npt.ArrayLike, colors_rgb: npt.ArrayLike | None
) -> tuple[np.ndarray, np.ndarray | None]:
    p = np.asarray(points_xyz)
    if p.ndim != 2 or p.shape[1] not in (3, 6):
        raise ValueError(f"a cloud is (N, 3) xyz or (N, 6) xyz + rgb, got shape {p.shape}")
    if p.shape[1] == 6:
        if colors_rgb is not None:
            raise ValueError("give the colours either as columns 3:6 of the cloud or as colors_rgb, not both")
        return p[:, :3], p[:, 3:6]
    return p, None if colors_rgb is None else np.asarray(colors_rgb)


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in CLOUD_SUFFIXES:
        ends = " or ".join(CLOUD_SUFFIXES)
        raise ValueError(f"{path}: a cloud file must end in {ends}, not {s or 'nothing'}")
    return s


def write_cloud(path: str | Path, points_xyz: npt.ArrayLike, colors_rgb: npt.ArrayLike | None = None) -> Path:
    """Write a cloud as binary PLY or PCD (by ``path``'s suffix); returns the path.

    Args:
        path: ``*.ply`` or ``*.pcd``; its folder must exist.
        points_xyz: ``(N, 3)`` xyz, or the project's ``(N, 6)`` cloud (xyz + rgb in [0, 1]).
        colors_rgb: ``(N, 3)`` rgb in [0, 1] for an ``(N, 3)`` cloud (clipped to [0, 1]); None: no colours.

    Raises:
        ValueError: a wrong suffix or shape, or an empty or non-finite cloud.
        OSError: open3d could not write the file.
    """
    p = Path(path)
    _suffix(p)
    xyz, rgb = _split(points_xyz, colors_rgb)
    if len(xyz) == 0:
        raise ValueError(f"{p}: the cloud has no points")
    if not np.all(np.isfinite(xyz)):
        raise ValueError(f"{p}: the cloud has NaN or inf coordinates")
    pcd = to_open3d(xyz, None if rgb is None else np.clip(rgb, 0.0, 1.0))
    o3d = require_open3d()
    if not o3d.io.write_point_cloud(str(p), pcd, write_ascii=False, compressed=False, print_progress=False):
        raise OSError(f"open3d could not write {p}")
    return p


def read_cloud(path: str | Path) -> tuple[F32, F32 | None]:
    """Read a PLY or PCD cloud: ``(xyz (N, 3) float32, rgb (N, 3) float32 in [0, 1] or None)``.

    ``np.concatenate([xyz, rgb], axis=1)`` is the project's ``(N, 6)`` cloud again.

    Raises:
        FileNotFoundError: no such file.
        ValueError: a wrong suffix, or a file open3d reads no points from.
    """
    p = Path(path)
    _suffix(p)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such cloud file")
    o3d = require_open3d()
    pcd = o3d.io.read_point_cloud(str(p), print_progress=False)
    if not pcd.has_points():
        raise ValueError(f"{p}: open3d read no points from it (not a point cloud, or empty)")
    xyz = np.asarray(pcd.points, dtype=np.float32)
    rgb = np.asarray(pcd.colors, dtype=np.float32) if pcd.has_colors() else None
    return xyz, rgb
