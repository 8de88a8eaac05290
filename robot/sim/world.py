"""The simulated world shared by the twin's robot and cameras: model, state, sim time, rendering."""

from __future__ import annotations

import atexit
import importlib
import importlib.util
import os
import sys
import weakref

import mujoco
import numpy as np
import numpy.typing as npt

from robot import panda
from robot.errors import CameraError
from robot.geometry import FloatArray
from robot.sim.scene import (
    ARM_ACTUATORS,
    ARM_JOINTS,
    FLANGE_SITE,
    GRIPPER_ACTUATOR,
    GRIPPER_DRIVER_CLOSED,
    GRIPPER_DRIVER_JOINT,
)

#: OpenCV camera axes (x right, y down, z forward) expressed in MuJoCo's (x right, y up, z backward).
T_MJCAM_CVCAM = np.diag([1.0, -1.0, -1.0, 1.0])


def _load_triton_before_software_gl() -> None:
    """Import triton (when installed) before the first GL context.

    Mesa's llvmpipe loads the system's libLLVM; triton's extension, loaded later (``torch._dynamo`` imports
    it, e.g. through torchvision or torch.compile), then segfaults on the clashing LLVM symbols. Loaded in
    the other order both work, so the twin loads triton first. Measured: about 0.5 s, once per process.
    """
    if "triton" in sys.modules or importlib.util.find_spec("triton") is None:
        return
    try:
        importlib.import_module("triton")
    except Exception:  # noqa: BLE001 - a broken triton only matters to torch.compile, not to rendering
        pass


