"""The hardware contract, the real drivers, the MuJoCo twin and the safety layer.

Nothing here imports a hardware SDK at import time: ``polymetis`` and ``pyzed`` are imported by their
drivers when those are used.
"""

from robot.agent import Agent
from robot.camera import Camera
from robot.chunk import ActionChunk, ChunkPolicy
from robot.device import Device
from robot.env import EnvConfig, RobotEnv, run_episode
from robot.errors import (
    CameraError,
    ConfigError,
    DeviceAlreadyConnectedError,
    DeviceNotConnectedError,
    MissingDependencyError,
    RobotError,
    RobotFaultError,
)
from robot.mounts import CameraMount
from robot.rate import LoopStats, RateKeeper
from robot.robot import Robot
from robot.safety import SafetyConfig, SafetyLayer, SafetyReport
from robot.types import Action, CameraFrame, CameraRole, Observation, RobotState

__all__ = [
    "Action",
    "ActionChunk",
    "Agent",
    "Camera",
    "CameraError",
    "CameraFrame",
    "CameraMount",
    "CameraRole",
    "ChunkPolicy",
    "ConfigError",
    "Device",
    "DeviceAlreadyConnectedError",
    "DeviceNotConnectedError",
    "EnvConfig",
    "LoopStats",
    "MissingDependencyError",
    "Observation",
    "RateKeeper",
    "Robot",
    "RobotEnv",
    "RobotError",
    "RobotFaultError",
    "RobotState",
    "SafetyConfig",
    "SafetyLayer",
    "SafetyReport",
    "run_episode",
]
