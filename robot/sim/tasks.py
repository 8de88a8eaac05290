"""The FP3 paper's tasks in the twin: objects, randomised placements, success checks, training and unseen scenes.

A :class:`Task` says what a scene holds (table colour and texture, light, distractors, the task's object),
how each episode places things (drawn from an ``np.random.Generator``, so a seed reproduces a trial) and when
the episode succeeded, judged from the simulator's state alone (never from images).

The FP3 protocol (paper, sections 4-5): 10 demos in each of 8 training scenes, each with its own object;
evaluation in those scenes with seen objects ("in-domain") and in unseen scenes with unseen objects ("in the
wild"). Each task here has 8 training scenes and 4 unseen scenes; an unseen scene differs in every axis the
training scenes vary (table colour and texture, light, distractors) and holds an object that no training scene
has (a shape, size or colour outside the training set).

The paper's appendix placements were not available to this project, so the ranges below are our choice and
documented in docs/eval.md: objects anywhere in a 17 x 30 cm patch of the table in front of the robot
(x 0.45-0.62 m, y -0.15-0.15 m in the base frame), yaw uniform, and the task's receptacle or pose drawn per
episode as described in each task.

Each task also says how far an episode got (:class:`PhaseTracker`, for ``fp3 eval``'s phase funnel), again
from the simulator's state alone: the phases :data:`PHASES` (reached, grasped, lifted, over the target,
success) with the thresholds of :class:`Task` and each task's own "over the target".

Frames: the base frame (x forward, y left, z up), the table's top is z = 0; metres and radians.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np

from robot.errors import ConfigError

RGBA = tuple[float, float, float, float]
XY = tuple[float, float]

SHAPES = ("sphere", "lumpy", "ellipsoid", "box", "cylinder", "capsule", "cup")


class TaskError(ConfigError):
    """An unknown task or scene, or a malformed task definition; the message names it."""


@dataclasses.dataclass(frozen=True)
class TaskObject:
    """The object a scene's task is about (the body is always named ``obj``).

    Attributes:
        object_id: recorded with every episode (``object_id``).
        shape: one of :data:`SHAPES`. ``lumpy`` is a crumpled-paper-like ball (a cluster of overlapping
            spheres); ``cup`` is an open cylinder with a bottom (``sides`` wall segments).
        size: the object's radius (m): sphere / lumpy / cylinder / capsule radius, box half-edge, ellipsoid's
            largest semi-axis, the cup's outer radius.
        height: cups only: the cup's height (m).
        rgba: colour.
        mass: kg.
        sides: cups only: how many flat wall segments make the wall (more looks rounder).
    """

    object_id: str
    shape: str
    size: float
    rgba: RGBA
    height: float = 0.0
    mass: float = 0.02
    sides: int = 16

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise TaskError(f"object {self.object_id}: shape must be one of {SHAPES}, got {self.shape!r}")
        if not 0.01 <= self.size <= 0.045:
            raise TaskError(
                f"object {self.object_id}: size {self.size} m is outside [0.01, 0.045] (the 2F-85 opens 85 mm)"
            )
        if self.shape == "cup" and not self.height > 2 * self.size * 0.9:
            raise TaskError(
                f"object {self.object_id}: a cup needs a height above its diameter, got {self.height}"
            )

    @property
    def rest_height(self) -> float:
        """Height (m) of the body origin above the table when it rests in its task's initial pose."""
        if self.shape == "ellipsoid":
            return 0.6 * self.size
        if self.shape in ("cylinder", "capsule", "cup"):
            return self.size  # lying on its side
        return self.size


@dataclasses.dataclass(frozen=True)
class Distractor:
    """A static clutter object on the table (a box or a cylinder), fixed in the scene.

    Attributes:
        shape: ``box`` or ``cylinder``.
        xy: its centre (m, base frame).
        size: half-extents (m): (x, y, z) for a box, (radius, half-height, unused) for a cylinder.
        rgba: colour.
    """

    shape: str
    xy: XY
    size: tuple[float, float, float]
    rgba: RGBA


@dataclasses.dataclass(frozen=True)
class TaskScene:
    """One scene: what the cameras see around the task.

    Attributes:
        scene_id: recorded as DROID's ``scene_id``.
        obj: the task's object in this scene.
        table_rgba: table colour.
        table_texture: ``plain``, ``checker`` or ``grid``.
        table_texture_rgba: the texture's second colour.
        light: key-light intensity (0..1.5).
        distractors: static clutter, kept clear of the placement ranges.
        receptacle_rgba: the task's receptacle colour (the bin), where it has one.
        unseen: an evaluation-only scene (never used for training demos).
    """

    scene_id: str
    obj: TaskObject
    table_rgba: RGBA = (0.55, 0.42, 0.30, 1.0)
    table_texture: str = "plain"
    table_texture_rgba: RGBA = (0.45, 0.33, 0.22, 1.0)
    light: float = 0.7
    distractors: tuple[Distractor, ...] = ()
    receptacle_rgba: RGBA = (0.3, 0.3, 0.35, 1.0)
    unseen: bool = False


