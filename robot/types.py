"""The data that crosses package borders: robot state, camera frames, actions, observations.

Frames and units (see shared/DESIGN.md): the base frame is the Panda's link0 (x forward, y left, z up);
metres, radians, seconds; poses are 4x4 float64 matrices named ``T_<to>_<from>``; the end effector is the
flange (``panda_link8``); the gripper position is in [0, 1], 0 open, 1 closed; timestamps are monotonic
nanoseconds (sim time in the twin).
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np
import numpy.typing as npt

from robot.geometry import cartesian_position_from_pose

FloatArray = npt.NDArray[np.float64]


class CameraRole(str, enum.Enum):
    """Where a camera sits. ``third_person`` is fixed in the base frame; ``wrist`` rides on the flange."""

    THIRD_PERSON = "third_person"
    WRIST = "wrist"


@dataclasses.dataclass(frozen=True)
class RobotState:
    """One reading of the arm and gripper.

    Attributes:
        joint_positions: (7,) rad.
        joint_velocities: (7,) rad/s.
        T_base_flange: (4, 4) pose of ``panda_link8`` in the base frame.
        gripper_position: in [0, 1], 0 open, 1 closed.
        timestamp_ns: monotonic time of the reading.
    """

    joint_positions: FloatArray
    joint_velocities: FloatArray
    T_base_flange: FloatArray
    gripper_position: float
    timestamp_ns: int

    def __post_init__(self) -> None:
        _check_shape("joint_positions", self.joint_positions, (7,))
        _check_shape("joint_velocities", self.joint_velocities, (7,))
        _check_shape("T_base_flange", self.T_base_flange, (4, 4))

    @property
    def cartesian_position(self) -> FloatArray:
        """DROID's ``cartesian_position``: xyz (m) + extrinsic Euler "xyz" (rad), 6 numbers."""
        return cartesian_position_from_pose(self.T_base_flange)


@dataclasses.dataclass(frozen=True)
class CameraFrame:
    """One RGB-D frame from one camera.

    Attributes:
        serial: the camera's serial number (a name in the twin).
        role: where the camera sits.
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 metres along the optical axis, NaN where invalid.
        K: (3, 3) pinhole intrinsics of ``rgb`` and ``depth`` (OpenCV convention: x right, y down, z forward).
        timestamp_ns: monotonic time of the exposure.
    """

    serial: str
    role: CameraRole
    rgb: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.float32]
    K: FloatArray
    timestamp_ns: int

    def __post_init__(self) -> None:
        if self.rgb.ndim != 3 or self.rgb.shape[2] != 3 or self.rgb.dtype != np.uint8:
            raise ValueError(
                f"camera {self.serial}: rgb must be (H, W, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}"
            )
        if self.depth.shape != self.rgb.shape[:2] or self.depth.dtype != np.float32:
            raise ValueError(
                f"camera {self.serial}: depth must be {self.rgb.shape[:2]} float32, "
                f"got {self.depth.shape} {self.depth.dtype}"
            )
        _check_shape("K", self.K, (3, 3))

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


@dataclasses.dataclass(frozen=True)
class Action:
    """An absolute target for this control tick (DROID's ``cartesian_position`` action space).

    Attributes:
        T_base_flange: (4, 4) target pose of the flange in the base frame.
        gripper_position: target in [0, 1], 0 open, 1 closed.
    """

    T_base_flange: FloatArray
    gripper_position: float

    @classmethod
    def hold(cls, state: RobotState) -> Action:
        """The action that keeps the robot where it is."""
        return cls(T_base_flange=state.T_base_flange.copy(), gripper_position=state.gripper_position)


@dataclasses.dataclass(frozen=True)
class Observation:
    """What an agent sees at one control tick.

    Attributes:
        robot: the robot state.
        frames: one frame per camera role present.
        T_base_cam: per role, the camera pose in the base frame at this instant (for ``wrist``,
            ``T_base_flange(t) @ T_flange_cam``).
        timestamp_ns: when the observation was assembled.
        instruction: the language instruction of the episode, if any.
    """

    robot: RobotState
    frames: dict[CameraRole, CameraFrame]
    T_base_cam: dict[CameraRole, FloatArray]
    timestamp_ns: int
    instruction: str = ""


def _check_shape(name: str, value: np.ndarray, shape: tuple[int, ...]) -> None:
    if not isinstance(value, np.ndarray) or value.shape != shape:
        got = getattr(value, "shape", type(value).__name__)
        raise ValueError(f"{name} must be an array of shape {shape}, got {got}")
