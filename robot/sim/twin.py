"""The MuJoCo twin of the DROID setup: one robot, a third-person and a wrist camera (with
``SceneConfig.droid_rig`` also DROID's second exterior camera, recorded only), true extrinsics."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from types import TracebackType

import mujoco
import numpy as np

from robot.env import EnvConfig, RobotEnv
from robot.geometry import FloatArray, invert_pose
from robot.kinematics import IKConfig
from robot.mounts import CameraMount
from robot.safety import SafetyConfig
from robot.sim.camera import SimCamera, SimCameraConfig
from robot.sim.depth_noise import DepthNoiseConfig
from robot.sim.robot import SimRobot
from robot.sim.scene import EXTERIOR_2_CAMERA, THIRD_PERSON_CAMERA, WRIST_CAMERA, SceneConfig, build_spec
from robot.sim.world import SimWorld
from robot.types import CameraRole

#: The MuJoCo camera that stands in for each role.
CAMERA_NAMES: dict[CameraRole, str] = {
    CameraRole.THIRD_PERSON: THIRD_PERSON_CAMERA,
    CameraRole.WRIST: WRIST_CAMERA,
}


@dataclasses.dataclass(frozen=True)
class TwinConfig:
    """The twin's settings.

    Attributes:
        width, height: render resolution of both cameras (FP3 used 320x180).
        control_hz: the control rate; each robot command advances sim time by one period.
        realtime: pace the loop to wall time (off: sim time advances as fast as the machine allows).
        depth_noise: a ZED-like depth noise model, or None for exact depth.
        seed: seeds the depth noise.
        scene: what goes in the scene (camera placement, table, ball).
        safety: the safety limits (the same layer as on the real robot).
        ik: the IK solver's settings.
    """

    width: int = 320
    height: int = 180
    control_hz: float = 15.0
    realtime: bool = False
    depth_noise: DepthNoiseConfig | None = None
    seed: int = 0
    scene: SceneConfig = dataclasses.field(default_factory=SceneConfig)
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    ik: IKConfig = dataclasses.field(default_factory=IKConfig)

    @property
    def ball_radius(self) -> float:
        return self.scene.ball_radius


class Twin:
    """Builds the scene and wires a :class:`SimRobot`, two :class:`SimCamera` and their true mounts.

    Args:
        config: the twin's settings.
        edit_spec: called on the ``MjSpec`` before it is compiled (tasks add their objects this way).
    """

    def __init__(
        self, config: TwinConfig | None = None, *, edit_spec: Callable[[mujoco.MjSpec], None] | None = None
    ) -> None:
        self.config = config or TwinConfig()
        spec = build_spec(self.config.scene)
        if edit_spec is not None:
            edit_spec(spec)
        self.model = spec.compile()
        self.world = SimWorld(self.model)
        self.robot = SimRobot(
            self.world, control_hz=self.config.control_hz, safety=self.config.safety, ik=self.config.ik
        )
        self.cameras = [
            SimCamera(
                self.world,
                camera=name,
                role=role,
                config=SimCameraConfig(
                    width=self.config.width,
                    height=self.config.height,
                    min_depth=0.3 if role is CameraRole.THIRD_PERSON else 0.1,
                    depth_noise=self.config.depth_noise,
                    seed=self.config.seed + i,
                ),
            )
            for i, (role, name) in enumerate(CAMERA_NAMES.items())
        ]
        if self.config.scene.droid_rig:
            # DROID's second exterior ZED 2: rendered with each third-person frame and recorded beside it
            # (the episode writer's ``exterior_2``); no env, policy or viewer sees it
            exterior_2 = SimCamera(
                self.world,
                camera=EXTERIOR_2_CAMERA,
                role=CameraRole.THIRD_PERSON,
                config=SimCameraConfig(
                    width=self.config.width,
                    height=self.config.height,
                    min_depth=0.3,
                    depth_noise=self.config.depth_noise,
                    seed=self.config.seed + len(self.cameras),
                ),
            )
            third = next(c for c in self.cameras if c.role is CameraRole.THIRD_PERSON)
            third.companions.append((exterior_2, EXTERIOR_2_CAMERA))
        self.mounts = self.true_mounts()

    @property
    def data(self) -> mujoco.MjData:
        return self.world.data

    def true_T_base_cam(self, role: CameraRole) -> FloatArray:
        """Ground truth: the camera's pose in the base frame now (OpenCV convention)."""
        return self.world.T_base_cam(CAMERA_NAMES[role])

    def true_T_flange_cam(self) -> FloatArray:
        """Ground truth: the wrist camera's pose in the flange frame (OpenCV convention)."""
        return invert_pose(self.world.T_base_flange()) @ self.world.T_base_cam(WRIST_CAMERA)

    def true_mounts(self) -> dict[CameraRole, CameraMount]:
        """Each camera's true extrinsics, as a perfect calibration would give them."""
        return {
            CameraRole.THIRD_PERSON: CameraMount(
                role=CameraRole.THIRD_PERSON,
                T_parent_cam=self.true_T_base_cam(CameraRole.THIRD_PERSON),
                source="twin ground truth",
            ),
            CameraRole.WRIST: CameraMount(
                role=CameraRole.WRIST, T_parent_cam=self.true_T_flange_cam(), source="twin ground truth"
            ),
        }

    def env(
        self,
        *,
        mounts: dict[CameraRole, CameraMount] | None = None,
        roles: tuple[CameraRole, ...] | None = None,
    ) -> RobotEnv:
        """A ``RobotEnv`` over this twin (true extrinsics unless ``mounts`` is given, e.g. from a calibration)."""
        cameras = [c for c in self.cameras if roles is None or c.role in roles]
        return RobotEnv(
            robot=self.robot,
            cameras=cameras,
            mounts=mounts or self.mounts,
            config=EnvConfig(control_hz=self.config.control_hz, realtime=self.config.realtime),
        )

    def reset(self, q_arm: np.ndarray | None = None) -> None:
        """Teleport the arm to ``q_arm`` (default: home), gripper open, objects at their initial poses."""
        self.world.reset(q_arm)

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> Twin:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
