"""The collection session: walk a plan scene by scene, reset, record each demo, discard, resume, show progress.

One demo is DROID's ``collect_trajectory`` (reference/droid-stack.md 6): reset the robot to home, reset the
teleoperator, then per 1/15 s tick observe, ask the agent for an absolute flange target, send it through
``env.step`` (the safety layer) and append the step to the raw-episode writer (:mod:`robot.episode`), until the
operator ends the demo as success (A) or failure (B), or the plan's time limit ends it as a failure. The
operator may then keep it or discard it.

Crash safety comes from the writer: a demo is written under ``<root>/.incomplete/`` and flushed every step,
and only ``close`` renames it into ``success/`` or ``failure/`` (atomically). So Ctrl-C, a crash or a kill
never touches the episodes already saved, and never makes a half-written one look finished. When a session
starts it recovers what an interrupted one left in ``.incomplete`` (as a ``failure`` marked ``fp3_recovered``,
which does not count toward the plan) and counts, per scene, the successful demos of this task on disk, so
it resumes where the last one stopped.

Backends: :class:`TwinBackend` builds the MuJoCo twin once per scene with the scene's variation (table colour
and texture, light, object shape and colour, a container, placement ranges drawn per demo);
:class:`EnvBackend` wraps any ready ``RobotEnv`` (the real robot).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np

from robot.env import RobotEnv
from robot.errors import ConfigError
from robot.geometry import FloatArray, cartesian_position_from_pose, invert_pose, make_pose
from robot.safety import SafetyReport
from robot.types import Action, Observation
from teleop.plan import CollectionPlan, Scene, TwinVariation

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------- agents


class TeleopAgent(Protocol):
    """What the session needs from a teleoperator (Quest 2, browser, scripted)."""

    def act(self, observation: Observation) -> Action: ...

    def reset(self) -> None: ...

    def episode_end(self) -> bool | None:
        """True: the operator marked success; False: failure; None: the demo goes on."""
        ...

    @property
    def movement_enabled(self) -> bool: ...

    @property
    def status_message(self) -> str: ...


# ---------------------------------------------------------------------------------------------- operator UI


class SessionUI(Protocol):
    """How the session talks to the operator. Answers: ``go`` / ``skip`` / ``quit``; reviews: ``keep`` / ``discard``."""

    def show(self, text: str) -> None: ...

    def confirm_scene(self, scene: Scene, index: int, n_scenes: int, done: int, wanted: int) -> str: ...

    def before_demo(self, scene: Scene, number: int, wanted: int) -> str: ...

    def review(self, scene: Scene, success: bool, steps: int, reason: str) -> str: ...


class ConsoleUI:
    """Prompts on the terminal. Keys: Enter = go / keep, ``s`` = skip, ``d`` = discard, ``q`` = quit."""

    def __init__(self, *, stdin: TextIO | None = None, stdout: TextIO | None = None) -> None:
        self.stdin = stdin or sys.stdin
        self.stdout = stdout or sys.stdout

    def show(self, text: str) -> None:
        print(text, file=self.stdout, flush=True)

    def _ask(self, prompt: str) -> str:
        self.stdout.write(prompt)
        self.stdout.flush()
        line = self.stdin.readline()
        if not line:  # EOF: nobody is there to answer
            return "q"
        return line.strip().lower()

    def confirm_scene(self, scene: Scene, index: int, n_scenes: int, done: int, wanted: int) -> str:
        self.show(
            f"\n=== scene {index + 1}/{n_scenes}: {scene.scene_id}, object {scene.object_id} "
            f"({done}/{wanted} demos done)"
        )
        if scene.setup:
            self.show(f"    set up: {scene.setup}")
        answer = self._ask(
            "    set up the scene and the object, then [Enter] start, [s] skip scene, [q] quit: "
        )
        return {"": "go", "s": "skip", "q": "quit"}.get(answer, "go")

    def before_demo(self, scene: Scene, number: int, wanted: int) -> str:
        answer = self._ask(
            f"--- demo {number}/{wanted} in {scene.scene_id}: [Enter] reset the robot and record, "
            "[s] next scene, [q] quit: "
        )
        return {"": "go", "s": "skip", "q": "quit"}.get(answer, "go")

    def review(self, scene: Scene, success: bool, steps: int, reason: str) -> str:
        label = "SUCCESS" if success else "FAILURE"
        answer = self._ask(f"    demo ended ({reason}): {label}, {steps} steps. [Enter] keep, [d] discard: ")
        return "discard" if answer == "d" else "keep"


class AutoUI:
    """Answers every prompt by itself (scripted sessions and tests); prints to ``stdout`` if given.

    Args:
        discard: which attempts (1-based, counted over the whole session) to discard at review.
        stdout: where to print; None prints nothing.
    """

    def __init__(self, *, discard: set[int] | None = None, stdout: TextIO | None = None) -> None:
        self.discard = set(discard or ())
        self.stdout = stdout
        self.attempts = 0
        self.lines: list[str] = []

    def show(self, text: str) -> None:
        self.lines.append(text)
        if self.stdout is not None:
            print(text, file=self.stdout, flush=True)

    def confirm_scene(self, scene: Scene, index: int, n_scenes: int, done: int, wanted: int) -> str:
        self.show(
            f"=== scene {index + 1}/{n_scenes}: {scene.scene_id}, object {scene.object_id} ({done}/{wanted} done)"
        )
        return "go"

    def before_demo(self, scene: Scene, number: int, wanted: int) -> str:
        return "go"

    def review(self, scene: Scene, success: bool, steps: int, reason: str) -> str:
        self.attempts += 1
        return "discard" if self.attempts in self.discard else "keep"


# ---------------------------------------------------------------------------------------------- backends


class Backend(Protocol):
    """Gives the session an environment per scene and prepares each demo."""

    robot_serial: str

    def open_scene(self, scene: Scene, index: int) -> contextlib.AbstractContextManager[RobotEnv]: ...

    def prepare_demo(self, env: RobotEnv, scene: Scene, attempt: int) -> dict[str, Any]:
        """Reset the robot to home (and, in the twin, place the objects); returns what to record about it."""
        ...


class EnvBackend:
    """A ready ``RobotEnv`` (the real robot): the operator sets each scene up by hand."""

    def __init__(self, env: RobotEnv, *, robot_serial: str) -> None:
        self.env = env
        self.robot_serial = robot_serial

    @contextlib.contextmanager
    def open_scene(self, scene: Scene, index: int) -> Iterator[RobotEnv]:
        yield self.env

    def prepare_demo(self, env: RobotEnv, scene: Scene, attempt: int) -> dict[str, Any]:
        env.reset()
        return {}


def twin_scene_config(variation: TwinVariation, base: Any = None) -> Any:
    """The twin's ``SceneConfig`` for a variation (colours, object size and first placement)."""
    from robot.sim import SceneConfig

    base = base or SceneConfig()
    xy = tuple((np.asarray(variation.object_xy_min) + np.asarray(variation.object_xy_max)) / 2)
    return dataclasses.replace(
        base,
        table_rgba=tuple(variation.table_rgba),
        ball_rgba=tuple(variation.object_rgba),
        ball_radius=float(variation.object_size),
        ball_position=(float(xy[0]), float(xy[1])),
    )