# ---------------------------------------------------------------------------------------------- scene building


def _edit_common(spec: mujoco.MjSpec, scene: TaskScene) -> None:
    """Table texture and colour, the lights, the distractors; the default ball is removed."""
    spec.delete(spec.body("ball"))
    table = spec.geom("table")
    if scene.table_texture != "plain":
        kw: dict[str, Any] = {
            "name": "task_table_tex",
            "type": mujoco.mjtTexture.mjTEXTURE_2D,
            "width": 256,
            "height": 256,
        }
        c1, c2 = list(scene.table_rgba[:3]), list(scene.table_texture_rgba[:3])
        if scene.table_texture == "checker":
            kw.update(builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=c1, rgb2=c2)
        else:
            kw.update(
                builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT,
                rgb1=c1,
                rgb2=c1,
                mark=mujoco.mjtMark.mjMARK_EDGE,
                markrgb=c2,
            )
        spec.add_texture(**kw)
        mat = spec.add_material(name="task_table_mat", texrepeat=[6, 6])
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "task_table_tex"
        table.material = "task_table_mat"
        table.rgba = [1.0, 1.0, 1.0, 1.0]
    else:
        table.rgba = list(scene.table_rgba)
    spec.light("key").diffuse = [scene.light] * 3
    spec.light("fill").diffuse = [0.5 * scene.light] * 3
    spec.visual.headlight.ambient = [0.2 + 0.2 * scene.light] * 3
    for i, d in enumerate(scene.distractors):
        sx, sy, sz = d.size
        if d.shape == "box":
            geom_type, size, z = mujoco.mjtGeom.mjGEOM_BOX, [sx, sy, sz], sz
        elif d.shape == "cylinder":
            geom_type, size, z = mujoco.mjtGeom.mjGEOM_CYLINDER, [sx, sy, 0.0], sy
        else:
            raise TaskError(
                f"scene {scene.scene_id}: distractor shape must be box or cylinder, got {d.shape!r}"
            )
        spec.worldbody.add_geom(
            name=f"distractor_{i}", type=geom_type, size=size, pos=[d.xy[0], d.xy[1], z], rgba=list(d.rgba)
        )


def _add_object(spec: mujoco.MjSpec, obj: TaskObject) -> None:
    """The task's free body ``obj`` (origin: the object's centre; a cup's origin is its bottom centre)."""
    body = spec.worldbody.add_body(name="obj", pos=[0.5, 0.0, obj.rest_height])
    body.add_freejoint(name="obj")
    s = obj.size
    G = mujoco.mjtGeom
    # rolling friction: a crumpled paper ball (or a can on its side) does not roll away on a flat table
    common = {"rgba": list(obj.rgba), "friction": [1.0, 0.01, 0.002], "condim": 6}
    if obj.shape == "sphere":
        body.add_geom(name="obj_0", type=G.mjGEOM_SPHERE, size=[s, 0, 0], mass=obj.mass, **common)
    elif obj.shape == "lumpy":
        # a crumpled paper ball: a core and six lobes that stick out unevenly (fixed pattern per size)
        body.add_geom(name="obj_0", type=G.mjGEOM_SPHERE, size=[0.8 * s, 0, 0], mass=0.5 * obj.mass, **common)
        rng = np.random.default_rng(round(s * 1e4))
        dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
        dirs += rng.uniform(-0.35, 0.35, dirs.shape)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        for k, u in enumerate(dirs):
            r = float(rng.uniform(0.4, 0.55) * s)
            body.add_geom(
                name=f"obj_{k + 1}",
                type=G.mjGEOM_SPHERE,
                size=[r, 0, 0],
                pos=((s - r) * u).tolist(),
                mass=0.5 * obj.mass / len(dirs),
                **common,
            )
    elif obj.shape == "ellipsoid":
        body.add_geom(
            name="obj_0", type=G.mjGEOM_ELLIPSOID, size=[s, 0.75 * s, 0.6 * s], mass=obj.mass, **common
        )
    elif obj.shape == "box":
        body.add_geom(name="obj_0", type=G.mjGEOM_BOX, size=[s, s, s], mass=obj.mass, **common)
    elif obj.shape in ("cylinder", "capsule"):
        # lying on its side along the body's x axis
        t = G.mjGEOM_CYLINDER if obj.shape == "cylinder" else G.mjGEOM_CAPSULE
        half = 1.6 * s if obj.shape == "cylinder" else 1.1 * s
        body.add_geom(
            name="obj_0",
            type=t,
            size=[s, half, 0],
            quat=[0.7071068, 0, 0.7071068, 0],
            mass=obj.mass,
            **common,
        )
    elif obj.shape == "cup":
        _add_cup_geoms(body, obj, common)


