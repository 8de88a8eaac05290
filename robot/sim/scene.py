"""Builds the MuJoCo model of the DROID setup with ``MjSpec``.

The Panda + Robotiq 2F-85 come from gym-hil's MJCF (the MuJoCo Menagerie models). Its joint torque motors
become joint position servos with gravity compensation (Polymetis runs a joint impedance controller, and
Franka compensates gravity), a ``flange`` site marks ``panda_link8``, a table's top is the base frame's
z = 0 plane, and two cameras with the ZED 2's and ZED mini's vertical fields of view look at the table.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from robot import panda
from robot.assets import panda_xml_path
from robot.errors import ConfigError
from robot.sim.meshes import use_decimated_visual_meshes

#: Vertical fields of view (deg) of the ZED 2 and the ZED mini at 16:9 (Stereolabs datasheets: 70 and 60).
ZED2_FOVY_DEG = 70.0
ZED_MINI_FOVY_DEG = 60.0

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
ARM_ACTUATORS = tuple(f"actuator{i}" for i in range(1, 8))
GRIPPER_ACTUATOR = "fingers_actuator"
GRIPPER_DRIVER_JOINT = "right_driver_joint"
GRIPPER_DRIVER_CLOSED = 0.8  # rad, the driver joint's upper limit
FLANGE_SITE = "flange"
THIRD_PERSON_CAMERA = "third_person"
WRIST_CAMERA = "wrist"
#: DROID's rig has two exterior ZED 2s: the twin's second one (``SceneConfig.droid_rig``)
EXTERIOR_2_CAMERA = "exterior_2"


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """What goes in the scene.

    Attributes:
        third_person_position: camera centre (m, base frame), front-left of the table.
        third_person_target: the point (m, base frame) the third-person camera looks at.
        third_person_pose: the third-person camera's ``T_base_cam`` as DROID's 6 numbers (xyz in m, extrinsic
            Euler "xyz" in rad, OpenCV camera axes: the calibration file's ``pose``); when given it replaces
            the position and target above (a look-at cannot roll the camera).
        wrist_position_in_flange: wrist camera centre (m) in the flange frame.
        wrist_target_in_flange: the point (m, flange frame) the wrist camera looks at.
        wrist_pose_in_flange: the wrist camera's ``T_flange_cam`` as 6 numbers (as ``third_person_pose``);
            when given it replaces the wrist position and target.
        table_size: table half-extents x, y (m); its top is z = 0.
        table_center: table centre x, y (m).
        table_rgba: table colour.
        ball_position: initial centre (m) of the ball resting on the table.
        ball_radius: (m).
        ball_rgba: ball colour.
        servo_kp: joint position-servo stiffness (N m/rad), joints 1-7.
        max_resolution: largest (width, height) any camera will render at (sizes the offscreen buffer).
        visual_mesh_cell: grid size (m) to which the visual meshes are simplified for faster software
            rendering (4 mm keeps the look and cuts the triangles 3x); None keeps the full meshes. The
            collision meshes and the dynamics are the same either way.
        droid_rig: add DROID's second exterior ZED 2 (camera ``exterior_2``), so that the twin's recorded
            episodes have DROID's three cameras (``parse_trajectory`` needs ``ext1`` and ``ext2``). It is
            recorded, not used: the env, the policy and the viewer see the two cameras they know.
        exterior_2_position, exterior_2_target, exterior_2_pose: where that camera is (as the third-person
            camera's three fields; default: the third-person camera's place mirrored to the right of the
            table, as DROID's two exterior cameras stand on either side).
    """

    third_person_position: tuple[float, float, float] = (1.0, 0.65, 0.65)
    third_person_target: tuple[float, float, float] = (0.4, 0.0, 0.15)
    wrist_position_in_flange: tuple[float, float, float] = (0.085, 0.0, 0.03)
    wrist_target_in_flange: tuple[float, float, float] = (0.0, 0.0, 0.40)
    third_person_pose: tuple[float, float, float, float, float, float] | None = None
    wrist_pose_in_flange: tuple[float, float, float, float, float, float] | None = None
    table_size: tuple[float, float] = (0.6, 0.8)
    table_center: tuple[float, float] = (0.45, 0.0)
    table_rgba: tuple[float, float, float, float] = (0.55, 0.42, 0.30, 1.0)
    ball_position: tuple[float, float] = (0.55, 0.12)
    ball_radius: float = 0.03
    ball_rgba: tuple[float, float, float, float] = (0.9, 0.2, 0.15, 1.0)
    servo_kp: tuple[float, ...] = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
    max_resolution: tuple[int, int] = (1280, 720)
    visual_mesh_cell: float | None = 0.004
    droid_rig: bool = False
    exterior_2_position: tuple[float, float, float] = (1.0, -0.65, 0.65)
    exterior_2_target: tuple[float, float, float] = (0.4, 0.0, 0.15)
    exterior_2_pose: tuple[float, float, float, float, float, float] | None = None

    def __post_init__(self) -> None:
        for name in ("third_person_pose", "wrist_pose_in_flange", "exterior_2_pose"):
            pose = getattr(self, name)
            if pose is not None and (len(pose) != 6 or not np.all(np.isfinite(np.asarray(pose, float)))):
                raise ConfigError(
                    f"scene.{name} must be 6 finite numbers (x y z in m, Euler xyz in rad), got {pose!r}"
                )


def look_at_quat(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """MuJoCo camera orientation (w, x, y, z) at ``eye`` looking at ``target``.

    A MuJoCo camera looks along its -z axis with +y up, so its axes are x = right, y = up, z = backward.
    ``up`` is the world direction that appears up in the image (default +z).
    """
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight along `up`: pick any right
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    R = np.stack([right, cam_up, -forward], axis=1)
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


#: OpenCV camera axes (x right, y down, z forward) from MuJoCo's (x right, y up, z backward)
_R_MJCAM_CVCAM = np.diag([1.0, -1.0, -1.0])


def _camera_pos_quat(
    pose: tuple[float, ...] | None, eye: tuple[float, ...], target: tuple[float, ...], up: np.ndarray
) -> tuple[list[float], list[float]]:
    """MuJoCo camera ``pos`` and ``quat`` (w, x, y, z) from a 6-number OpenCV pose, or from a look-at."""
    if pose is None:
        eye_a = np.asarray(eye, float)
        return eye_a.tolist(), look_at_quat(eye_a, np.asarray(target, float), up=up).tolist()
    p = np.asarray(pose, dtype=np.float64)
    R_mj = Rotation.from_euler("xyz", p[3:]).as_matrix() @ _R_MJCAM_CVCAM
    x, y, z, w = Rotation.from_matrix(R_mj).as_quat()
    return p[:3].tolist(), [w, x, y, z]


def build_spec(config: SceneConfig) -> mujoco.MjSpec:
    """The scene as an editable ``MjSpec`` (tasks add their objects before compiling)."""
    spec = mujoco.MjSpec.from_file(str(panda_xml_path()))
    spec.modelname = "fp3_droid_twin"
    spec.option.timestep = 0.002
    spec.option.noslip_iterations = 5
    # The 2F-85's friction behaviour (Menagerie's gripper model uses these).
    spec.option.impratio = 10
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC

    width, height = config.max_resolution
    spec.visual.global_.offwidth = int(width)
    spec.visual.global_.offheight = int(height)
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    spec.visual.map.znear = 0.01

    if config.visual_mesh_cell is not None:
        use_decimated_visual_meshes(spec, config.visual_mesh_cell)
    _make_servos(spec, config)
    for i in range(1, 8):
        spec.body(f"link{i}").gravcomp = 1.0
    for body in spec.body("base_mount").find_all(mujoco.mjtObj.mjOBJ_BODY):
        body.gravcomp = 1.0
    spec.body("base_mount").gravcomp = 1.0

    link7 = spec.body("link7")
    flange = link7.add_body(name="flange_body", pos=[0, 0, panda.FLANGE_OFFSET])
    flange.add_site(name=FLANGE_SITE, size=[0.005, 0.005, 0.005], group=4)
    pos, quat = _camera_pos_quat(
        config.wrist_pose_in_flange,
        config.wrist_position_in_flange,
        config.wrist_target_in_flange,
        up=np.array([1.0, 0.0, 0.0]),
    )
    flange.add_camera(name=WRIST_CAMERA, pos=pos, quat=quat, fovy=ZED_MINI_FOVY_DEG)
    # Drop gym-hil's own hand cameras; ours stand in for the ZED mini.
    for name in ("handcam_depth", "handcam_rgb"):
        spec.delete(spec.camera(name))

    world = spec.worldbody
    world.add_light(
        name="key", pos=[0.4, -0.6, 2.0], dir=[0, 0.3, -1], diffuse=[0.7, 0.7, 0.7], castshadow=False
    )
    world.add_light(
        name="fill", pos=[1.2, 0.8, 1.5], dir=[-0.6, -0.4, -1], diffuse=[0.35, 0.35, 0.35], castshadow=False
    )
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3, 3, 0.01],
        pos=[0, 0, -0.75],
        rgba=[0.3, 0.32, 0.35, 1],
    )
    tx, ty = config.table_size
    world.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[tx, ty, 0.02],
        pos=[config.table_center[0], config.table_center[1], -0.02],
        rgba=list(config.table_rgba),
        friction=[1.0, 0.005, 0.0001],
    )
    ball = world.add_body(
        name="ball", pos=[config.ball_position[0], config.ball_position[1], config.ball_radius]
    )
    ball.add_freejoint(name="ball")
    ball.add_geom(
        name="ball",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[config.ball_radius, 0, 0],
        mass=0.02,
        rgba=list(config.ball_rgba),
        friction=[1.0, 0.01, 0.001],
        condim=4,
    )
    pos, quat = _camera_pos_quat(
        config.third_person_pose,
        config.third_person_position,
        config.third_person_target,
        up=np.array([0.0, 0.0, 1.0]),
    )
    world.add_camera(name=THIRD_PERSON_CAMERA, pos=pos, quat=quat, fovy=ZED2_FOVY_DEG)
    if config.droid_rig:
        pos, quat = _camera_pos_quat(
            config.exterior_2_pose,
            config.exterior_2_position,
            config.exterior_2_target,
            up=np.array([0.0, 0.0, 1.0]),
        )
        world.add_camera(name=EXTERIOR_2_CAMERA, pos=pos, quat=quat, fovy=ZED2_FOVY_DEG)
    return spec


def _make_servos(spec: mujoco.MjSpec, config: SceneConfig) -> None:
    """Turn gym-hil's 7 torque motors into joint position servos, critically damped, torque-limited."""
    lower, upper = panda.JOINT_LIMITS
    for i, name in enumerate(ARM_ACTUATORS):
        act = spec.actuator(name)
        torque = float(act.ctrlrange[1])
        kp = float(config.servo_kp[i])
        kv = 2.0 * np.sqrt(kp) * 0.9
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.gainprm[0] = kp
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.biasprm[0] = 0.0
        act.biasprm[1] = -kp
        act.biasprm[2] = -kv
        act.ctrlrange = [lower[i], upper[i]]
        act.forcelimited = True
        act.forcerange = [-torque, torque]