CONTAINER_HALF = (0.06, 0.06, 0.03)  # half-extents (m) of the open box
CONTAINER_WALL = 0.005


def twin_edit_spec(variation: TwinVariation) -> Callable[[Any], None]:
    """An ``edit_spec`` hook for ``Twin``: table texture, lighting, object shape and the container."""
    import mujoco

    def edit(spec: mujoco.MjSpec) -> None:
        if variation.table_texture != "plain":
            c2 = list(variation.table_texture_rgba[:3])
            kw: dict[str, Any] = dict(
                name="fp3_table_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=256, height=256
            )
            if variation.table_texture == "checker":
                kw.update(
                    builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=list(variation.table_rgba[:3]), rgb2=c2
                )
            else:  # grid: flat colour with edge marks
                kw.update(
                    builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT,
                    rgb1=list(variation.table_rgba[:3]),
                    rgb2=list(variation.table_rgba[:3]),
                    mark=mujoco.mjtMark.mjMARK_EDGE,
                    markrgb=c2,
                )
            spec.add_texture(**kw)
            mat = spec.add_material(name="fp3_table_mat", texrepeat=[6, 6])
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "fp3_table_tex"
            table = spec.geom("table")
            table.material = "fp3_table_mat"
            table.rgba = [1.0, 1.0, 1.0, 1.0]  # the texture carries the colours
        key, fill = spec.light("key"), spec.light("fill")
        key.diffuse = [variation.light] * 3
        fill.diffuse = [0.5 * variation.light] * 3
        spec.visual.headlight.ambient = [0.2 + 0.2 * variation.light] * 3
        s = float(variation.object_size)
        ball = spec.geom("ball")
        if variation.object_shape == "box":
            ball.type = mujoco.mjtGeom.mjGEOM_BOX
            ball.size = [s, s, s]
        elif variation.object_shape == "cylinder":
            ball.type = mujoco.mjtGeom.mjGEOM_CYLINDER
            ball.size = [s, s, 0]
        if variation.container:
            hx, hy, hz = CONTAINER_HALF
            w = CONTAINER_WALL
            cx, cy = (np.asarray(variation.container_xy_min) + np.asarray(variation.container_xy_max)) / 2
            body = spec.worldbody.add_body(name="container", pos=[float(cx), float(cy), w])
            body.add_freejoint(name="container")
            rgba = list(variation.container_rgba)
            parts = [
                ("bottom", [hx, hy, w], [0, 0, 0]),
                ("wall_px", [w, hy, hz], [hx - w, 0, hz]),
                ("wall_nx", [w, hy, hz], [-hx + w, 0, hz]),
                ("wall_py", [hx, w, hz], [0, hy - w, hz]),
                ("wall_ny", [hx, w, hz], [0, -hy + w, hz]),
            ]
            for name, size, pos in parts:
                body.add_geom(
                    name=f"container_{name}",
                    type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=size,
                    pos=pos,
                    rgba=rgba,
                    mass=0.05,
                    friction=[1.0, 0.005, 0.0001],
                )

    return edit