#: cup wall thickness and bottom thickness (m)
CUP_WALL = 0.004
CUP_BOTTOM = 0.008


def _add_cup_geoms(body: Any, obj: TaskObject, common: dict[str, Any]) -> None:
    """An open cup along the body's +z (bottom at z = 0, opening at z = height), most of its mass in the
    bottom so that it stands stably (a real mug's base is its heaviest part)."""
    G = mujoco.mjtGeom
    R, H, n = obj.size, obj.height, obj.sides
    body.add_geom(
        name="obj_0",
        type=G.mjGEOM_CYLINDER,
        size=[R, CUP_BOTTOM / 2, 0],
        pos=[0, 0, CUP_BOTTOM / 2],
        mass=0.6 * obj.mass,
        **common,
    )
    r_mid = R - CUP_WALL / 2
    half_w = r_mid * np.tan(np.pi / n) + 0.0005  # segments overlap a little so the wall is closed
    hz = (H - CUP_BOTTOM) / 2
    for k in range(n):
        a = 2 * np.pi * k / n
        body.add_geom(
            name=f"obj_{k + 1}",
            type=G.mjGEOM_BOX,
            size=[CUP_WALL / 2, half_w, hz],
            pos=[r_mid * np.cos(a), r_mid * np.sin(a), CUP_BOTTOM + hz],
            quat=[np.cos(a / 2), 0, 0, np.sin(a / 2)],
            mass=0.4 * obj.mass / n,
            **common,
        )


# ---------------------------------------------------------------------------------------------- state helpers


