"""The live viewer: a viser server beside the control loop.

What it shows, all in the robot's base frame (x forward, y left, z up, metres):

- the point cloud of each camera, toggled per camera, in true colour or one tint per camera;
- the Panda + 2F-85 from the twin's own MJCF, posed from the live joint positions; the flange frame; each
  camera's frustum at its calibrated pose (OpenCV camera convention, as viser's frustums use);
- the predicted action chunk: the flange positions as a curve coloured by time, the part already executed in
  grey, small flange frames, and the gripper command as coloured dots (green open, magenta closed);
- controls (instruction, Start, Pause, Stop, E-STOP) and readouts (control rate, inference time, cloud rate,
  episode state, watchdog message);
- with a teleoperator attached (:meth:`LiveViewer.attach_teleop`, ``fp3 collect --teleop browser``): a
  transform gizmo on the flange target, a gripper slider, a "Move" toggle and Success / Failure / Discard
  buttons in place of Start / Pause / Stop.

The control loop hands over :class:`ViewerFrame` objects with :meth:`LiveViewer.publish`, which never blocks:
frames go through a :class:`~viewer.queue.LatestQueue` and the viewer thread draws only the newest. All
conversion (clouds from depth, forward kinematics, colours) happens in the viewer thread.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from robot.errors import ConfigError
from robot.geometry import FloatArray
from robot.types import CameraRole, Observation
from viewer.clouds import display_cloud
from viewer.queue import LatestQueue

log = logging.getLogger(__name__)

#: how long close() waits for the viewer thread (it can be in the one-off robot preparation)
VIEWER_THREAD_JOIN_S = 60.0

#: One tint per camera role (0-255), used when the colour mode is "tint".
CAMERA_TINTS: dict[str, tuple[int, int, int]] = {
    CameraRole.THIRD_PERSON.value: (60, 140, 255),
    CameraRole.WRIST.value: (255, 150, 40),
}
EXECUTED_RGB = (150, 150, 150)
GRIPPER_OPEN_RGB = np.array([40, 200, 80], dtype=np.float64)
GRIPPER_CLOSED_RGB = np.array([220, 40, 200], dtype=np.float64)
#: Time colours of the pending chunk, start to end (yellow, orange, red, purple).
_TIME_STOPS = np.array([[250, 220, 30], [250, 130, 20], [220, 40, 40], [120, 30, 160]], dtype=np.float64)

#: After clouds from the policy arrive, live display clouds stay off this long (s).
POLICY_CLOUD_HOLD_S = 2.0

CommandKind = Literal["start", "pause", "stop", "estop"]

#: The scene name of the teleop gizmo.
GIZMO_NAME = "/teleop/target"


class TeleopControls(Protocol):
    """What the viewer's teleop widgets drive (``teleop.browser.BrowserTeleop``); every method is thread-safe.

    Poses are 4x4 flange poses ``T_base_flange`` in the base frame (metres); the gripper is in [0, 1], 0 open.
    """

    revision: int  # bumps whenever the gizmo should be put back on gizmo_pose() (reset, re-anchor)

    def set_target(self, T_base_flange: npt.ArrayLike) -> None: ...

    def set_gripper(self, position: float) -> None: ...

    def set_enabled(self, enabled: bool) -> None: ...

    def end_episode(self, success: bool) -> None: ...

    def discard(self) -> None: ...

    def gizmo_pose(self) -> FloatArray | None: ...


@dataclasses.dataclass(frozen=True)
class TeleopWidgets:
    """The viser handles of the teleop widgets (for tests and for code that drives the page server-side).

    Attributes:
        gizmo: the transform controls (``/teleop/target``), at the flange target in the base frame.
        gripper: the gripper slider, [0, 1].
        move: the "Move" checkbox (the clutch).
        reanchor: "Gizmo to gripper": drop the goal and put the gizmo back on the flange (None when the
            teleoperator has no ``reanchor``).
        success, failure, discard: the episode buttons.
    """

    gizmo: object
    gripper: object
    move: object
    reanchor: object | None
    success: object
    failure: object
    discard: object


@dataclasses.dataclass(frozen=True)
class ViewerConfig:
    """Attributes:
    host: the interface to bind; 127.0.0.1 keeps the viewer on this machine, 0.0.0.0 exposes it to the
        network (with a warning: anyone who can reach the port can press the robot's controls).
    port: the TCP port (viser moves to the next free one if it is taken; :attr:`LiveViewer.url` says).
    point_size_mm: the size of a cloud point (mm); FP3's tabletop clouds want about 3 mm.
    colour_mode: ``true`` (the camera's colours) or ``tint`` (one colour per camera).
    max_points_per_camera: display clouds made from depth are thinned to about this many points.
    max_update_hz: the viewer redraws at most this often.
    max_cloud_hz: point clouds are re-sent at most this often (they are the heavy part).
    draw_robot: draw the Panda + 2F-85 meshes.
    instruction: the initial text of the instruction box.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    point_size_mm: float = 3.0
    colour_mode: Literal["true", "tint"] = "true"
    max_points_per_camera: int = 20000
    max_update_hz: float = 30.0
    max_cloud_hz: float = 15.0
    draw_robot: bool = True
    instruction: str = ""

    def __post_init__(self) -> None:
        if not 0 < self.point_size_mm <= 100:
            raise ConfigError(f"viewer.point_size_mm must be in (0, 100], got {self.point_size_mm}")
        if not 0 <= self.port < 65536:
            raise ConfigError(f"viewer.port must be in [0, 65535], got {self.port}")
        if self.colour_mode not in ("true", "tint"):
            raise ConfigError(f"viewer.colour_mode must be 'true' or 'tint', got {self.colour_mode!r}")
        if self.max_update_hz <= 0 or self.max_cloud_hz <= 0:
            raise ConfigError("viewer.max_update_hz and viewer.max_cloud_hz must be positive")


@dataclasses.dataclass(frozen=True)
class ChunkView:
    """The action chunk as the viewer draws it.

    Attributes:
        T_base_flange: (Tp, 4, 4) predicted flange poses, base frame.
        gripper: (Tp,) gripper commands in [0, 1].
        executed: indices below this have been sent to the robot (or skipped as past); the rest are pending.
        chunk_id: which chunk this is (counts up within a run).
    """

    T_base_flange: FloatArray
    gripper: npt.NDArray[np.float64]
    executed: int
    chunk_id: int = 0


@dataclasses.dataclass(frozen=True)
class ViewerStatus:
    """The readouts.

    Attributes:
        state: the episode's state (idle, running, paused, stopped, estopped, done, error).
        control_hz: achieved control rate.
        inference_ms: the latest policy inference time.
        tick: control ticks in this episode.
        message: what the watchdog or the runner wants the user to know ("" when all is well).
        mode: the chunk execution mode (sync or async).
    """

    state: str = "idle"
    control_hz: float = 0.0
    inference_ms: float = 0.0
    tick: int = 0
    message: str = ""
    mode: str = ""


@dataclasses.dataclass(frozen=True)
class ViewerFrame:
    """Everything the loop hands the viewer for one tick; any part may be missing.

    Attributes:
        observation: the robot state, camera frames and camera poses of this tick.
        clouds: per camera role (value), (N, 6) float32 clouds in the base frame that the policy saw; when
            absent the viewer back-projects the observation's frames itself.
        chunk: the chunk being executed.
        status: the readouts.
    """

    observation: Observation | None = None
    clouds: Mapping[str, npt.NDArray[np.float32]] | None = None
    chunk: ChunkView | None = None
    status: ViewerStatus | None = None


@dataclasses.dataclass(frozen=True)
class ViewerCommand:
    """A control pressed in the browser. ``instruction`` is the text box's content at that moment."""

    kind: CommandKind
    instruction: str = ""


class LiveViewer:
    """A viser server with the FP3 scene and controls, updated from a drop-stale queue.

    Args:
        config: what to bind and how to draw.
        on_command: called (in viser's thread) for each control pressed; must return quickly.
    """

    def __init__(
        self, config: ViewerConfig | None = None, *, on_command: Callable[[ViewerCommand], None] | None = None
    ) -> None:
        self.config = config or ViewerConfig()
        self.on_command = on_command
        self.queue: LatestQueue[ViewerFrame] = LatestQueue(maxlen=2)
        self.server = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._robot_ready = threading.Event()
        self._lock = threading.Lock()
        self._clouds: dict[str, object] = {}
        self._frustums: dict[str, object] = {}
        self._bodies: dict[str, object] = {}
        self._robot_model = None
        self._last_cloud_t = 0.0
        self._policy_clouds_t = -math.inf
        self._last_status_t = 0.0
        self._cloud_times: deque[float] = deque(maxlen=30)
        self._update_times: deque[float] = deque(maxlen=60)
        self._latest_clouds: dict[str, npt.NDArray[np.float32]] = {}
        self.frames_applied = 0
        self.clouds_applied = 0
        self.chunks_applied = 0
        self.commands: list[ViewerCommand] = []
        self._teleop: TeleopControls | None = None
        self.teleop_widgets: TeleopWidgets | None = None
        self._teleop_revision: int | None = None
        self._syncing_teleop = False
        self.teleop_syncs = 0  # times the gizmo was put back on the teleoperator's gizmo_pose()

    # Lifecycle ------------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        if self.server is None:
            raise RuntimeError("the viewer is not started")
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "127.0.0.1"
        return f"http://{host}:{self.server.get_port()}"

    def start(self) -> str:
        """Start the server and the drawing thread; print and return the URL."""
        import viser

        warning = exposure_warning(self.config.host, self.config.port)
        if warning is not None:
            log.warning(warning)
            print(f"WARNING: {warning}", flush=True)
        self.server = viser.ViserServer(host=self.config.host, port=self.config.port, verbose=False)
        self._build_scene()
        self._build_gui()
        if self._teleop is not None:
            self._build_teleop(self._teleop)
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="fp3-viewer", daemon=True)
        self._thread.start()
        print(f"viewer: {self.url}", flush=True)
        return self.url

    def close(self) -> None:
        self._running.clear()
        self.queue.close()
        if self._thread is not None:
            # Wait for the thread even while it is still preparing the robot (the finger table steps MuJoCo's
            # physics for ~9 simulated seconds): a daemon thread left inside MuJoCo when the interpreter exits
            # segfaults the process (seen as exit status -11 from `fp3 view` stopped right after it started).
            self._thread.join(timeout=VIEWER_THREAD_JOIN_S)
            if self._thread.is_alive():
                log.warning("viewer: its thread did not stop within %.0f s", VIEWER_THREAD_JOIN_S)
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> LiveViewer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # The loop's side ------------------------------------------------------------------------------

    def publish(self, frame: ViewerFrame) -> None:
        """Hand a frame to the viewer. Never blocks; a stale frame waiting to be drawn is dropped."""
        self.queue.put(frame)

    def attach_teleop(self, teleop: TeleopControls) -> None:
        """Add the browser-teleop widgets, wired to ``teleop``; call before :meth:`start`.

        The gizmo (``/teleop/target``) is the flange target ``T_base_flange`` in the base frame: each drag
        calls ``teleop.set_target(T)``. Whenever ``teleop.revision`` changes (a reset before each demo, a
        re-anchor) the viewer thread puts the gizmo back on ``teleop.gizmo_pose()`` (and the slider and the
        toggle on the agent's state); until the first pose is known the gizmo is hidden. The gripper slider
        calls ``set_gripper``, "Move" ``set_enabled``, Success / Failure ``end_episode(True / False)``, Discard
        ``discard()``, and "Gizmo to gripper" ``reanchor()`` when the teleoperator has one. Start / Pause /
        Stop are left out (the teleoperator drives the episode); E-STOP stays and goes to ``on_command``.

        All callbacks run in viser's threads and only hand values to ``teleop`` (which is thread-safe); the
        control loop is never blocked by the page.
        """
        if self.server is not None:
            raise RuntimeError("LiveViewer.attach_teleop must be called before start()")
        missing = [
            name
            for name in ("set_target", "set_gripper", "set_enabled", "end_episode", "discard", "gizmo_pose")
            if not callable(getattr(teleop, name, None))
        ]
        if missing or not hasattr(teleop, "revision"):
            raise TypeError(
                f"attach_teleop: {type(teleop).__name__} lacks {', '.join(missing) or 'revision'} "
                "(see viewer.server.TeleopControls)"
            )
        self._teleop = teleop

    def wait_until_ready(self, timeout: float = 30.0) -> bool:
        """Block until the robot meshes are in the scene (they load in the viewer thread)."""
        return self._robot_ready.wait(timeout)

    @property
    def update_hz(self) -> float:
        """Frames drawn per second over the recent window."""
        return _rate(self._update_times)

    @property
    def cloud_hz(self) -> float:
        """Cloud updates sent per second over the recent window."""
        return _rate(self._cloud_times)

    # Scene ----------------------------------------------------------------------------------------

    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+z")
        # No HDRI environment: the browser keeps its canvas nearly transparent until the HDRI is decoded,
        # which
        # a busy software-GL browser (headless, no GPU) may not get to while the scene streams; the default
        # lights are enough for a robot and point clouds.
        scene.configure_environment_map(hdri=None)
        scene.add_grid(
            "/grid", width=1.6, height=1.6, cell_size=0.1, section_size=0.5, position=(0.4, 0.0, 0.0)
        )
        self._flange = scene.add_frame("/flange", axes_length=0.08, axes_radius=0.004, visible=False)
        self._chunk_done = None
        self._chunk_todo = None
        self._chunk_axes = None
        self._chunk_grip = None

        @self.server.on_client_connect
        def _(client) -> None:  # noqa: ANN001
            # Look at the table from the front-left, where the third-person camera stands.
            client.camera.position = (1.25, 0.8, 0.8)
            client.camera.look_at = (0.45, 0.0, 0.15)
            client.camera.up_direction = (0.0, 0.0, 1.0)

    def _load_robot(self) -> None:
        from viewer.robot_model import RobotModel

        self._robot_model = RobotModel()
        scene = self.server.scene
        for i, mesh in enumerate(self._robot_model.meshes):
            if mesh.body not in self._bodies:
                self._bodies[mesh.body] = scene.add_frame(f"/robot/{mesh.body}", show_axes=False)
            scene.add_mesh_simple(
                f"/robot/{mesh.body}/mesh{i}",
                mesh.vertices,
                mesh.faces,
                color=mesh.rgb,
                flat_shading=False,
                cast_shadow=False,
                receive_shadow=False,
            )
        _ = self._robot_model.finger_table
        self._robot_visible(self._robot_box.value)

    def _robot_visible(self, visible: bool) -> None:
        for handle in self._bodies.values():
            handle.visible = visible

    # GUI ------------------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        teleop = self._teleop is not None
        run_buttons: list[tuple[CommandKind, object]] = []
        with gui.add_folder("Episode"):
            # with a teleoperator the instruction comes from the collection plan: shown, not edited
            self._instruction = gui.add_text("Instruction", self.config.instruction, disabled=teleop)
            if not teleop:
                self._start_btn = gui.add_button("Start", color="green", hint="start (or resume) the episode")
                self._pause_btn = gui.add_button("Pause", hint="hold the pose; Start resumes")
                self._stop_btn = gui.add_button("Stop", hint="end the episode and hold the pose")
                run_buttons = [
                    ("start", self._start_btn),
                    ("pause", self._pause_btn),
                    ("stop", self._stop_btn),
                ]
            self._estop_btn = gui.add_button(
                "EMERGENCY STOP",
                color="red",
                hint="latch the robot's stop: every command is refused until restart",
            )
            self._readout = gui.add_markdown(self._status_markdown(ViewerStatus()))
        for kind, button in (*run_buttons, ("estop", self._estop_btn)):
            button.on_click(self._make_handler(kind))
        self._build_display_gui()

    def _build_display_gui(self) -> None:
        """The "Display" folder: per-camera cloud toggles, colour mode, point size, robot and chunk toggles."""
        gui = self.server.gui
        with gui.add_folder("Display"):
            self._camera_boxes = {
                role.value: gui.add_checkbox(f"{role.value} cloud", True) for role in CameraRole
            }
            self._colour = gui.add_dropdown(
                "Colour",
                ("true", "tint"),
                initial_value=self.config.colour_mode,
                hint="true colour or one tint per camera",
            )
            self._point_size = gui.add_slider("Point size (mm)", 0.5, 10.0, 0.5, self.config.point_size_mm)
            self._robot_box = gui.add_checkbox("Robot", self.config.draw_robot)
            self._chunk_box = gui.add_checkbox("Action chunk", True)
            self._extra_display_widgets()

        for role, box in self._camera_boxes.items():
            box.on_update(self._make_toggle(role))

        @self._colour.on_update
        def _(_event) -> None:  # noqa: ANN001
            self._redraw_clouds()

        @self._point_size.on_update
        def _(_event) -> None:  # noqa: ANN001
            for handle in list(self._clouds.values()):
                handle.point_size = self._point_size.value / 1000.0

        @self._robot_box.on_update
        def _(_event) -> None:  # noqa: ANN001
            self._robot_visible(self._robot_box.value)

        @self._chunk_box.on_update
        def _(_event) -> None:  # noqa: ANN001
            self._chunk_visible(self._chunk_box.value)

    def _extra_display_widgets(self) -> None:
        """More widgets at the end of the "Display" folder (none here; the replay viewer adds its own)."""

    def _chunk_visible(self, visible: bool) -> None:
        for handle in (self._chunk_done, self._chunk_todo, self._chunk_axes, self._chunk_grip):
            if handle is not None:
                handle.visible = visible

    def _build_teleop(self, teleop: TeleopControls) -> None:
        from viser import TransformControlsEvent

        scene, gui = self.server.scene, self.server.gui
        # Drawn over the robot (no depth test) so it can be grabbed inside the gripper; hidden until the
        # viewer thread has put it on the flange (the first tick of a demo).
        gizmo = scene.add_transform_controls(
            GIZMO_NAME, scale=0.3, line_width=3.0, depth_test=False, visible=False
        )
        reanchor = getattr(teleop, "reanchor", None)
        with gui.add_folder("Teleop"):
            gui.add_markdown(
                "Drag the gizmo: the gripper follows it (at most 7.5 cm and 0.15 rad per tick, through the "
                "safety box). **Move** off holds the robot still."
            )
            move = gui.add_checkbox("Move", bool(getattr(teleop, "enabled", True)), hint="the clutch")
            gripper = gui.add_slider("Gripper", 0.0, 1.0, 0.01, 0.0, hint="0 open, 1 closed")
            reanchor_btn = None
            if callable(reanchor):
                reanchor_btn = gui.add_button(
                    "Gizmo to gripper", hint="drop the goal (the robot holds) and put the gizmo on the flange"
                )
            success = gui.add_button("Success", color="green", hint="end the demo: success")
            failure = gui.add_button("Failure", color="orange", hint="end the demo: failure")
            discard = gui.add_button("Discard", color="gray", hint="end the demo and throw it away")

        # async: awaited on viser's event loop in arrival order, so a fast drag never lands an older pose last
        @gizmo.on_update
        async def _(event: TransformControlsEvent) -> None:
            try:
                teleop.set_target(_pose_from_wxyz_xyz(event.target.wxyz, event.target.position))
            except Exception:  # noqa: BLE001 - a bad pose must not kill viser's loop; the robot holds
                log.exception("viewer: the gizmo pose was refused")

        # Sync callbacks run in a thread pool (possibly out of order): read the handle, which viser has
        # already set to the newest value, rather than the event. Server-side assignments (the re-sync
        # below) call them at once in the assigning thread, which _syncing_teleop marks.
        @gripper.on_update
        def _(_event: object) -> None:
            if not self._syncing_teleop:
                _guard(teleop.set_gripper, float(gripper.value), "gripper slider")

        @move.on_update
        def _(_event: object) -> None:
            if not self._syncing_teleop:
                _guard(teleop.set_enabled, bool(move.value), "move toggle")

        if reanchor_btn is not None:
            reanchor_btn.on_click(lambda _e: _guard(reanchor, None, "gizmo to gripper"))
        success.on_click(lambda _e: _guard(teleop.end_episode, True, "success"))
        failure.on_click(lambda _e: _guard(teleop.end_episode, False, "failure"))
        discard.on_click(lambda _e: _guard(teleop.discard, None, "discard"))
        self.teleop_widgets = TeleopWidgets(gizmo, gripper, move, reanchor_btn, success, failure, discard)

    def _sync_teleop(self) -> None:
        """Put the gizmo (and the slider, the toggle) back where the teleoperator is, once per revision."""
        teleop, widgets = self._teleop, self.teleop_widgets
        if teleop is None or widgets is None:
            return
        revision = teleop.revision  # read before the pose: a reset in between shows up next time
        if revision == self._teleop_revision:
            return
        T = teleop.gizmo_pose()
        if T is None:
            return  # reset, and the loop has not ticked since: the flange pose is not known yet
        wxyz, xyz = _wxyz_xyz(T)
        gizmo = widgets.gizmo
        with self.server.atomic():
            gizmo.wxyz, gizmo.position = wxyz, xyz
            gizmo.visible = True
        target = getattr(teleop, "gripper_target", None)
        g = target() if callable(target) else None
        self._syncing_teleop = True
        try:
            if g is not None:
                widgets.gripper.value = float(min(max(g, 0.0), 1.0))
            enabled = getattr(teleop, "enabled", None)
            if isinstance(enabled, bool):
                widgets.move.value = enabled
        finally:
            self._syncing_teleop = False
        self._teleop_revision = revision
        self.teleop_syncs += 1

    def _make_handler(self, kind: CommandKind) -> Callable[[object], None]:
        def handler(_event: object) -> None:
            command = ViewerCommand(kind=kind, instruction=str(self._instruction.value))
            self.commands.append(command)
            log.info("viewer: %s pressed", kind)
            if self.on_command is not None:
                try:
                    self.on_command(command)
                except Exception:  # noqa: BLE001 - a failing callback must not kill viser's thread
                    log.exception("viewer: the %s handler failed", kind)

        return handler

    def _make_toggle(self, role: str) -> Callable[[object], None]:
        def toggle(_event: object) -> None:
            handle = self._clouds.get(role)
            if handle is not None:
                handle.visible = bool(self._camera_boxes[role].value)

        return toggle

    # Drawing thread -------------------------------------------------------------------------------

    def _prepare_robot(self) -> None:
        """Load the robot meshes into the scene (in the viewer thread: it takes a few seconds)."""
        if self.config.draw_robot:
            try:
                self._load_robot()
            except Exception:  # noqa: BLE001 - the viewer works without the meshes
                log.exception("viewer: could not load the robot meshes; drawing without them")
        self._robot_ready.set()

    def _run(self) -> None:
        self._prepare_robot()
        min_dt = 1.0 / self.config.max_update_hz
        last = 0.0
        while self._running.is_set():
            frame = self.queue.get_latest(timeout=0.1 if self._teleop is not None else 0.25)
            if self._teleop is not None:
                try:
                    self._sync_teleop()
                except Exception:  # noqa: BLE001 - the viewer keeps drawing; the gizmo stays where it is
                    log.exception("viewer: could not re-place the teleop gizmo")
            if frame is None:
                continue
            wait = last + min_dt - time.monotonic()
            if wait > 0:
                time.sleep(wait)
                newer = self.queue.get_latest(timeout=0)
                frame = newer or frame
            last = time.monotonic()
            try:
                self._apply(frame)
            except Exception:  # noqa: BLE001 - a bad frame must not stop the viewer
                log.exception("viewer: could not draw a frame")

    def _apply(self, frame: ViewerFrame) -> None:
        now = time.monotonic()
        with self.server.atomic():
            obs = frame.observation
            if obs is not None:
                self._draw_robot(obs)
                self._draw_cameras(obs)
                if frame.clouds or now - self._last_cloud_t >= 1.0 / self.config.max_cloud_hz:
                    self._draw_clouds(obs, frame.clouds)
                    self._last_cloud_t = now
                    self._cloud_times.append(now)
            elif frame.clouds:
                self._latest_clouds = {k: np.asarray(v, dtype=np.float32) for k, v in frame.clouds.items()}
                self._redraw_clouds()
            if frame.chunk is not None:
                self._draw_chunk(frame.chunk)
        if frame.status is not None and (now - self._last_status_t > 0.2 or frame.status.state != "running"):
            self._readout.content = self._status_markdown(frame.status)
            self._last_status_t = now
        self._update_times.append(now)
        self.frames_applied += 1

    def _draw_robot(self, obs: Observation) -> None:
        state = obs.robot
        self._pose_robot(state.T_base_flange, state.joint_positions, state.gripper_position)

    def _pose_robot(
        self, T_base_flange: FloatArray, joint_positions: FloatArray | None, gripper_position: float
    ) -> None:
        """Put the flange frame at ``T_base_flange`` and, given joint positions (7, rad), the meshes there."""
        self._flange.wxyz, self._flange.position = _wxyz_xyz(T_base_flange)
        self._flange.visible = True
        if self._robot_model is None or not self._bodies or joint_positions is None:
            return
        poses = self._robot_model.body_poses(joint_positions, gripper_position)
        for body, handle in self._bodies.items():
            handle.wxyz, handle.position = _wxyz_xyz(poses[body])

    def _draw_cameras(self, obs: Observation) -> None:
        for role, T in obs.T_base_cam.items():
            frame = obs.frames.get(role)
            if frame is None and role.value not in self._frustums:
                continue
            self._draw_frustum(role.value, T, None if frame is None else frame.K, frame)

    def _draw_frustum(self, key: str, T_base_cam: FloatArray, K: FloatArray | None, size: object) -> None:
        """Place camera ``key``'s frustum at ``T_base_cam`` (OpenCV camera frame); the first call, with ``K``
        and ``size`` (anything with ``width`` and ``height`` in pixels), creates it."""
        wxyz, xyz = _wxyz_xyz(T_base_cam)
        if key in self._frustums:
            handle = self._frustums[key]
            handle.wxyz, handle.position = wxyz, xyz
            return
        if K is None or size is None:
            return
        fov = 2.0 * math.atan(0.5 * size.height / K[1, 1])
        self._frustums[key] = self.server.scene.add_camera_frustum(
            f"/cameras/{key}",
            fov=fov,
            aspect=size.width / size.height,
            scale=0.06,
            thickness=0.002,
            color=CAMERA_TINTS.get(key, (20, 20, 20)),
            wxyz=wxyz,
            position=xyz,
        )

    def _draw_clouds(self, obs: Observation, clouds: Mapping[str, npt.ArrayLike] | None) -> None:
        now = time.monotonic()
        if clouds:
            self._latest_clouds = {k: np.asarray(v, dtype=np.float32) for k, v in clouds.items()}
            self._policy_clouds_t = now
        elif now - self._policy_clouds_t < POLICY_CLOUD_HOLD_S:
            return  # keep showing what the policy saw; it sends new clouds with every chunk
        else:
            self._latest_clouds = {
                role.value: display_cloud(
                    frame, obs.T_base_cam[role], max_points=self.config.max_points_per_camera
                )
                for role, frame in obs.frames.items()
                if role in obs.T_base_cam
            }
        self._redraw_clouds()

    def _redraw_clouds(self) -> None:
        with self._lock:
            for role, cloud in self._latest_clouds.items():
                points = np.ascontiguousarray(cloud[:, :3], dtype=np.float32)
                if self._colour.value == "tint":
                    colors = np.array(CAMERA_TINTS.get(role, (200, 200, 200)), dtype=np.uint8)
                    colors = np.broadcast_to(colors, points.shape).copy()
                else:
                    colors = (np.clip(cloud[:, 3:6], 0.0, 1.0) * 255).astype(np.uint8)
                handle = self._clouds.get(role)
                if handle is None or len(handle.points) != len(points):
                    if handle is not None:
                        handle.remove()
                    box = self._camera_boxes.get(role)
                    self._clouds[role] = self.server.scene.add_point_cloud(
                        f"/clouds/{role}",
                        points,
                        colors,
                        point_size=self._point_size.value / 1000.0,
                        point_shape="rounded",
                        precision="float32",
                        visible=True if box is None else bool(box.value),
                    )
                else:
                    handle.points = points
                    handle.colors = colors
            self.clouds_applied += 1

    def _draw_chunk(self, chunk: ChunkView) -> None:
        T = np.asarray(chunk.T_base_flange, dtype=np.float64)
        p = T[:, :3, 3]
        n = len(p)
        k = int(np.clip(chunk.executed, 0, n))
        segments = np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)
        seg_colors = np.empty((n - 1, 2, 3), dtype=np.uint8)
        t = np.linspace(0.0, 1.0, n)
        timec = _time_colours(t)
        seg_colors[:, 0] = timec[:-1]
        seg_colors[:, 1] = timec[1:]
        done = slice(0, max(k - 1, 0))
        seg_colors[done] = EXECUTED_RGB
        scene = self.server.scene
        visible = bool(self._chunk_box.value)
        if self._chunk_todo is None:
            self._chunk_todo = scene.add_line_segments(
                "/chunk/curve", segments, seg_colors, thickness=4.0, thickness_units="screen", visible=visible
            )
        else:
            self._chunk_todo.points = segments
            self._chunk_todo.colors = seg_colors
        quats = Rotation.from_matrix(T[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
        scales = np.where(np.arange(n) < k, 0.5, 1.0).astype(np.float32)
        if self._chunk_axes is None:
            self._chunk_axes = scene.add_batched_axes(
                "/chunk/frames", quats, p, scales, axes_length=0.03, axes_radius=0.002, visible=visible
            )
        else:
            self._chunk_axes.batched_wxyzs = quats
            self._chunk_axes.batched_positions = p
            self._chunk_axes.batched_scales = scales
        g = np.clip(np.asarray(chunk.gripper, dtype=np.float64), 0.0, 1.0)[:, None]
        gcol = ((1 - g) * GRIPPER_OPEN_RGB + g * GRIPPER_CLOSED_RGB).astype(np.uint8)
        gcol[:k] = EXECUTED_RGB
        if self._chunk_grip is None:
            self._chunk_grip = scene.add_point_cloud(
                "/chunk/gripper",
                p.astype(np.float32),
                gcol,
                point_size=0.012,
                point_shape="circle",
                precision="float32",
                visible=visible,
            )
        else:
            self._chunk_grip.points = p.astype(np.float32)
            self._chunk_grip.colors = gcol
        self._gripper_text = (
            f"gripper command: next {float(g[min(k, n - 1), 0]):.2f}, end {float(g[-1, 0]):.2f}"
        )
        self.chunks_applied += 1

    def _status_markdown(self, status: ViewerStatus) -> str:
        lines = [
            f"**State:** {status.state}" + (f" ({status.mode})" if status.mode else ""),
            f"control {status.control_hz:.1f} Hz · inference {status.inference_ms:.0f} ms · "
            f"clouds {self.cloud_hz:.1f} Hz",
            f"tick {status.tick}",
        ]
        gripper = getattr(self, "_gripper_text", "")
        if gripper:
            lines.append(gripper)
        if status.message:
            lines.append(f"**{status.message}**")
        return "  \n".join(lines)


def exposure_warning(host: str, port: int) -> str | None:
    """The warning to print when ``host`` exposes the viewer beyond this machine, else None."""
    if host in ("127.0.0.1", "localhost", "::1"):
        return None
    return (
        f"the viewer listens on {host}:{port}: anyone who can reach this port sees the cameras and can press "
        "the "
        "robot's controls (Start, Stop). Bind 127.0.0.1 (the default) unless you need remote viewing."
    )


def _guard(fn: Callable[..., object], arg: object, what: str) -> None:
    """Call a teleop method from viser's thread; a failure is logged, never raised into viser."""
    try:
        fn() if arg is None else fn(arg)
    except Exception:  # noqa: BLE001
        log.exception("viewer: the %s handler failed", what)


def _pose_from_wxyz_xyz(wxyz: npt.ArrayLike, xyz: npt.ArrayLike) -> FloatArray:
    """The 4x4 pose of a viser node (quaternion w, x, y, z and position, metres); the quaternion is normalised."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return T


def _wxyz_xyz(T: FloatArray) -> tuple[np.ndarray, np.ndarray]:
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return np.array([w, x, y, z]), np.asarray(T[:3, 3], dtype=np.float64).copy()


def _time_colours(t: npt.NDArray[np.float64]) -> npt.NDArray[np.uint8]:
    """Colours (N, 3) for times ``t`` in [0, 1] along :data:`_TIME_STOPS`."""
    s = np.linspace(0.0, 1.0, len(_TIME_STOPS))
    return np.stack([np.interp(t, s, _TIME_STOPS[:, c]) for c in range(3)], axis=1).astype(np.uint8)


def _rate(times: deque[float]) -> float:
    if len(times) < 2:
        return 0.0
    span = times[-1] - times[0]
    return (len(times) - 1) / span if span > 0 else 0.0