class TwinBackend:
    """The MuJoCo twin, rebuilt per scene with the scene's variation.

    Args:
        width, height: render resolution (FP3: 320 x 180).
        seed: seeds the per-demo placements (with the scene index and the attempt number).
        realtime: pace the loop to wall time.
        droid_rig: also render and record DROID's second exterior ZED 2 (``SceneConfig.droid_rig``).
    """

    robot_serial = "sim"

    def __init__(
        self,
        *,
        width: int = 320,
        height: int = 180,
        seed: int = 0,
        realtime: bool = False,
        droid_rig: bool = False,
    ) -> None:
        self.width, self.height, self.seed, self.realtime = width, height, seed, realtime
        self.droid_rig = droid_rig
        self.twin: Any = None
        self.env: RobotEnv | None = None  # the open scene's environment (None between scenes)
        self._scene_index = 0
        self.object_start: FloatArray | None = None

    @contextlib.contextmanager
    def open_scene(self, scene: Scene, index: int) -> Iterator[RobotEnv]:
        from robot.sim import SceneConfig, Twin, TwinConfig

        self._scene_index = index
        config = TwinConfig(
            width=self.width,
            height=self.height,
            realtime=self.realtime,
            scene=twin_scene_config(scene.twin, SceneConfig(droid_rig=self.droid_rig)),
        )
        with Twin(config, edit_spec=twin_edit_spec(scene.twin)) as twin:
            self.twin = twin
            try:
                with twin.env() as env:
                    self.env = env
                    yield env
            finally:
                self.twin = None
                self.env = None

    def prepare_demo(self, env: RobotEnv, scene: Scene, attempt: int) -> dict[str, Any]:
        """Teleport to home, draw the object (and container) placement from the scene's ranges, settle, home."""
        twin = self.twin
        v = scene.twin
        rng = np.random.default_rng([self.seed, self._scene_index, attempt])
        twin.reset()
        lo, hi = np.asarray(v.object_xy_min), np.asarray(v.object_xy_max)
        obj_xy = rng.uniform(lo, hi)
        yaw = float(rng.uniform(-np.pi, np.pi)) if v.object_shape == "box" else 0.0
        _set_free_body(twin, "ball", [*obj_xy, v.object_size], yaw)
        placement: dict[str, Any] = {"object_xy": [float(x) for x in obj_xy], "object_yaw": yaw}
        if v.container:
            clo, chi = np.asarray(v.container_xy_min), np.asarray(v.container_xy_max)
            for _ in range(100):
                cxy = rng.uniform(clo, chi)
                if np.linalg.norm(cxy - obj_xy) > 0.14:
                    break
            _set_free_body(twin, "container", [*cxy, CONTAINER_WALL], 0.0)
            placement["container_xy"] = [float(x) for x in cxy]
        import mujoco

        mujoco.mj_forward(twin.model, twin.data)
        twin.world.advance(0.3)  # let the objects settle on the table
        env.reset()  # home (already there after the teleport) and restart the loop timing
        self.object_start = twin.data.body("ball").xpos.copy()
        return placement