def set_free_pose(twin: Any, joint: str, xyz: Any, quat_wxyz: Any) -> None:
    """Teleport a free joint's body and zero its velocity."""
    adr = twin.model.joint(joint).qposadr[0]
    dof = twin.model.joint(joint).dofadr[0]
    twin.data.qpos[adr : adr + 3] = np.asarray(xyz, float)
    twin.data.qpos[adr + 3 : adr + 7] = np.asarray(quat_wxyz, float)
    twin.data.qvel[dof : dof + 6] = 0.0


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def body_pose(twin: Any, name: str) -> np.ndarray:
    """A body's pose in the base (world) frame, (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = twin.data.body(name).xmat.reshape(3, 3)
    T[:3, 3] = twin.data.body(name).xpos
    return T


def _subtree(model: mujoco.MjModel, root: int) -> set[int]:
    out = {root}
    for b in range(model.nbody):
        p = b
        while p > 0:
            if p == root:
                out.add(b)
                break
            p = int(model.body_parentid[p])
    return out


def gripper_touches(twin: Any, body: str) -> bool:
    """Whether any geom of the gripper (the bodies below ``link7``) is in contact with ``body``."""
    model, data = twin.model, twin.data
    hand = _subtree(model, model.body("link7").id)
    target = model.body(body).id
    for i in range(data.ncon):
        c = data.contact[i]
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        if (b1 == target and b2 in hand) or (b2 == target and b1 in hand):
            return True
    return False


#: the root body of the Robotiq 2F-85 in the twin (its subtree is the gripper: base, fingers, pads)
GRIPPER_ROOT = "base_mount"


def _gripper_bodies(model: mujoco.MjModel) -> set[int]:
    return _subtree(model, model.body(GRIPPER_ROOT).id)


def finger_contacts(twin: Any, body: str) -> tuple[bool, bool]:
    """Whether the left finger and whether the right finger (the bodies ``left_*`` / ``right_*`` of the
    gripper: driver, coupler, spring link, follower, pad) are in contact with ``body``."""
    model, data = twin.model, twin.data
    hand = _gripper_bodies(model)
    left = {b for b in hand if model.body(b).name.startswith("left_")}
    right = {b for b in hand if model.body(b).name.startswith("right_")}
    return _finger_contacts(model, data, model.body(body).id, left, right)


def _finger_contacts(
    model: mujoco.MjModel, data: mujoco.MjData, target: int, left: set[int], right: set[int]
) -> tuple[bool, bool]:
    touch_left = touch_right = False
    for i in range(data.ncon):
        c = data.contact[i]
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        other = b2 if b1 == target else b1 if b2 == target else -1
        touch_left |= other in left
        touch_right |= other in right
    return touch_left, touch_right


def _collision_geoms(model: mujoco.MjModel, bodies: set[int]) -> list[int]:
    return [
        g
        for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) in bodies and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]


def gripper_distance(twin: Any, body: str = "obj", *, max_distance: float = 1.0) -> float:
    """The closest distance (m) between the gripper's collision geoms and ``body``'s (0 when they touch;
    ``max_distance`` when farther)."""
    model = twin.model
    return _closest(
        model,
        twin.data,
        _collision_geoms(model, _gripper_bodies(model)),
        _collision_geoms(model, {model.body(body).id}),
        max_distance,
    )


def _closest(
    model: mujoco.MjModel, data: mujoco.MjData, geoms_a: list[int], geoms_b: list[int], max_distance: float
) -> float:
    best = max_distance
    for a in geoms_a:
        for b in geoms_b:
            best = min(best, float(mujoco.mj_geomDistance(model, data, a, b, max_distance, None)))
    return max(best, 0.0)


def settle(twin: Any, seconds: float = 0.3) -> None:
    mujoco.mj_forward(twin.model, twin.data)
    twin.world.advance(seconds)


# ---------------------------------------------------------------------------------------------- tasks


@dataclasses.dataclass(frozen=True)
class Task:
    """A task: its instruction, scenes, placement and success check.

    Attributes:
        name: the task id (``clean_table``, ``stand_up_cup``).
        instruction: the language instruction.
        train_scenes: the 8 training scenes (demos and in-domain evaluation).
        unseen_scenes: the 4 evaluation-only scenes with unseen objects.
        max_seconds: an episode (demo or trial) longer than this is a failure.
        object_xy_min, object_xy_max: the object's centre is drawn uniformly in this box (m, base frame).
        reach_distance: the phase "reached" (:class:`PhaseTracker`): some collision geom of the gripper came
            this close (m) to the object. 2.5 cm: the expert's open jaws, centred on an object, leave at most
            2.3 cm on each side (the capsule of ``clean_table_train_07``, grasped across its 3.6 cm).
        grasp_closure: the phase "grasped": both fingers touch the object with the fingers closed at least
            this far (the true driver joint, 0 open, 1 closed; a finger pressing on the object with open jaws
            is no grasp). The expert's closed grasps read 0.35-0.6.
        lift_height: the phase "lifted": grasped, with the object's centre this far (m) above its height at
            the episode's start.
    """

    name: str
    instruction: str
    train_scenes: tuple[TaskScene, ...]
    unseen_scenes: tuple[TaskScene, ...]
    max_seconds: float = 30.0
    object_xy_min: XY = (0.45, -0.15)
    object_xy_max: XY = (0.62, 0.15)
    reach_distance: float = 0.025
    grasp_closure: float = 0.1
    lift_height: float = 0.03

    def scene(self, scene_id: str) -> TaskScene:
        for s in (*self.train_scenes, *self.unseen_scenes):
            if s.scene_id == scene_id:
                return s
        known = [s.scene_id for s in (*self.train_scenes, *self.unseen_scenes)]
        raise TaskError(f"task {self.name}: no scene {scene_id!r}; known: {known}")

    def edit_spec(self, scene: TaskScene) -> Callable[[mujoco.MjSpec], None]:
        """The ``Twin(edit_spec=...)`` hook that builds this scene."""

        def edit(spec: mujoco.MjSpec) -> None:
            _edit_common(spec, scene)
            _add_object(spec, scene.obj)
            self._edit_task(spec, scene)

        return edit

    def make_twin(self, scene: TaskScene, config: Any = None) -> Any:
        """A :class:`robot.sim.Twin` of this scene (``config``: a ``TwinConfig``, default 320 x 180)."""
        from robot.sim import Twin, TwinConfig

        twin = Twin(config or TwinConfig(), edit_spec=self.edit_spec(scene))
        # what the scene holds, for privileged agents (the scripted experts) and the evaluation records
        twin.task_scene = scene
        twin.task_object = scene.obj
        return twin

    def place(self, twin: Any, scene: TaskScene, rng: np.random.Generator) -> dict[str, Any]:
        """Home the arm (teleport), draw the episode's placement, let it settle; returns what was drawn."""
        raise NotImplementedError

    def success(self, twin: Any) -> bool:
        """Whether the task is achieved in the twin's current state."""
        raise NotImplementedError

    def over_target(self, twin: Any) -> bool:
        """The task's phase "over the target" in the twin's current state (the phase before success)."""
        raise NotImplementedError

    def phase_tracker(self, twin: Any) -> PhaseTracker:
        """A :class:`PhaseTracker` of the episode that starts now (call it after :meth:`place`)."""
        return PhaseTracker(self, twin)

    def _edit_task(self, spec: mujoco.MjSpec, scene: TaskScene) -> None:
        pass


# Clean table ------------------------------------------------------------------------------------

#: the bin: inner half-extents x, y (m), wall height (m), wall and bottom thickness (m)
BIN_INNER = (0.075, 0.075)
BIN_HEIGHT = 0.07
BIN_WALL = 0.006


