"""Where each camera sits: a fixed pose in the base frame, or a pose on the flange."""

from __future__ import annotations

import dataclasses

import numpy as np

from robot.errors import ConfigError
from robot.geometry import FloatArray, is_rotation
from robot.types import CameraRole


@dataclasses.dataclass(frozen=True)
class CameraMount:
    """A camera's extrinsics, in the OpenCV camera convention (x right, y down, z forward).

    Attributes:
        role: ``third_person`` (then ``T_parent_cam`` is ``T_base_cam``) or ``wrist`` (then it is
            ``T_flange_cam``, from hand-eye calibration).
        T_parent_cam: (4, 4) the camera's pose in its parent frame.
        source: where the pose came from (``calibration:<file>``, ``twin ground truth``, ...).
    """

    role: CameraRole
    T_parent_cam: FloatArray
    source: str = "unknown"

    def __post_init__(self) -> None:
        T = np.asarray(self.T_parent_cam)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rotation(T[:3, :3], atol=1e-5):
            raise ConfigError(
                f"extrinsics of the {self.role.value} camera ({self.source}) are not a valid pose"
            )

    def T_base_cam(self, T_base_flange: FloatArray) -> FloatArray:
        """The camera pose in the base frame, given the flange pose at the same instant."""
        if self.role is CameraRole.WRIST:
            return T_base_flange @ self.T_parent_cam
        return self.T_parent_cam.copy()
