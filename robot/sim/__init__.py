"""The MuJoCo twin of the DROID setup (Panda + Robotiq 2F-85, ZED 2 and ZED mini stand-ins).

Import is cheap; MuJoCo loads with this package. Rendering needs ``MUJOCO_GL=egl`` (or ``osmesa``) on a
machine without a display; :func:`ensure_headless_gl` sets EGL when nothing was chosen.
"""

import os


def ensure_headless_gl() -> None:
    """Choose EGL for MuJoCo's offscreen rendering when no backend was chosen and there is no display."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
    if os.environ.get("MUJOCO_GL") == "egl":
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


ensure_headless_gl()

from robot.sim.camera import SimCamera, SimCameraConfig  # noqa: E402
from robot.sim.depth_noise import DepthNoiseConfig  # noqa: E402
from robot.sim.robot import SimRobot  # noqa: E402
from robot.sim.scene import SceneConfig  # noqa: E402
from robot.sim.twin import CAMERA_NAMES, Twin, TwinConfig  # noqa: E402
from robot.sim.world import SimWorld  # noqa: E402

__all__ = [
    "CAMERA_NAMES",
    "DepthNoiseConfig",
    "SceneConfig",
    "SimCamera",
    "SimCameraConfig",
    "SimRobot",
    "SimWorld",
    "Twin",
    "TwinConfig",
    "ensure_headless_gl",
]