def _set_free_body(twin: Any, joint: str, xyz: Any, yaw: float) -> None:
    adr = twin.model.joint(joint).qposadr[0]
    dof = twin.model.joint(joint).dofadr[0]
    twin.data.qpos[adr : adr + 3] = xyz
    twin.data.qpos[adr + 3 : adr + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    twin.data.qvel[dof : dof + 6] = 0.0


class ScriptedPick:
    """A scripted operator for the twin: pick the object (body ``ball``) and lift it 20 cm.

    It ends the demo itself, labelled by the twin's ground truth: success when the object rose more than
    ``lift_threshold`` metres. Task experts for other tasks come with their own issue.

    Args:
        backend: the twin backend (for the object's true position).
        speed: scales the motion (2 = twice as fast).
        lift_threshold: metres the object must rise for a success.
    """

    def __init__(self, backend: TwinBackend, *, speed: float = 1.0, lift_threshold: float = 0.1) -> None:
        self.backend = backend
        if not (np.isfinite(speed) and speed > 0):
            raise ConfigError(f"--scripted-speed must be a positive number (2 = twice as fast), got {speed}")
        self.speed = speed
        self.lift_threshold = lift_threshold
        self._agent: Any = None
        self._end: bool | None = None

    def reset(self) -> None:
        self._agent = None
        self._end = None

    def _plan(self) -> Any:
        from teleop.scripted import Waypoint, WaypointAgent

        twin = self.backend.twin
        obj = twin.data.body("ball").xpos.copy()
        quat = twin.data.body("ball").xquat
        yaw = float(2 * np.arctan2(quat[3], quat[0]))
        # a box looks the same every quarter turn: grasp across the faces nearest the home orientation
        yaw = float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)
        pinch = twin.model.site("pinch").id
        T_flange_pinch = invert_pose(twin.world.T_base_flange()) @ twin.world.site_pose(pinch)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
        offset = invert_pose(make_pose(np.eye(3), T_flange_pinch[:3, 3]))

        def at(p: Any) -> FloatArray:
            return make_pose(R, p) @ offset

        k = 1.0 / self.speed
        waypoints = [
            Waypoint(at(obj + [0, 0, 0.12]), 0.0, 1.5 * k, label="approach"),
            Waypoint(at(obj + [0, 0, 0.005]), 0.0, 1.0 * k, hold=0.2 * k, label="descend"),
            Waypoint(at(obj + [0, 0, 0.005]), 1.0, 0.1, hold=0.8, label="close"),
            Waypoint(at(obj + [0, 0, 0.20]), 1.0, 1.2 * k, hold=0.3, label="lift"),
        ]
        return WaypointAgent(waypoints, control_hz=twin.config.control_hz)

    def act(self, observation: Observation) -> Action:
        if self._agent is None:
            self._agent = self._plan()
            self._agent.reset()
        action = self._agent.act(observation)
        if self._agent.done and self._end is None:
            start = self.backend.object_start
            lift = float(
                self.backend.twin.data.body("ball").xpos[2] - (start[2] if start is not None else 0.0)
            )
            self._end = lift > self.lift_threshold
        return action

    def episode_end(self) -> bool | None:
        return self._end

    @property
    def movement_enabled(self) -> bool:
        return True

    @property
    def status_message(self) -> str:
        return "" if self._agent is None else self._agent.phase