@dataclasses.dataclass(frozen=True)
class CleanTable(Task):
    """Pick the crumpled paper (or the scene's trash object) from the table and drop it into the bin.

    Placement per episode: the object uniformly in ``object_xy_min..max`` with a uniform yaw; the bin (fixed,
    not pushable: a real bin is heavy compared with a paper ball) uniformly in ``bin_xy_min..max``, which lies
    to the robot's right of the object patch, at least ``min_separation`` from the object.

    Success: the object's centre is inside the bin's inner walls and below their top, and the gripper does
    not touch it (it was dropped, not held there).

    Over the target (the phase before success): the object's centre is above the bin's opening, inside its
    inner walls in x and y and at least as high as the rim.
    """

    bin_xy_min: XY = (0.42, -0.36)
    bin_xy_max: XY = (0.62, -0.26)
    min_separation: float = 0.16

    def _edit_task(self, spec: mujoco.MjSpec, scene: TaskScene) -> None:
        hx, hy = BIN_INNER
        w, h = BIN_WALL, BIN_HEIGHT
        body = spec.worldbody.add_body(name="bin", pos=[0.5, -0.3, 0.0])
        rgba = list(scene.receptacle_rgba)
        parts = [
            # a thick bottom, sunk into the table: a thin one lets a falling object tunnel through it
            ("bottom", [hx + w, hy + w, 0.01], [0, 0, w - 0.01]),
            ("px", [w / 2, hy + w, h / 2], [hx + w / 2, 0, h / 2]),
            ("nx", [w / 2, hy + w, h / 2], [-hx - w / 2, 0, h / 2]),
            ("py", [hx, w / 2, h / 2], [0, hy + w / 2, h / 2]),
            ("ny", [hx, w / 2, h / 2], [0, -hy - w / 2, h / 2]),
        ]
        for name, size, pos in parts:
            body.add_geom(
                name=f"bin_{name}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=size,
                pos=pos,
                rgba=rgba,
                friction=[1.0, 0.005, 0.0001],
            )

    def place(self, twin: Any, scene: TaskScene, rng: np.random.Generator) -> dict[str, Any]:
        twin.reset()
        obj_xy = rng.uniform(self.object_xy_min, self.object_xy_max)
        yaw = float(rng.uniform(-np.pi, np.pi))
        for _ in range(200):
            bin_xy = rng.uniform(self.bin_xy_min, self.bin_xy_max)
            if np.linalg.norm(bin_xy - obj_xy) >= self.min_separation:
                break
        bin_id = twin.model.body("bin").id
        twin.model.body_pos[bin_id] = [bin_xy[0], bin_xy[1], 0.0]
        set_free_pose(twin, "obj", [obj_xy[0], obj_xy[1], scene.obj.rest_height + 0.002], yaw_quat(yaw))
        settle(twin)
        return {
            "object_xy": [float(v) for v in obj_xy],
            "object_yaw": yaw,
            "bin_xy": [float(v) for v in bin_xy],
        }

    def success(self, twin: Any) -> bool:
        return object_in_bin(twin) and not gripper_touches(twin, "obj")

    def over_target(self, twin: Any) -> bool:
        return object_over_bin(twin)


def object_in_bin(twin: Any) -> bool:
    """Whether the ``obj`` centre is inside the ``bin``'s inner walls, above its bottom and below its rim."""
    T_bin = body_pose(twin, "bin")
    p = T_bin[:3, :3].T @ (twin.data.body("obj").xpos - T_bin[:3, 3])
    hx, hy = BIN_INNER
    return bool(abs(p[0]) < hx and abs(p[1]) < hy and BIN_WALL <= p[2] < BIN_HEIGHT)


def object_over_bin(twin: Any) -> bool:
    """Whether the ``obj`` centre is above the ``bin``'s opening: inside its inner walls, at or above its rim."""
    T_bin = body_pose(twin, "bin")
    p = T_bin[:3, :3].T @ (twin.data.body("obj").xpos - T_bin[:3, 3])
    hx, hy = BIN_INNER
    return bool(abs(p[0]) < hx and abs(p[1]) < hy and p[2] >= BIN_HEIGHT)