class SimWorld:
    """Owns ``MjModel``/``MjData``. Sim time advances only when :meth:`advance` is called."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.arm_qadr = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.arm_dadr = np.array([model.joint(j).dofadr[0] for j in ARM_JOINTS])
        self.arm_act = np.array([model.actuator(a).id for a in ARM_ACTUATORS])
        self.gripper_act = model.actuator(GRIPPER_ACTUATOR).id
        self.gripper_qadr = model.joint(GRIPPER_DRIVER_JOINT).qposadr[0]
        self.flange_site = model.site(FLANGE_SITE).id
        self._time_offset_ns = 0
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.reset()

    # State ---------------------------------------------------------------------------------------

    def reset(self, q_arm: FloatArray | None = None) -> None:
        """Teleport to a posture (default: home) with the gripper open; keeps sim time monotonic."""
        self._time_offset_ns = self.time_ns
        mujoco.mj_resetData(self.model, self.data)
        q = panda.HOME_JOINT_POSITIONS if q_arm is None else np.asarray(q_arm, float)
        self.data.qpos[self.arm_qadr] = q
        self.data.ctrl[self.arm_act] = q
        self.data.ctrl[self.gripper_act] = 0.0
        mujoco.mj_forward(self.model, self.data)

    @property
    def time_ns(self) -> int:
        """Monotonic sim time (ns), continuing across resets."""
        return self._time_offset_ns + int(round(self.data.time * 1e9))

    def advance(self, seconds: float) -> None:
        """Integrate physics for ``seconds`` of sim time."""
        n = max(1, int(round(seconds / self.model.opt.timestep)))
        mujoco.mj_step(self.model, self.data, nstep=n)

    @property
    def q_arm(self) -> FloatArray:
        return self.data.qpos[self.arm_qadr].copy()

    @property
    def qd_arm(self) -> FloatArray:
        return self.data.qvel[self.arm_dadr].copy()

    @property
    def gripper_position(self) -> float:
        """Driver-joint angle as a fraction of fully closed: 0 open, 1 closed."""
        return float(np.clip(self.data.qpos[self.gripper_qadr] / GRIPPER_DRIVER_CLOSED, 0.0, 1.0))

    def T_base_flange(self) -> FloatArray:
        return self.site_pose(self.flange_site)

    def site_pose(self, site_id: int) -> FloatArray:
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[site_id].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[site_id]
        return T

    def set_arm_targets(self, q: FloatArray, gripper_position: float) -> None:
        self.data.ctrl[self.arm_act] = q
        self.data.ctrl[self.gripper_act] = 255.0 * float(np.clip(gripper_position, 0.0, 1.0))

    # Cameras -------------------------------------------------------------------------------------

    def T_base_cam(self, camera: str) -> FloatArray:
        """The camera's pose in the base (world) frame, OpenCV convention, at the current state."""
        cam = self.model.camera(camera).id
        T = np.eye(4)
        T[:3, :3] = self.data.cam_xmat[cam].reshape(3, 3)
        T[:3, 3] = self.data.cam_xpos[cam]
        return T @ T_MJCAM_CVCAM

    def intrinsics(self, camera: str, width: int, height: int) -> FloatArray:
        """Pinhole K of a render: square pixels, principal point at the image centre (pixel-centre convention)."""
        fovy = np.deg2rad(self.model.camera(camera).fovy[0])
        f = 0.5 * height / np.tan(0.5 * fovy)
        return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])

    def render(
        self, camera: str, width: int, height: int
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
        """RGB (H, W, 3) uint8 and planar depth (H, W) float32 metres of ``camera`` at the current state.

        One render pass gives both buffers (mujoco.Renderer would draw the scene twice, and on a
        software GL the draw is most of the cost).
        """
        renderer = self._renderer(width, height)
        renderer.update_scene(self.data, camera=camera)
        for flag in (
            mujoco.mjtRndFlag.mjRND_SHADOW,
            mujoco.mjtRndFlag.mjRND_REFLECTION,
            mujoco.mjtRndFlag.mjRND_SKYBOX,
        ):
            renderer.scene.flags[flag] = 0
        gl, ctx, rect = renderer._gl_context, renderer._mjr_context, renderer._rect  # noqa: SLF001 (pinned mujoco)
        if gl is not None:
            gl.make_current()
        mujoco.mjr_render(rect, renderer.scene, ctx)
        rgb = np.empty((height, width, 3), dtype=np.uint8)
        zbuf = np.empty((height, width), dtype=np.float32)
        mujoco.mjr_readPixels(rgb, zbuf, rect, ctx)
        return np.flipud(rgb).copy(), np.flipud(self._metric_depth(zbuf)).copy()

    def _metric_depth(self, zbuf: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Undo the reversed-Z OpenGL projection, as mujoco.Renderer does (float32 constants, float64 maths)."""
        extent = self.model.stat.extent
        znear = np.float32(self.model.vis.map.znear * extent)
        zfar = np.float32(self.model.vis.map.zfar * extent)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c = np.float32(-0.5) * c - np.float32(0.5)
        d = np.float32(-0.5) * d
        return (d / (zbuf.astype(np.float64) + c)).astype(np.float32)

    def render_segmentation(self, camera: str, width: int, height: int) -> npt.NDArray[np.int32]:
        """Per pixel, the id of the geom seen (-1 for none): ground truth for tests and task checks."""
        renderer = self._renderer(width, height)
        renderer.update_scene(self.data, camera=camera)
        renderer.enable_segmentation_rendering()
        try:
            seg = renderer.render()
        finally:
            renderer.disable_segmentation_rendering()
        ids = seg[..., 0].astype(np.int32)
        ids[seg[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
        return ids

    def far_plane(self) -> float:
        """Depth (m) that the renderer reports where nothing was hit."""
        return float(self.model.vis.map.zfar * self.model.stat.extent)

    def close(self) -> None:
        for renderer in self._renderers.values():
            try:
                renderer.close()
            except Exception:  # noqa: BLE001 - at interpreter exit the GL display may already be gone
                pass
        self._renderers.clear()

    def _renderer(self, width: int, height: int) -> mujoco.Renderer:
        key = (int(width), int(height))
        if key not in self._renderers:
            _load_triton_before_software_gl()
            first = not self._renderers
            try:
                self._renderers[key] = mujoco.Renderer(self.model, height=key[1], width=key[0])
            except Exception as exc:  # GLFW/EGL/OSMesa errors have no common base class
                raise CameraError(
                    f"MuJoCo could not open an offscreen GL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
                    f"{exc}. On a machine without a display set MUJOCO_GL=egl (or MUJOCO_GL=osmesa after "
                    "`apt-get install libosmesa6`) before mujoco is first imported."
                ) from exc
            if first:
                # Close before mujoco's own exit hook terminates the EGL display (registered when the first
                # context was made; atexit runs last-registered first), or GL teardown raises in __del__.
                self_ref = weakref.ref(self)
                atexit.register(lambda: (w := self_ref()) is not None and w.close())
        return self._renderers[key]