# ---------------------------------------------------------------------------------------------- the session


@dataclasses.dataclass(frozen=True)
class SessionConfig:
    """Attributes:
    root: the data folder (episodes go to ``<root>/success`` and ``<root>/failure``).
    operator: DROID's ``user`` attribute (the operator's name).
    teleop: which teleoperator (recorded per episode).
    recover_incomplete: turn what an interrupted session left in ``.incomplete`` into ``failure`` episodes
        (marked ``fp3_recovered``) before starting; False leaves them there.
    max_attempts_per_scene: stop a scene after this many recorded attempts even if short of its quota
        (0: never; a scripted operator that keeps failing would otherwise loop).
    compression: HDF5 filter for the frames.
    record_svo: cameras that can record (real ZEDs: ``start_recording``) also write DROID's
        ``recordings/SVO/<serial>.svo`` into the episode.
    progress: after each demo, a status line on stderr (demos kept of the plan's, ETA) when it is a
        terminal, and a summary line when the session ends (``robot.progress``); False: neither.
    """

    root: Path
    operator: str = ""
    teleop: str = ""
    recover_incomplete: bool = True
    max_attempts_per_scene: int = 0
    compression: str | None = "lzf"
    record_svo: bool = True
    progress: bool = True


@dataclasses.dataclass
class SceneProgress:
    """Per scene: successful demos on disk (counted toward the plan), failures kept, discards this session."""

    scene_id: str
    object_id: str
    wanted: int
    successes: int = 0
    failures: int = 0
    discarded: int = 0

    @property
    def done(self) -> bool:
        return self.successes >= self.wanted


@dataclasses.dataclass(frozen=True)
class DemoResult:
    """What one recorded demo became."""

    scene_id: str
    success: bool
    steps: int
    reason: str
    path: Path | None  # None when discarded
    discarded: bool


def count_episodes(root: Path, task: str) -> dict[str, tuple[int, int]]:
    """Per scene name: (successes, failures) of ``task`` on disk under ``root``, read from the episode attributes
    (``robot.episode.scene_name``: ``fp3_scene_name``, or ``scene_id`` in episodes written before it)."""
    import h5py

    from robot.episode import TRAJECTORY_FILE, find_episodes, scene_name

    out: dict[str, list[int]] = {}
    if not root.is_dir():
        return {}
    for ep in find_episodes(root, include_failure=True):
        try:
            with h5py.File(ep / TRAJECTORY_FILE, "r") as f:
                attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        except OSError as e:
            log.warning("skipping unreadable episode %s: %s", ep, e)
            continue
        if str(attrs.get("task", "")) != task:
            continue
        scene = scene_name(attrs)  # the name (DROID's scene_id holds its integer; older episodes the name)
        counts = out.setdefault(scene, [0, 0])
        counts[0 if bool(attrs.get("success", False)) else 1] += 1
    return {k: (v[0], v[1]) for k, v in out.items()}