# Stand up cup -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StandUpCup(Task):
    """Stand up a cup that lies on its side.

    Placement per episode: the cup lies on its side, its bottom centre uniformly in ``object_xy_min..max``,
    its axis (bottom to opening) at a yaw drawn uniformly from ``yaw_min..yaw_max`` (the opening faces the
    robot's left, give or take 40 degrees, so the arm can reach the rim from above).

    Success: the cup stands on its bottom (its axis within ``upright_tolerance`` of vertical, its bottom
    within 1 cm of the table) and the gripper does not touch it.

    Over the target (the phase before success): the cup is turned upright, its axis within
    ``upright_tolerance`` of vertical, at any height (in the hand, or set down but still held).
    """

    yaw_min: float = np.pi / 2 - 0.7
    yaw_max: float = np.pi / 2 + 0.7
    upright_tolerance: float = np.deg2rad(15.0)

    def place(self, twin: Any, scene: TaskScene, rng: np.random.Generator) -> dict[str, Any]:
        twin.reset()
        xy = rng.uniform(self.object_xy_min, self.object_xy_max)
        yaw = float(rng.uniform(self.yaw_min, self.yaw_max))
        set_free_pose(twin, "obj", [xy[0], xy[1], scene.obj.size + 0.002], lying_cup_quat(yaw))
        settle(twin, 0.5)
        return {"object_xy": [float(v) for v in xy], "object_yaw": yaw}

    def success(self, twin: Any) -> bool:
        return cup_upright(twin, self.upright_tolerance) and not gripper_touches(twin, "obj")

    def over_target(self, twin: Any) -> bool:
        return bool(body_pose(twin, "obj")[2, 2] > np.cos(self.upright_tolerance))


