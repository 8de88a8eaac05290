"""Browsing recorded episodes in the viewer (``fp3 view``): an episode list, a timeline, play/pause.

The replay viewer is the live viewer's scene (:class:`viewer.server.LiveViewer`: clouds per camera, the Panda
+ 2F-85, the flange frame, camera frustums, the action chunk, the display toggles) driven by a timeline
instead of a control loop. It knows nothing of file formats: the caller hands it a list of
:class:`EpisodeEntry`, each of which opens an :class:`Episode` that returns one :class:`EpisodeStep` (plain
arrays, base frame: x forward, y left, z up, metres) per control step. ``fp3.data.replay`` makes them from
raw episodes, converted files and eval rollouts.

What a step shows: the clouds of each view, the robot at its recorded joint positions, the recorded action
(a flange frame at the target pose and a dot coloured by the gripper command: green open, magenta closed),
and, for a policy rollout, the chunk being executed (indices before the one sent at this step in grey).
The side panel shows the instruction, the success flag and a readout of the step.

Threads: viser's callbacks only record what was asked (an episode, a step, play or pause) and wake the
player thread, which opens episodes, reads steps (a small cache keeps recent ones) and draws them. Playback
keeps to the wall clock at ``play_hz`` (15 Hz, the control rate): when a step takes longer to read than a
tick, steps are skipped rather than the episode slowed down.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import numpy as np
import numpy.typing as npt

from robot.geometry import FloatArray
from viewer.server import GRIPPER_CLOSED_RGB, GRIPPER_OPEN_RGB, ChunkView, LiveViewer, ViewerConfig, _wxyz_xyz

log = logging.getLogger(__name__)

#: the control rate episodes are recorded at (DESIGN: 15 Hz)
PLAY_HZ = 15.0


@dataclasses.dataclass(frozen=True)
class StepCamera:
    """A camera at one step: its pose ``T_base_cam`` (4, 4; OpenCV camera frame), intrinsics K (3, 3) and the
    image size (px) K is for."""

    T_base_cam: FloatArray
    K: FloatArray
    width: int
    height: int


@dataclasses.dataclass(frozen=True)
class EpisodeStep:
    """What the viewer draws for one step of an episode (base frame, metres).

    Attributes:
        clouds: per view (``wrist``, ``third_person``), the (N, 6) float32 cloud: xyz + rgb in [0, 1].
        T_base_flange: (4, 4) the recorded flange pose.
        gripper_position: the recorded gripper position in [0, 1] (0 open).
        joint_positions: (7,) rad, or None when the file has none (only the flange frame is drawn then).
        action_T_base_flange: (4, 4) the recorded action's flange target, or None.
        action_gripper: the recorded action's gripper command in [0, 1], or None.
        chunk: the predicted chunk being executed at this step (rollouts), or None.
        cameras: per view, where the camera was.
        note: one line about this step (``hold``, which chunk index ran, a missing frame).
    """

    clouds: Mapping[str, npt.NDArray[np.float32]]
    T_base_flange: FloatArray
    gripper_position: float
    joint_positions: FloatArray | None = None
    action_T_base_flange: FloatArray | None = None
    action_gripper: float | None = None
    chunk: ChunkView | None = None
    cameras: Mapping[str, StepCamera] = dataclasses.field(default_factory=dict)
    note: str = ""


class Episode(Protocol):
    """One open episode. ``length`` steps at the control rate; ``success`` None when unknown; ``summary``
    a few markdown lines (what the file is, how its clouds were made)."""

    length: int
    instruction: str
    success: bool | None
    summary: str

    def step(self, t: int) -> EpisodeStep: ...

    def close(self) -> None: ...


@dataclasses.dataclass(frozen=True)
class EpisodeEntry:
    """An episode of the list: its name (shown in the list), how to open it, and its success flag if known
    before opening (for the list's label)."""

    name: str
    open: Callable[[], Episode]
    success: bool | None = None


def entry_label(index: int, entry: EpisodeEntry) -> str:
    """The episode list's text for ``entry`` (unique: it starts with the 1-based index)."""
    flag = {True: "success", False: "failure", None: "?"}[entry.success]
    return f"{index + 1}. {entry.name} [{flag}]"


def success_text(success: bool | None) -> str:
    return {True: "**SUCCESS**", False: "**FAILURE**", None: "unknown"}[success]


class ReplayViewer(LiveViewer):
    """A viser server that plays recorded episodes.

    Args:
        entries: the episodes to browse, in list order (at least one).
        config: what to bind and how to draw (the live viewer's settings).
        play_hz: playback rate (steps per second).
        cache_steps: steps of the current episode kept in memory (scrubbing back is then instant).
    """

    def __init__(
        self,
        entries: Sequence[EpisodeEntry],
        config: ViewerConfig | None = None,
        *,
        play_hz: float = PLAY_HZ,
        cache_steps: int = 64,
    ) -> None:
        if not entries:
            raise ValueError("ReplayViewer needs at least one episode")
        if play_hz <= 0:
            raise ValueError(f"play_hz must be > 0, got {play_hz}")
        super().__init__(config)
        self.entries = list(entries)
        self.labels = [entry_label(i, e) for i, e in enumerate(self.entries)]
        self.play_hz = float(play_hz)
        self._cache: OrderedDict[int, EpisodeStep] = OrderedDict()
        self._cache_steps = max(1, int(cache_steps))
        self._wake = threading.Event()
        self._state = threading.Lock()
        self._want_episode = 0
        self._want_step = 0
        self._playing = False
        self._anchor = (0, 0.0)  # (step, monotonic time) playback counts from
        self._setting_widget = False
        self.episode: Episode | None = None
        self.episode_index = -1
        #: (episode index, step) last drawn; (-1, -1) before the first
        self.shown = (-1, -1)
        self.steps_drawn = 0
        self.open_error = ""

    # The page's side -------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Episodes"):
            self._episode_list = gui.add_dropdown("Episode", self.labels, initial_value=self.labels[0])
            self._prev_btn = gui.add_button("Previous episode")
            self._next_btn = gui.add_button("Next episode")
            self._episode_info = gui.add_markdown("")
        with gui.add_folder("Timeline"):
            self._timeline = gui.add_slider("Step", 0, 1, 1, 0, hint="the control step (15 per second)")
            self._play_btn = gui.add_button("Play", color="green", hint="play at 15 Hz from this step")
            self._pause_btn = gui.add_button("Pause", hint="stop at this step")
            self._step_info = gui.add_markdown("")
        self._build_display_gui()

        @self._episode_list.on_update
        def _(_event: object) -> None:
            if not self._setting_widget:
                self.select_episode(self.labels.index(self._episode_list.value))

        self._prev_btn.on_click(lambda _e: self.select_episode(max(self._want_episode - 1, 0)))
        self._next_btn.on_click(
            lambda _e: self.select_episode(min(self._want_episode + 1, len(self.entries) - 1))
        )

        @self._timeline.on_update
        def _(_event: object) -> None:
            if not self._setting_widget:
                self.seek(round(self._timeline.value))

        self._play_btn.on_click(lambda _e: self.play())
        self._pause_btn.on_click(lambda _e: self.pause())

        @self._action_box.on_update
        def _(_event: object) -> None:
            self._action_frame.visible = self._action_dot.visible = bool(self._action_box.value)

    def _extra_display_widgets(self) -> None:
        self._action_box = self.server.gui.add_checkbox(
            "Recorded action", True, hint="the recorded flange target (frame) and gripper command (dot)"
        )

    def _build_scene(self) -> None:
        super()._build_scene()
        scene = self.server.scene
        self._action_frame = scene.add_frame(
            "/action/target", axes_length=0.05, axes_radius=0.006, visible=False
        )
        self._action_dot = scene.add_point_cloud(
            "/action/gripper",
            np.zeros((1, 3), np.float32),
            np.zeros((1, 3), np.uint8),
            point_size=0.02,
            point_shape="circle",
            visible=False,
        )

    # Requests (thread-safe; from the page's callbacks or from code) ----------------------------------

    def select_episode(self, index: int) -> None:
        """Show episode ``index`` (of :attr:`entries`) from its first step, paused."""
        if not 0 <= index < len(self.entries):
            raise IndexError(f"episode {index} out of range [0, {len(self.entries)})")
        with self._state:
            self._want_episode = index
            self._want_step = 0
            self._playing = False
        self._wake.set()

    def seek(self, step: int) -> None:
        """Show ``step`` of the current episode (clipped to its range); while playing, play on from there."""
        with self._state:
            last = (self.episode.length - 1) if self.episode is not None else 0
            self._want_step = int(min(max(step, 0), max(last, 0)))
            self._anchor = (self._want_step, time.monotonic())
        self._wake.set()

    def play(self) -> None:
        """Play from the current step at :attr:`play_hz` (from the start when at the last step)."""
        with self._state:
            last = (self.episode.length - 1) if self.episode is not None else 0
            start = 0 if self._want_step >= last else self._want_step
            self._want_step = start
            self._anchor = (start, time.monotonic())
            self._playing = True
        self._wake.set()

    def pause(self) -> None:
        with self._state:
            self._playing = False
        self._wake.set()

    @property
    def playing(self) -> bool:
        return self._playing

    def wait_shown(self, episode: int, step: int, timeout: float = 30.0) -> bool:
        """Block until step ``step`` of episode ``episode`` has been drawn."""
        deadline = time.monotonic() + timeout
        while self.shown != (episode, step):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    # The player thread ------------------------------------------------------------------------------

    def _run(self) -> None:
        self._prepare_robot()
        period = 1.0 / self.play_hz
        while self._running.is_set():
            self._wake.wait(timeout=period / 2 if self._playing else 0.25)
            self._wake.clear()
            try:
                self._tick()
            except Exception:
                log.exception("viewer: could not show the step")
                with self._state:
                    self._playing = False
                    self.shown = (self._want_episode, self._want_step)  # do not retry it in a loop
                time.sleep(0.2)

    def _tick(self) -> None:
        with self._state:
            want_episode = self._want_episode
        if want_episode != self.episode_index:
            self._open(want_episode)
        if self.episode is None:
            return
        last = self.episode.length - 1
        with self._state:
            if self._playing:
                start, t0 = self._anchor
                target = start + int((time.monotonic() - t0) * self.play_hz)
                if target >= last:
                    target, self._playing = last, False
                self._want_step = target
            step = self._want_step
        if (self.episode_index, step) == self.shown:
            return
        self._set_widget(self._timeline, step)
        self._draw_step(step)

    def _open(self, index: int) -> None:
        if self.episode is not None:
            self.episode.close()
        self.episode, self.episode_index = None, index
        self._cache.clear()
        entry = self.entries[index]
        self._set_widget(self._episode_list, self.labels[index])
        try:
            self.episode = entry.open()
        except Exception as e:
            log.exception("viewer: could not open %s", entry.name)
            self.open_error = f"{entry.name}: {e}"
            self._episode_info.content = f"**Could not open this episode:** {e}"
            return
        self.open_error = ""
        ep = self.episode
        self._timeline.max = max(ep.length - 1, 1)
        self._set_widget(self._timeline, 0)
        lines = [
            f"**Instruction:** {ep.instruction or '(none)'}",
            f"**Outcome:** {success_text(ep.success)}",
            f"{ep.length} steps ({ep.length / self.play_hz:.1f} s at {self.play_hz:g} Hz)",
        ]
        if ep.summary:
            lines.append(ep.summary)
        self._episode_info.content = "  \n".join(lines)

    def _set_widget(self, handle: object, value: object) -> None:
        """Set a widget from the server without its callback taking it for a request from the page."""
        self._setting_widget = True
        try:
            handle.value = value
        finally:
            self._setting_widget = False

    def _step(self, t: int) -> EpisodeStep:
        step = self._cache.get(t)
        if step is None:
            assert self.episode is not None
            step = self.episode.step(t)
            self._cache[t] = step
            while len(self._cache) > self._cache_steps:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(t)
        return step

    def _draw_step(self, t: int) -> None:
        step = self._step(t)
        show_action = bool(self._action_box.value)
        with self.server.atomic():
            self._pose_robot(step.T_base_flange, step.joint_positions, step.gripper_position)
            if self._bodies:
                self._robot_visible(bool(self._robot_box.value) and step.joint_positions is not None)
            for role, cam in step.cameras.items():
                self._draw_frustum(role, cam.T_base_cam, cam.K, cam)
            self._latest_clouds = {k: np.asarray(v, dtype=np.float32) for k, v in step.clouds.items()}
            self._redraw_clouds()
            for role, handle in self._clouds.items():
                box = self._camera_boxes.get(role)
                handle.visible = role in step.clouds and (box is None or bool(box.value))
            if step.action_T_base_flange is not None:
                wxyz, xyz = _wxyz_xyz(np.asarray(step.action_T_base_flange, np.float64))
                self._action_frame.wxyz, self._action_frame.position = wxyz, xyz
                g = float(np.clip(step.action_gripper if step.action_gripper is not None else 0.0, 0.0, 1.0))
                self._action_dot.points = xyz[None].astype(np.float32)
                self._action_dot.colors = ((1 - g) * GRIPPER_OPEN_RGB + g * GRIPPER_CLOSED_RGB)[None].astype(
                    np.uint8
                )
            self._action_frame.visible = self._action_dot.visible = (
                show_action and step.action_T_base_flange is not None
            )
            if step.chunk is not None:
                self._draw_chunk(step.chunk)
                self._chunk_visible(bool(self._chunk_box.value))
            else:
                self._chunk_visible(False)
        self._step_info.content = self._step_markdown(t, step)
        self.shown = (self.episode_index, t)
        self.steps_drawn += 1
        self.frames_applied += 1

    def _step_markdown(self, t: int, step: EpisodeStep) -> str:
        assert self.episode is not None
        lines = [f"**Step** {t} / {self.episode.length - 1} · {t / self.play_hz:.2f} s"]
        lines.append(f"gripper {step.gripper_position:.2f}")
        if step.action_gripper is not None:
            lines[-1] += f" · command {step.action_gripper:.2f}"
        if step.chunk is not None:
            lines.append(f"chunk {step.chunk.chunk_id}, index {step.chunk.executed} sent")
        if step.note:
            lines.append(step.note)
        return "  \n".join(lines)