class CollectionSession:
    """Walks a plan: per scene, ask the operator to set it up, then record demos until the quota is met.

    Args:
        plan: what to collect.
        backend: the environment per scene (twin or real robot).
        agent: the teleoperator.
        ui: the operator's prompts.
        config: where to write and who is operating.
        on_tick: called after each tick with (observation, action, safety report, agent); e.g. the viewer.
        should_stop: polled after each tick; True ends the session at that safe point with a
            ``KeyboardInterrupt``, leaving the demo in progress in ``.incomplete`` (a signal handler sets it, so
            Ctrl-C never lands inside a GL or HDF5 call).
    """

    def __init__(
        self,
        plan: CollectionPlan,
        *,
        backend: Backend,
        agent: TeleopAgent,
        ui: SessionUI,
        config: SessionConfig,
        on_tick: Callable[[Observation, Action, SafetyReport, TeleopAgent], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> None:
        self.plan = plan
        self.backend = backend
        self.agent = agent
        self.ui = ui
        self.config = config
        self.on_tick = on_tick
        self.should_stop = should_stop
        self.recording = False  # True while a demo's writer is open
        self.root = Path(config.root)
        self.results: list[DemoResult] = []
        self.progress = {
            s.scene_id: SceneProgress(s.scene_id, s.object_id, plan.demos_per_scene) for s in plan.scenes
        }
        self._bar: Any = None  # the robot.progress.Progress of a running session

    # Disk state ---------------------------------------------------------------------------------

    def recover(self) -> list[Path]:
        """Finish what an interrupted session left in ``.incomplete`` (as failures); returns the new paths."""
        from robot.episode import incomplete_episodes, recover_episode
        from robot.errors import EpisodeFormatError

        out = []
        for path in incomplete_episodes(self.root):
            try:
                dest, n = recover_episode(path, success=False)
            except (EpisodeFormatError, OSError, KeyError) as e:
                self.ui.show(f"could not recover the interrupted demo {path} ({e}); it stays there")
                continue
            if n == 0:  # killed before its first step was flushed: nothing worth keeping
                import shutil

                shutil.rmtree(dest, ignore_errors=True)
                self.ui.show(f"removed an interrupted demo that had no complete step ({path.name})")
                continue
            self.ui.show(f"recovered an interrupted demo ({n} steps) as a failure: {dest}")
            out.append(dest)
        return out

    def refresh_progress(self) -> None:
        counts = count_episodes(self.root, self.plan.task)
        for sid, p in self.progress.items():
            p.successes, p.failures = counts.get(sid, (0, 0))

    def progress_table(self) -> str:
        """Per scene: successful demos / wanted, failures kept and demos discarded this session."""
        lines = [f"progress of {self.plan.task!r} ({self.plan.instruction}):"]
        for p in self.progress.values():
            mark = "done" if p.done else f"{p.wanted - p.successes} to go"
            lines.append(
                f"  {p.scene_id:<20} {p.object_id:<16} {p.successes:>3}/{p.wanted} ({mark}); "
                f"{p.failures} failed, {p.discarded} discarded"
            )
        lines.append(f"  total {self.kept_toward_plan()}/{self.plan.total_demos}")
        return "\n".join(lines)

    # Walking the plan ---------------------------------------------------------------------------

    def run(self) -> list[DemoResult]:
        """Collect until the plan is complete or the operator quits; returns this session's demos."""
        if self.config.recover_incomplete:
            self.recover()
        self.refresh_progress()
        self.ui.show(self.progress_table())
        from robot.progress import Progress

        # collection prints its own prompts and tables: one status line per demo, never redrawn in place
        self._bar = Progress(
            label="collect",
            total=self.plan.total_demos,
            unit="demos kept",
            enabled=self.config.progress,
            initial=self.kept_toward_plan(),
            redraw=False,
        )
        try:
            n = len(self.plan.scenes)
            for index, scene in enumerate(self.plan.scenes):
                p = self.progress[scene.scene_id]
                if p.done:
                    continue
                answer = self.ui.confirm_scene(scene, index, n, p.successes, p.wanted)
                if answer == "quit":
                    break
                if answer == "skip":
                    continue
                if self._run_scene(scene, index) == "quit":
                    break
        finally:
            self._bar.close(self.session_summary())
        self.ui.show(self.progress_table())
        return self.results

    def kept_toward_plan(self) -> int:
        """Successful demos on disk that count toward the plan (at most ``wanted`` per scene)."""
        return sum(min(p.successes, p.wanted) for p in self.progress.values())

    def session_summary(self) -> str:
        """E.g. ``12/80 demos kept of the plan; this session: 5 successes, 2 failures, 1 discarded, ...``."""
        kept = [r for r in self.results if not r.discarded]
        wins = sum(r.success for r in kept)
        frames = sum(r.steps for r in kept)
        return (
            f"{self.kept_toward_plan()}/{self.plan.total_demos} demos kept of the plan; this session: "
            f"{wins} successes, {len(kept) - wins} failures, {len(self.results) - len(kept)} discarded, "
            f"{frames} frames"
        )

    def _run_scene(self, scene: Scene, index: int) -> str:
        p = self.progress[scene.scene_id]
        attempts = 0
        with self.backend.open_scene(scene, index) as env:
            while not p.done:
                limit = self.config.max_attempts_per_scene
                if limit and attempts >= limit:
                    self.ui.show(
                        f"scene {scene.scene_id}: stopping after {attempts} attempts "
                        f"({p.successes}/{p.wanted} successes)"
                    )
                    return "next"
                answer = self.ui.before_demo(scene, p.successes + 1, p.wanted)
                if answer in ("quit", "skip"):
                    return "quit" if answer == "quit" else "next"
                attempt = p.successes + p.failures + p.discarded
                placement = self.backend.prepare_demo(env, scene, attempt)
                result = self.record_demo(env, scene, placement=placement, attempt=attempt)
                attempts += 1
                self.results.append(result)
                if result.discarded:
                    p.discarded += 1
                elif result.success:
                    p.successes += 1
                else:
                    p.failures += 1
                self.ui.show(self.progress_table())
                self._demo_done()
        return "next"

    def _demo_done(self) -> None:
        bar = self._bar
        if bar is None:
            return
        kept = [r for r in self.results if not r.discarded]
        wins = sum(r.success for r in kept)
        note = f"{wins} ok, {len(kept) - wins} failed, {len(self.results) - len(kept)} discarded this session"
        bar.set(self.kept_toward_plan(), note=note)

    def record_demo(
        self, env: RobotEnv, scene: Scene, *, placement: dict[str, Any], attempt: int
    ) -> DemoResult:
        """Record one demo; the episode is written crash-safe and kept or discarded at the operator's word."""
        from robot.episode import CameraSpec, EpisodeMetadata, RawEpisodeWriter

        plan = self.plan
        metadata = EpisodeMetadata(
            current_task=plan.instruction,
            scene_id=scene.scene_id,
            user=self.config.operator,
            building=plan.building,
            robot_serial_number=self.backend.robot_serial,
            extra={
                "task": plan.task,
                "object_id": scene.object_id,
                "instruction": plan.instruction,
                "operator": self.config.operator,
                "fp3_teleop": self.config.teleop,
                "fp3_plan": plan.source,
                "fp3_attempt": int(attempt),
                "fp3_twin_variation": scene.twin.to_json() if self.backend.robot_serial == "sim" else "",
                "fp3_placement": json.dumps(placement),
            },
        )
        cameras = [CameraSpec(serial=c.serial, role=c.role.value) for c in env.cameras]
        max_steps = max(1, int(round(plan.max_seconds * env.config.control_hz)))
        self.agent.reset()
        writer = RawEpisodeWriter(
            self.root, metadata=metadata, cameras=cameras, compression=self.config.compression
        )
        self.recording = True
        svo = [
            c for c in env.cameras if self.config.record_svo and callable(getattr(c, "start_recording", None))
        ]
        try:
            try:
                for camera in svo:
                    camera.start_recording(writer.svo_path(camera.serial))
            except BaseException:
                writer.discard()  # nothing was recorded yet
                raise
            return self._record(env, scene, writer, max_steps, svo)
        finally:
            self.recording = False
            _stop_recordings(svo)

    def _record(self, env: RobotEnv, scene: Scene, writer: Any, max_steps: int, svo: list[Any]) -> DemoResult:
        plan = self.plan
        with (
            writer
        ):  # an exception (Ctrl-C, crash) leaves the demo in .incomplete, recoverable, never finished
            end: bool | None = None
            steps = 0
            for steps in range(1, max_steps + 1):  # noqa: B007 - the count is read after the loop
                start_ns = time.time_ns()
                obs = env.observe(plan.instruction)
                action = self.agent.act(obs)
                report = env.step(action)
                writer.add_step(
                    observation=obs,
                    action=action,
                    movement_enabled=bool(self.agent.movement_enabled),
                    step_start_ns=start_ns,
                    extra=self._step_extra(action, report),
                )
                if self.on_tick is not None:
                    self.on_tick(obs, action, report, self.agent)
                if self.should_stop is not None and self.should_stop():
                    raise KeyboardInterrupt
                end = self.agent.episode_end()
                if end is not None:
                    break
            if end is None:
                success, reason = False, f"time limit of {plan.max_seconds:.0f} s"
            else:
                success, reason = (
                    bool(end),
                    "operator" if not isinstance(self.agent, ScriptedPick) else "script",
                )
            # the SVOs are complete before the folder can move; the review prompt is outside "recording", so
            # Ctrl-C there interrupts at once (the demo stays unfinished)
            _stop_recordings(svo)
            self.recording = False
            discard = bool(getattr(self.agent, "discard_requested", False))
            # a browser's Success / Failure button is the operator's review already (Discard is beside it)
            reviewed = end is not None and bool(getattr(self.agent, "labelled_by_operator", False))
            if not discard and not reviewed:
                discard = self.ui.review(scene, success, steps, reason) == "discard"
            if discard:
                writer.discard()
                self.ui.show(f"    discarded ({steps} steps)")
                return DemoResult(scene.scene_id, success, steps, reason, None, True)
            path = writer.close(success=success)
        self.ui.show(f"    saved {'success' if success else 'failure'} ({steps} steps): {path}")
        return DemoResult(scene.scene_id, success, steps, reason, path, False)

    def _step_extra(self, action: Action, report: SafetyReport) -> dict[str, Any]:
        info: dict[str, Any] = {}
        step_info = getattr(self.agent, "step_info", None)
        if callable(step_info):
            info = step_info()
        target = info.get("target_T_base_flange")
        target_g = info.get("target_gripper_position")
        sent = report.action
        return {
            # DROID's VRPolicy targets (the origin-anchored goal); the commanded pose when there is none
            "action/target_cartesian_position": cartesian_position_from_pose(
                action.T_base_flange if target is None else target
            ),
            "action/target_gripper_position": np.float64(
                action.gripper_position if target_g is None else target_g
            ),
            # what the safety layer let through, and whether it changed anything
            "action/sent_cartesian_position": cartesian_position_from_pose(sent.T_base_flange),
            "action/sent_gripper_position": np.float64(sent.gripper_position),
            "action/safety_clipped": np.bool_(bool(report.clipped)),
            "action/safety_refused": np.bool_(report.refused is not None),
            "observation/controller_info/controller_on": np.bool_(info.get("controller_on", True)),
        }


def _stop_recordings(cameras: list[Any]) -> None:
    for camera in cameras:
        try:
            camera.stop_recording()  # None when it was not (or no longer) recording
        except Exception:  # noqa: BLE001 - the h5 and RGB-D frames are still good; say so and go on
            log.exception("camera %s: stopping the SVO recording failed", getattr(camera, "serial", "?"))
