"""The twin's cameras: MuJoCo renders standing in for the ZED 2 (third person) and the ZED mini (wrist)."""

from __future__ import annotations

import dataclasses

import numpy as np

from robot.camera import Camera
from robot.errors import ConfigError
from robot.sim.depth_noise import DepthNoiseConfig, apply_depth_noise
from robot.sim.world import SimWorld
from robot.types import CameraFrame, CameraRole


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

    def __init__(self, world: SimWorld, *, camera: str, role: CameraRole, config: SimCameraConfig) -> None:
        super().__init__(serial=f"sim_{camera}", role=role)
        self.world = world
        self.camera = camera
        self.config = config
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
        return CameraFrame(
            serial=self.serial,
            role=self.role,
            rgb=rgb,
            depth=depth,
            K=self.K,
            timestamp_ns=self.world.time_ns,
        )