def lying_cup_quat(yaw: float) -> np.ndarray:
    """The cup's orientation (w, x, y, z) lying on its side with its axis (+z of the cup) along ``yaw``."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("z", yaw) * Rotation.from_euler("y", np.pi / 2)
    x, y, z, w = R.as_quat()
    return np.array([w, x, y, z])


def cup_upright(twin: Any, tolerance: float = np.deg2rad(15.0)) -> bool:
    """Whether ``obj`` (a cup) stands on its bottom: axis within ``tolerance`` of +z, bottom on the table."""
    T = body_pose(twin, "obj")
    return bool(T[2, 2] > np.cos(tolerance) and T[2, 3] < 0.01)


# ---------------------------------------------------------------------------------------------- phases

#: how far an episode got, in order; a trial's furthest phase is the last of these it reached, or
#: :data:`NO_PHASE`
PHASES = ("reached", "grasped", "lifted", "over_target", "success")
NO_PHASE = "none"


def phase_rank(phase: str) -> int:
    """0 for :data:`NO_PHASE`, 1 for ``reached`` ... 5 for ``success``; -1 for anything else (not recorded)."""
    if phase == NO_PHASE:
        return 0
    return PHASES.index(phase) + 1 if phase in PHASES else -1


class PhaseTracker:
    """Follows one episode tick by tick from the twin's ground truth (never from images): the closest
    gripper-object distance and the furthest phase of :data:`PHASES`.

    The phases, in order (thresholds: the task's attributes, documented in :class:`Task`):

    - ``reached``: some collision geom of the gripper came within ``task.reach_distance`` of the object;
    - ``grasped``: both fingers touch the object and the fingers are closed at least ``task.grasp_closure``;
    - ``lifted``: grasped, with the object's centre ``task.lift_height`` above its height at the start;
    - ``over_target``: the task's :meth:`Task.over_target` (``clean_table``: the object above the bin's
      opening; ``stand_up_cup``: the cup turned upright);
    - ``success``: the trial succeeded (the caller's verdict: the success check held long enough).

    A phase counts only once the one before it has been reached (on an earlier tick or the same one): a ball
    knocked over the bin without being lifted is not "over the target". A success is always the furthest
    phase, whatever came before (a ball pushed into the bin succeeded).

    Args:
        task: the episode's task.
        twin: its twin, placed (the object's start height is read now).
    """

    def __init__(self, task: Task, twin: Any) -> None:
        model, data = twin.model, twin.data
        self.task = task
        self.twin = twin
        hand = _gripper_bodies(model)
        self._obj = model.body("obj").id
        self._left = {b for b in hand if model.body(b).name.startswith("left_")}
        self._right = {b for b in hand if model.body(b).name.startswith("right_")}
        self._hand_geoms = _collision_geoms(model, hand)
        self._obj_geoms = _collision_geoms(model, {self._obj})
        self.start_z = float(data.body("obj").xpos[2])
        #: the closest gripper-object distance so far (m); inf before the first update
        self.closest = math.inf
        #: the phases reached so far (0: none; at most 4, since success is the caller's verdict)
        self.level = 0
        #: the tick (the count of updates before it, from 0) each reached phase was first reached
        self.first_tick: dict[str, int] = {}
        self._ticks = 0

    def update(self) -> None:
        """Read the twin's current state (call once per control tick)."""
        model, data, task = self.twin.model, self.twin.data, self.task
        distance = _closest(model, data, self._hand_geoms, self._obj_geoms, 1.0)
        self.closest = min(self.closest, distance)
        left, right = _finger_contacts(model, data, self._obj, self._left, self._right)
        grasped = left and right and self.twin.world.gripper_position >= task.grasp_closure
        checks = (
            lambda: distance <= task.reach_distance,
            lambda: grasped,
            lambda: grasped and float(data.body("obj").xpos[2]) - self.start_z >= task.lift_height,
            lambda: task.over_target(self.twin),
        )
        while self.level < len(checks) and checks[self.level]():
            self.first_tick[PHASES[self.level]] = self._ticks
            self.level += 1
        self._ticks += 1

    def furthest(self, success: bool) -> str:
        """The furthest phase: ``success`` when the trial succeeded, else the last phase reached (or
        :data:`NO_PHASE`)."""
        if success:
            return PHASES[-1]
        return PHASES[self.level - 1] if self.level else NO_PHASE


# ---------------------------------------------------------------------------------------------- the scenes

_TABLES: tuple[tuple[RGBA, str, RGBA, float], ...] = (
    ((0.55, 0.42, 0.30, 1), "plain", (0.45, 0.33, 0.22, 1), 0.7),
    ((0.85, 0.85, 0.82, 1), "checker", (0.55, 0.55, 0.55, 1), 0.9),
    ((0.25, 0.35, 0.30, 1), "plain", (0.2, 0.3, 0.25, 1), 0.5),
    ((0.70, 0.55, 0.40, 1), "grid", (0.30, 0.20, 0.12, 1), 1.1),
    ((0.15, 0.15, 0.18, 1), "plain", (0.1, 0.1, 0.1, 1), 0.8),
    ((0.90, 0.75, 0.55, 1), "checker", (0.80, 0.50, 0.30, 1), 0.6),
    ((0.50, 0.50, 0.55, 1), "grid", (0.80, 0.80, 0.85, 1), 1.3),
    ((0.35, 0.22, 0.15, 1), "plain", (0.3, 0.2, 0.1, 1), 0.75),
)
#: unseen tables: colours, textures and light levels none of the training scenes has
_UNSEEN_TABLES: tuple[tuple[RGBA, str, RGBA, float], ...] = (
    ((0.20, 0.30, 0.60, 1), "checker", (0.85, 0.85, 0.90, 1), 1.0),
    ((0.75, 0.20, 0.20, 1), "plain", (0.6, 0.1, 0.1, 1), 0.55),
    ((0.95, 0.95, 0.95, 1), "grid", (0.10, 0.50, 0.20, 1), 1.4),
    ((0.40, 0.60, 0.30, 1), "checker", (0.25, 0.45, 0.20, 1), 0.65),
)


def _distractors(k: int, unseen: bool) -> tuple[Distractor, ...]:
    """Static clutter behind and to the left of the work area, out of the arm's path (x >= 0.7 or y >= 0.34)."""
    palette = [
        (0.2, 0.6, 0.9, 1),
        (0.9, 0.6, 0.2, 1),
        (0.6, 0.9, 0.4, 1),
        (0.8, 0.3, 0.8, 1),
        (0.95, 0.9, 0.3, 1),
    ]
    spots = [(0.78, 0.18), (0.76, -0.05), (0.45, 0.40), (0.70, 0.38), (0.80, -0.28)]
    rng = np.random.default_rng(100 + k + (50 if unseen else 0))
    n = 1 + k % 3 if not unseen else 2 + k % 2
    chosen = rng.choice(len(spots), size=n, replace=False)
    out = []
    for j in chosen:
        c = palette[int(rng.integers(len(palette)))]
        if rng.random() < 0.5:
            out.append(
                Distractor(
                    "box",
                    spots[j],
                    (
                        float(rng.uniform(0.02, 0.04)),
                        float(rng.uniform(0.02, 0.04)),
                        float(rng.uniform(0.02, 0.06)),
                    ),
                    c,
                )
            )
        else:
            out.append(
                Distractor(
                    "cylinder",
                    spots[j],
                    (float(rng.uniform(0.02, 0.03)), float(rng.uniform(0.03, 0.07)), 0.0),
                    c,
                )
            )
    return tuple(out)


def _scenes(
    prefix: str, objects: list[TaskObject], tables: tuple, unseen: bool, bins: list[RGBA]
) -> tuple[TaskScene, ...]:
    return tuple(
        TaskScene(
            scene_id=f"{prefix}_{i + 1:02d}",
            obj=obj,
            table_rgba=tables[i][0],
            table_texture=tables[i][1],
            table_texture_rgba=tables[i][2],
            light=tables[i][3],
            distractors=_distractors(i, unseen),
            receptacle_rgba=bins[i % len(bins)],
            unseen=unseen,
        )
        for i, obj in enumerate(objects)
    )


_BINS = [(0.3, 0.3, 0.35, 1), (0.2, 0.5, 0.3, 1), (0.6, 0.6, 0.65, 1), (0.15, 0.25, 0.5, 1)]
_UNSEEN_BINS = [(0.85, 0.85, 0.3, 1), (0.1, 0.1, 0.1, 1), (0.7, 0.35, 0.1, 1), (0.5, 0.2, 0.6, 1)]

CLEAN_TABLE_TRAIN_OBJECTS = [
    TaskObject("white_paper_ball", "lumpy", 0.028, (0.95, 0.95, 0.92, 1)),
    TaskObject("yellow_paper_ball", "lumpy", 0.024, (0.95, 0.85, 0.35, 1)),
    TaskObject("red_ball", "sphere", 0.03, (0.9, 0.2, 0.15, 1)),
    TaskObject("blue_cube", "box", 0.022, (0.15, 0.45, 0.9, 1)),
    TaskObject("green_ellipsoid", "ellipsoid", 0.032, (0.2, 0.75, 0.3, 1)),
    TaskObject("pink_paper_ball", "lumpy", 0.032, (0.95, 0.55, 0.7, 1)),
    TaskObject("orange_capsule", "capsule", 0.018, (0.95, 0.5, 0.1, 1)),
    TaskObject("grey_cylinder", "cylinder", 0.02, (0.6, 0.6, 0.62, 1)),
]
#: unseen: shapes, sizes and colours outside the training set
CLEAN_TABLE_UNSEEN_OBJECTS = [
    TaskObject("brown_paper_ball", "lumpy", 0.036, (0.55, 0.38, 0.22, 1)),
    TaskObject("cyan_small_ball", "sphere", 0.02, (0.2, 0.85, 0.85, 1)),
    TaskObject("purple_cube", "box", 0.027, (0.55, 0.2, 0.7, 1)),
    TaskObject("black_can", "cylinder", 0.026, (0.12, 0.12, 0.12, 1)),
]

STAND_UP_CUP_TRAIN_OBJECTS = [
    TaskObject("white_cup", "cup", 0.035, (0.95, 0.95, 0.95, 1), height=0.10, mass=0.08),
    TaskObject("red_cup", "cup", 0.033, (0.85, 0.2, 0.2, 1), height=0.09, mass=0.08),
    TaskObject("blue_cup", "cup", 0.036, (0.2, 0.4, 0.85, 1), height=0.11, mass=0.09),
    TaskObject("green_cup", "cup", 0.034, (0.3, 0.7, 0.3, 1), height=0.095, mass=0.08),
    TaskObject("yellow_cup", "cup", 0.036, (0.95, 0.85, 0.2, 1), height=0.10, mass=0.08, sides=12),
    TaskObject("orange_cup", "cup", 0.032, (0.95, 0.55, 0.15, 1), height=0.085, mass=0.07),
    TaskObject("grey_cup", "cup", 0.036, (0.55, 0.55, 0.6, 1), height=0.105, mass=0.09, sides=12),
    TaskObject("pink_cup", "cup", 0.035, (0.95, 0.6, 0.75, 1), height=0.12, mass=0.09),
]
STAND_UP_CUP_UNSEEN_OBJECTS = [
    TaskObject("black_cup", "cup", 0.034, (0.1, 0.1, 0.12, 1), height=0.10, mass=0.08),
    TaskObject("teal_wide_cup", "cup", 0.0365, (0.1, 0.6, 0.6, 1), height=0.095, mass=0.09),
    TaskObject("purple_tall_cup", "cup", 0.033, (0.55, 0.25, 0.7, 1), height=0.125, mass=0.09),
    TaskObject("brown_octagonal_cup", "cup", 0.035, (0.5, 0.33, 0.2, 1), height=0.10, mass=0.08, sides=8),
]


CLEAN_TABLE = CleanTable(
    name="clean_table",
    instruction="put the paper ball into the bin",
    train_scenes=_scenes("clean_table_train", CLEAN_TABLE_TRAIN_OBJECTS, _TABLES, False, _BINS),
    unseen_scenes=_scenes(
        "clean_table_unseen", CLEAN_TABLE_UNSEEN_OBJECTS, _UNSEEN_TABLES, True, _UNSEEN_BINS
    ),
)
STAND_UP_CUP = StandUpCup(
    name="stand_up_cup",
    instruction="stand up the cup",
    train_scenes=_scenes("stand_up_cup_train", STAND_UP_CUP_TRAIN_OBJECTS, _TABLES, False, _BINS),
    unseen_scenes=_scenes(
        "stand_up_cup_unseen", STAND_UP_CUP_UNSEEN_OBJECTS, _UNSEEN_TABLES, True, _UNSEEN_BINS
    ),
)

TASKS: dict[str, Task] = {t.name: t for t in (CLEAN_TABLE, STAND_UP_CUP)}


def get_task(name: str) -> Task:
    """The task called ``name``; an unknown name is a :class:`TaskError` listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise TaskError(f"unknown task {name!r}; known tasks: {sorted(TASKS)}") from None
