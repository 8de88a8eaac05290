"""The twin's cameras: MuJoCo renders standing in for the ZED 2 (third person) and the ZED mini (wrist).

Each renders its left eye only; its frames (:class:`SimFrame`) also carry the stereo baseline of the ZED it
stands in for (ZED 2: 0.12 m, ZED mini: 0.063 m), so that a recorded episode has DROID's ``_right``
extrinsics and intrinsics (where that ZED's right eye is), and, with DROID's rig (``SceneConfig.droid_rig``),
the third-person frame carries the second exterior camera's frame, taken at the same instant
(:class:`Companion`), for the episode writer to record as DROID's third camera.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from robot.camera import Camera
from robot.errors import ConfigError
from robot.sim.depth_noise import DepthNoiseConfig, apply_depth_noise
from robot.sim.world import SimWorld
from robot.types import CameraFrame, CameraRole

#: the rectified stereo baselines (m) of the cameras the twin's stand in for (Stereolabs datasheets)
ZED2_BASELINE = 0.12
ZED_MINI_BASELINE = 0.063


@dataclasses.dataclass(frozen=True)
class Companion:
    """A camera recorded beside another one (DROID's second exterior camera in the twin): its frame, taken with
    the frame that carries it, its pose in the base frame then, and the role the episode writer records it as
    (``exterior_2``)."""

    serial: str
    role: str
    frame: CameraFrame
    T_base_cam: np.ndarray


@dataclasses.dataclass(frozen=True)
class SimFrame(CameraFrame):
    """A twin camera's frame: a :class:`~robot.types.CameraFrame` plus the stereo ``baseline`` (m) of the ZED it
    stands in for, and the ``companions`` rendered with it."""

    baseline: float | None = None
    companions: tuple[Companion, ...] = ()


@dataclasses.dataclass(frozen=True)
class SimCameraConfig:
    """Attributes:
    width, height: render resolution (FP3 used 320x180).
    min_depth, max_depth: the sensor's range (m); depth outside it is NaN, as the ZED reports it.
    depth_noise: a ZED-like noise model, or None for exact depth.
    seed: seeds the noise.
    """

    width: int = 320
    height: int = 180
    min_depth: float = 0.1
    max_depth: float = 10.0
    depth_noise: DepthNoiseConfig | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ConfigError(
                f"camera resolution must be within 16..4096 pixels, got {self.width}x{self.height}"
            )
        if not 0 < self.min_depth < self.max_depth:
            raise ConfigError(
                f"camera depth range must satisfy 0 < min < max, got {self.min_depth}..{self.max_depth}"
            )


class SimCamera(Camera):
    """Renders the camera named ``camera`` in the twin when read (the newest frame is the current state)."""

    def __init__(
        self,
        world: SimWorld,
        *,
        camera: str,
        role: CameraRole,
        config: SimCameraConfig,
        baseline: float | None = None,
    ) -> None:
        super().__init__(serial=f"sim_{camera}", role=role)
        self.world = world
        self.camera = camera
        self.config = config
        #: the stereo baseline of the ZED this camera stands in for (default by role: ZED 2 or ZED mini)
        self.baseline = (
            baseline
            if baseline is not None
            else (ZED_MINI_BASELINE if role is CameraRole.WRIST else ZED2_BASELINE)
        )
        #: (camera, the role to record it as) rendered with each frame of this one (DROID's rig)
        self.companions: list[tuple[SimCamera, str]] = []
        self._rng = np.random.default_rng(config.seed)
        world.model.camera(camera)  # fail early on an unknown name
        if (
            config.width > world.model.vis.global_.offwidth
            or config.height > world.model.vis.global_.offheight
        ):
            raise ConfigError(
                f"{self.name}: {config.width}x{config.height} exceeds the twin's offscreen buffer "
                f"{world.model.vis.global_.offwidth}x{world.model.vis.global_.offheight}; raise "
                "SceneConfig.max_resolution"
            )

    @property
    def K(self) -> np.ndarray:
        return self.world.intrinsics(self.camera, self.config.width, self.config.height)

    def _connect(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass

    def _read(self) -> CameraFrame:
        cfg = self.config
        rgb, depth = self.world.render(self.camera, cfg.width, cfg.height)
        depth[(depth < cfg.min_depth) | (depth > min(cfg.max_depth, 0.99 * self.world.far_plane()))] = np.nan
        if cfg.depth_noise is not None:
            depth = apply_depth_noise(depth, cfg.depth_noise, self._rng)
        return SimFrame(
            serial=self.serial,
            role=self.role,
            rgb=rgb,
            depth=depth,
            K=self.K,
            timestamp_ns=self.world.time_ns,
            baseline=self.baseline,
            companions=tuple(
                Companion(cam.serial, role, cam._read(), self.world.T_base_cam(cam.camera))
                for cam, role in self.companions
            ),
        )
