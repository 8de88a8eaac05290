"""Scripted experts for the twin's tasks (:mod:`robot.sim.tasks`): privileged operators that read the object's
true pose once per episode, plan flange waypoints, and then drive the robot tick by tick through the same
contract as a teleoperator (``act(observation) -> Action``, the safety layer, the raw-episode writer).

They end the demo themselves, labelled by the task's success check on the simulator state, so
``CollectionSession`` records them exactly as it records a Quest 2 operator. :class:`ExpertChunkPolicy` wraps
the same plan as a chunk policy for ``fp3.runner`` (to check the evaluation harness end to end).

Frames: base frame, metres, radians; flange poses ``T_base_flange``; the gripper 0 open, 1 closed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from robot.errors import ConfigError
from robot.geometry import FloatArray, invert_pose, make_pose
from robot.types import Action, Observation
from teleop.scripted import Waypoint, _interpolate

#: flange orientation pointing the gripper straight down (the twin's home orientation)
R_DOWN = np.diag([1.0, -1.0, -1.0])


def waypoint_action(waypoints: Sequence[Waypoint], start: FloatArray, tick: int, control_hz: float) -> Action:
    """The action of a waypoint path at ``tick`` (0 = the first tick), as ``teleop.scripted.WaypointAgent``
    computes it (eased straight lines and slerps from ``start``), but as a pure function of the tick."""
    previous = start
    for w in waypoints:
        move, hold = round(w.duration * control_hz), round(w.hold * control_hz)
        if tick < move + hold:
            s = min(1.0, (tick + 1) / move) if move else 1.0
            s = 0.5 - 0.5 * np.cos(np.pi * s)
            return Action(
                T_base_flange=_interpolate(previous, w.T_base_flange, s), gripper_position=w.gripper_position
            )
        tick -= move + hold
        previous = w.T_base_flange
    last = waypoints[-1]
    return Action(T_base_flange=last.T_base_flange.copy(), gripper_position=last.gripper_position)


def path_ticks(waypoints: Sequence[Waypoint], control_hz: float) -> int:
    return sum(round(w.duration * control_hz) + round(w.hold * control_hz) for w in waypoints)


@dataclasses.dataclass(frozen=True)
class Hand:
    """The gripper's geometry in the flange frame, read from the twin at home.

    Attributes:
        T_flange_pinch: (4, 4) the point between the fingertips (site ``pinch``) in the flange frame.
        closing_axis: (3,) unit vector (flange frame) along which the fingers close.
    """

    T_flange_pinch: FloatArray
    closing_axis: FloatArray

    @classmethod
    def of(cls, twin: Any) -> Hand:
        w = twin.world
        T_base_flange = w.T_base_flange()
        T_flange_pinch = invert_pose(T_base_flange) @ w.site_pose(twin.model.site("pinch").id)
        R = T_base_flange[:3, :3]
        d = twin.data.geom("left_pad1").xpos - twin.data.geom("right_pad1").xpos
        axis = R.T @ d
        axis[2] = 0.0  # the pads sit symmetric about the approach axis; keep the horizontal part
        return cls(T_flange_pinch, axis / np.linalg.norm(axis))

    def flange_for(self, R_base_flange: FloatArray, pinch: FloatArray) -> FloatArray:
        """The flange pose that puts the pinch point at ``pinch`` with orientation ``R_base_flange``."""
        return make_pose(R_base_flange, np.asarray(pinch, float) - R_base_flange @ self.T_flange_pinch[:3, 3])

    def down_closing_along(self, direction: FloatArray) -> FloatArray:
        """A pointing-down flange orientation whose closing axis is along ``direction`` (either sign, the one
        nearer the home yaw, to stay clear of the wrist's joint limit)."""
        c = R_DOWN @ self.closing_axis
        target = float(np.arctan2(direction[1], direction[0]))
        yaw = target - float(np.arctan2(c[1], c[0]))
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2  # the closing axis is symmetric under a half turn
        return Rotation.from_euler("z", yaw).as_matrix() @ R_DOWN


class TaskExpert:
    """A scripted operator for one task in one twin (or the twin a backend holds now).

    Args:
        task: the task (``robot.sim.tasks.Task``).
        twin: the twin, or a callable returning the current one (a collection backend rebuilds it per scene).
        rng: jitters the plan a little per episode (approach height, timing), as operators vary.
        speed: scales the motion (2 = twice as fast).
    """

    def __init__(
        self, task: Any, twin: Any, rng: np.random.Generator | None = None, *, speed: float = 1.0
    ) -> None:
        if not (np.isfinite(speed) and speed > 0):
            raise ConfigError(f"--scripted-speed must be a positive number (2 = twice as fast), got {speed}")
        self.task = task
        self._twin = twin
        self.rng = rng or np.random.default_rng(0)
        self.speed = speed
        self.waypoints: list[Waypoint] = []
        self._start: FloatArray | None = None
        self._tick = 0
        self._end: bool | None = None
        self.phase = ""

    @property
    def twin(self) -> Any:
        return self._twin() if callable(self._twin) else self._twin

    def reset(self) -> None:
        self.waypoints = []
        self._start = None
        self._tick = 0
        self._end = None
        self.phase = ""

    def plan(self) -> list[Waypoint]:
        """The episode's waypoints from the twin's current (true) state."""
        raise NotImplementedError

    @property
    def total_ticks(self) -> int:
        return path_ticks(self.waypoints, self.twin.config.control_hz)

    @property
    def done(self) -> bool:
        return self._start is not None and self._tick >= self.total_ticks

    def act(self, observation: Observation) -> Action:
        if self._start is None:
            self.waypoints = self.plan()
            self._start = observation.robot.T_base_flange.copy()
        hz = self.twin.config.control_hz
        action = waypoint_action(self.waypoints, self._start, self._tick, hz)
        self.phase = _phase(self.waypoints, self._tick, hz)
        self._tick += 1
        if self.done and self._end is None:
            self._end = bool(self.task.success(self.twin))
        return action

    def episode_end(self) -> bool | None:
        """True / False once the path is done (the task's success check); None before."""
        return self._end

    @property
    def movement_enabled(self) -> bool:
        return True

    @property
    def status_message(self) -> str:
        return self.phase


def _phase(waypoints: Sequence[Waypoint], tick: int, hz: float) -> str:
    for w in waypoints:
        n = round(w.duration * hz) + round(w.hold * hz)
        if tick < n:
            return w.label
        tick -= n
    return waypoints[-1].label if waypoints else ""


class CleanTableExpert(TaskExpert):
    """Top-down grasp of the object at its centre, lift over the bin, open, retreat.

    The closing axis goes across the object's narrow side: a box's faces, a cylinder's or capsule's
    diameter, an ellipsoid's middle axis; any direction for balls.
    """

    def plan(self) -> list[Waypoint]:
        from robot.sim.tasks import BIN_HEIGHT, body_pose

        twin = self.twin
        hand = Hand.of(twin) if not hasattr(self, "_hand") else self._hand
        self._hand = hand
        T_obj = body_pose(twin, "obj")
        p = T_obj[:3, 3].copy()
        shape = self.task_scene_shape()
        bx, by = T_obj[:3, 0], T_obj[:3, 1]
        if shape in ("cylinder", "capsule", "ellipsoid"):
            across = by  # the long axis is the body's x
        elif shape == "box":
            # a cube's top face is either body axis; take the one nearer the home closing direction
            c = R_DOWN @ hand.closing_axis
            across = bx if abs(bx[:2] @ c[:2]) >= abs(by[:2] @ c[:2]) else by
        else:
            across = R_DOWN @ hand.closing_axis
        R = hand.down_closing_along(across)
        grasp = np.array([p[0], p[1], max(p[2] - 0.003, 0.012)])
        T_bin = body_pose(twin, "bin")
        k = 1.0 / self.speed
        above = 0.10 + float(self.rng.uniform(0.0, 0.04))
        carry_z = BIN_HEIGHT + 0.10
        over_bin = np.array([T_bin[0, 3], T_bin[1, 3], carry_z])
        drop = np.array([T_bin[0, 3], T_bin[1, 3], BIN_HEIGHT + 0.045])
        return [
            Waypoint(hand.flange_for(R, grasp + [0, 0, above]), 0.0, 1.5 * k, label="approach"),
            Waypoint(hand.flange_for(R, grasp), 0.0, 1.0 * k, hold=0.2, label="descend"),
            Waypoint(hand.flange_for(R, grasp), 1.0, 0.1, hold=0.7, label="close"),
            Waypoint(hand.flange_for(R, [grasp[0], grasp[1], carry_z]), 1.0, 1.0 * k, hold=0.1, label="lift"),
            Waypoint(hand.flange_for(R, over_bin), 1.0, 1.5 * k, label="carry"),
            Waypoint(hand.flange_for(R, drop), 1.0, 0.5 * k, hold=0.1, label="lower"),
            Waypoint(hand.flange_for(R, drop), 0.0, 0.1, hold=0.7, label="drop"),
            Waypoint(hand.flange_for(R, over_bin + [0, 0, 0.08]), 0.0, 0.7 * k, hold=0.3, label="retreat"),
        ]

    def task_scene_shape(self) -> str:
        obj = getattr(self.twin, "task_object", None)
        if obj is not None:
            return "sphere" if obj.shape == "lumpy" else str(obj.shape)
        # the shape from the model: the object's first geom type (lumpy balls are spheres)
        import mujoco

        g = self.twin.model.geom("obj_0")
        t = int(g.type[0]) if hasattr(g.type, "__len__") else int(g.type)
        return {
            int(mujoco.mjtGeom.mjGEOM_BOX): "box",
            int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
            int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
            int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
        }.get(t, "sphere")


class StandUpCupExpert(TaskExpert):
    """Grasp the lying cup across its body just below the opening, lift, turn it upright about the closing
    axis (opening up), lower it until its bottom is close to the table, open, pull out sideways, rise.

    The safety workspace keeps the flange 12 cm above the table, and with the gripper horizontal the pinch
    point is at the flange's height, so the cup is let go with its bottom a few centimetres above the table;
    its weighted bottom lands it upright.
    """

    #: grasp this far (m) below the rim
    rim_offset = 0.025
    #: the lowest flange height (m) the plan uses (the safety workspace floor is 0.12)
    min_flange_z = 0.13

    def plan(self) -> list[Waypoint]:
        from robot.sim.tasks import body_pose

        twin = self.twin
        hand = Hand.of(twin)
        T_cup = body_pose(twin, "obj")
        a = T_cup[:3, 2].copy()  # bottom -> opening
        a[2] = 0.0
        a /= np.linalg.norm(a)
        z = np.array([0.0, 0.0, 1.0])
        v = np.cross(a, z)  # turning +90 degrees about v takes a to +z
        obj = self._object()
        R_grasp = hand.down_closing_along(v)
        along = obj.height - self.rim_offset
        grasp = T_cup[:3, 3] + along * a
        grasp[2] = obj.size - 0.002
        lift_z = 0.24
        R_up = Rotation.from_rotvec(np.pi / 2 * v).as_matrix() @ R_grasp
        # after the turn the cup hangs below the pinch point by `along`; the pinch is level with the flange
        up_pinch = np.array([grasp[0], grasp[1], lift_z])
        release_pinch = np.array([grasp[0], grasp[1], max(along + 0.02, 0.0)])
        T_release = hand.flange_for(R_up, release_pinch)
        if T_release[2, 3] < self.min_flange_z:
            release_pinch[2] += self.min_flange_z - T_release[2, 3]
            T_release = hand.flange_for(R_up, release_pinch)
        k = 1.0 / self.speed
        approach = 0.10 + float(self.rng.uniform(0.0, 0.03))
        out = release_pinch - 0.10 * a
        return [
            Waypoint(hand.flange_for(R_grasp, grasp + [0, 0, approach]), 0.0, 1.5 * k, label="approach"),
            Waypoint(hand.flange_for(R_grasp, grasp), 0.0, 1.0 * k, hold=0.2, label="descend"),
            Waypoint(hand.flange_for(R_grasp, grasp), 1.0, 0.1, hold=0.8, label="close"),
            Waypoint(hand.flange_for(R_grasp, up_pinch), 1.0, 1.0 * k, label="lift"),
            Waypoint(hand.flange_for(R_up, up_pinch), 1.0, 2.0 * k, hold=0.2, label="turn upright"),
            Waypoint(T_release, 1.0, 1.2 * k, hold=0.3, label="lower"),
            Waypoint(T_release, 0.0, 0.1, hold=0.8, label="release"),
            Waypoint(hand.flange_for(R_up, out), 0.0, 0.8 * k, label="pull out"),
            Waypoint(hand.flange_for(R_up, out + [0, 0, 0.08]), 0.0, 0.6 * k, hold=0.6, label="rise"),
        ]

    def _object(self) -> Any:
        obj = getattr(self.twin, "task_object", None)
        if obj is not None:
            return obj
        raise RuntimeError(
            "StandUpCupExpert needs twin.task_object (the cup's TaskObject); build the twin "
            "with robot.sim.tasks.Task.make_twin"
        )


EXPERTS: dict[str, type[TaskExpert]] = {"clean_table": CleanTableExpert, "stand_up_cup": StandUpCupExpert}


def make_expert(
    task: str | Any, twin: Any, rng: np.random.Generator | None = None, *, speed: float = 1.0
) -> TaskExpert:
    """The scripted expert of ``task`` (a name or a ``Task``) for ``twin`` (a Twin, or a callable returning
    the current one); ``rng`` varies the plan per episode."""
    from robot.sim.tasks import get_task

    t = get_task(task) if isinstance(task, str) else task
    if t.name not in EXPERTS:
        raise KeyError(f"no scripted expert for task {t.name!r}; experts exist for {sorted(EXPERTS)}")
    return EXPERTS[t.name](t, twin, rng, speed=speed)


# ---------------------------------------------------------------------------------------------- as a chunk policy


class ExpertChunkPolicy:
    """A task expert as an ``fp3.runner.ChunkPolicy``: chunk k holds the plan's actions for ticks
    t-1 .. t+14 (index To-1 is the newest observation's tick), so the runner executes the same path.

    Privileged (it reads the object's true pose): a check of the evaluation harness, not a learned policy.

    Args:
        expert: the task expert (its twin is read when the episode's first chunk is asked for).
        pred_horizon: actions per chunk.
        obs_horizon: observations per prediction.
    """

    def __init__(self, expert: TaskExpert, *, pred_horizon: int = 16, obs_horizon: int = 2) -> None:
        self.expert = expert
        self.pred_horizon = pred_horizon
        self.obs_horizon = obs_horizon
        self._t0: int | None = None
        self._start: FloatArray | None = None

    def reset(self) -> None:
        self.expert.reset()
        self._t0 = None
        self._start = None

    def predict_chunk(self, history: Sequence[Observation], instruction: str) -> Any:
        from robot.chunk import ActionChunk

        newest = history[-1]
        hz = self.expert.twin.config.control_hz
        if self._t0 is None:
            self.expert.waypoints = self.expert.plan()
            self._t0 = newest.timestamp_ns
            self._start = newest.robot.T_base_flange.copy()
        # the twin advances a whole number of physics steps per tick (1/15 s rounds to 33 x 2 ms)
        dt = float(self.expert.twin.model.opt.timestep)
        tick_s = max(1, round(1.0 / hz / dt)) * dt
        tick = round((newest.timestamp_ns - self._t0) * 1e-9 / tick_s)
        ticks = tick + np.arange(self.pred_horizon) - (self.obs_horizon - 1)
        actions = [waypoint_action(self.expert.waypoints, self._start, max(int(t), 0), hz) for t in ticks]
        return ActionChunk(
            T_base_flange=np.stack([a.T_base_flange for a in actions]),
            gripper=np.array([a.gripper_position for a in actions], dtype=np.float64),
        )


def expert_policy_factory(task: Any) -> Callable[[Any, np.random.Generator], ExpertChunkPolicy]:
    """For ``fp3.evaluation``: builds an :class:`ExpertChunkPolicy` per scene twin."""

    def make(twin: Any, rng: np.random.Generator) -> ExpertChunkPolicy:
        return ExpertChunkPolicy(make_expert(task, twin, rng))

    return make


# ---------------------------------------------------------------------------------------------- collection


class TaskBackend:
    """A ``teleop.session.Backend`` for a twin task: one twin per plan scene, the task's placement per demo.

    A plan scene whose ``scene_id`` names one of the task's scenes gets that scene; any other gets the task's
    training scene at the same position in the plan (so ``n_scenes = 8`` plans map onto the 8 training
    scenes).

    Args:
        task: the task (a name or a ``Task``).
        width, height: render resolution (FP3: 320 x 180).
        seed: seeds the per-demo placements (with the scene index and the attempt number).
        realtime: pace the loop to wall time.
        droid_rig: also render and record DROID's second exterior ZED 2 (``SceneConfig.droid_rig``).
    """

    robot_serial = "sim"

    def __init__(
        self,
        task: Any,
        *,
        width: int = 320,
        height: int = 180,
        seed: int = 0,
        realtime: bool = False,
        droid_rig: bool = False,
    ) -> None:
        from robot.sim.tasks import get_task

        self.task = get_task(task) if isinstance(task, str) else task
        self.width, self.height, self.seed, self.realtime = width, height, seed, realtime
        self.droid_rig = droid_rig
        self.twin: Any = None
        self.env: Any = None
        self.task_scene: Any = None
        self._scene_index = 0
        self.rng = np.random.default_rng(seed)

    def task_scene_for(self, scene: Any, index: int) -> Any:
        from robot.sim.tasks import TaskError

        try:
            return self.task.scene(scene.scene_id)
        except TaskError:
            return self.task.train_scenes[index % len(self.task.train_scenes)]

    def open_scene(self, scene: Any, index: int) -> Any:
        import contextlib

        from robot.sim import SceneConfig, TwinConfig

        @contextlib.contextmanager
        def opened() -> Any:
            self._scene_index = index
            self.task_scene = self.task_scene_for(scene, index)
            config = TwinConfig(
                width=self.width,
                height=self.height,
                realtime=self.realtime,
                scene=SceneConfig(droid_rig=self.droid_rig),
            )
            twin = self.task.make_twin(self.task_scene, config)
            self.twin = twin
            try:
                with twin.env() as env:
                    self.env = env
                    yield env
            finally:
                self.twin = self.env = None
                twin.close()

        return opened()

    def prepare_demo(self, env: Any, scene: Any, attempt: int) -> dict[str, Any]:
        """Home, draw the task's placement from (seed, scene, attempt), settle; returns the placement."""
        self.rng = np.random.default_rng([self.seed, self._scene_index, attempt])
        placement = self.task.place(self.twin, self.task_scene, self.rng)
        env.reset()
        placement["task_scene_id"] = self.task_scene.scene_id
        placement["object_id"] = self.task_scene.obj.object_id
        return placement


class _BackendExpert:
    """The task's expert for whichever twin the backend holds now, re-seeded per demo from the backend."""

    def __init__(self, backend: TaskBackend, speed: float) -> None:
        self.backend = backend
        self.expert = make_expert(backend.task, lambda: backend.twin, backend.rng, speed=speed)

    def reset(self) -> None:
        self.expert.rng = self.backend.rng
        self.expert.reset()

    def act(self, observation: Observation) -> Action:
        return self.expert.act(observation)

    def episode_end(self) -> bool | None:
        return self.expert.episode_end()

    @property
    def movement_enabled(self) -> bool:
        return True

    @property
    def status_message(self) -> str:
        return self.expert.status_message


def task_backend_and_expert(
    plan: Any,
    *,
    width: int = 320,
    height: int = 180,
    seed: int = 0,
    realtime: bool = False,
    speed: float = 1.0,
    droid_rig: bool = False,
) -> tuple[TaskBackend, Any] | None:
    """For ``fp3 collect --robot sim --teleop scripted``: the backend and the scripted operator of the plan's
    task when it is one of the twin's tasks (:data:`robot.sim.tasks.TASKS`), else None."""
    from robot.sim.tasks import TASKS

    if plan.task not in TASKS or plan.task not in EXPERTS:
        return None
    backend = TaskBackend(
        plan.task, width=width, height=height, seed=seed, realtime=realtime, droid_rig=droid_rig
    )
    return backend, _BackendExpert(backend, speed)


def task_plan(task: str, *, demos_per_scene: int = 10) -> Any:
    """The paper's collection plan for a twin task: its 8 training scenes x ``demos_per_scene`` demos."""
    from robot.sim.tasks import get_task
    from teleop.plan import CollectionPlan, Scene

    t = get_task(task)
    scenes = tuple(Scene(scene_id=s.scene_id, object_id=s.obj.object_id) for s in t.train_scenes)
    return CollectionPlan(
        task=t.name,
        instruction=t.instruction,
        scenes=scenes,
        demos_per_scene=demos_per_scene,
        max_seconds=t.max_seconds,
        source=f"robot.sim.tasks:{t.name}",
    )
