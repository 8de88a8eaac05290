"""A run session: the runner, the live viewer and the optional recorder wired together.

The viewer's controls act on the runner from viser's thread: Start begins (or resumes) an episode with the
text box's instruction, Pause holds the pose, Stop ends the episode, EMERGENCY STOP latches the robot's stop
(released only by restarting ``fp3 run``). Between episodes the session keeps the viewer live at a few Hz.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from fp3.runner.chunk import PlannedChunk
from fp3.runner.loop import EpisodeResult, Runner, RunnerConfig, TickRecord
from fp3.runner.recording import RolloutRecorder
from robot.chunk import ChunkPolicy
from robot.env import RobotEnv
from robot.progress import Progress
from robot.types import Observation

log = logging.getLogger(__name__)


class RunSession:
    """Runs episodes of a policy with an optional viewer and recorder.

    Args:
        env: a connected environment.
        policy: the chunk policy.
        config: chunk execution settings.
        viewer: a started ``viewer.server.LiveViewer`` (or None); its ``on_command`` is set to this session's.
        record_dir: record each rollout under this folder (raw episode layout); None records nothing.
        record_frames: with ``record_dir``, also store the camera frames.
        home_on_start: home the robot before each episode.
        robot_serial: recorded as DROID's ``robot_serial_number``.
        save_clouds: write the clouds each chunk was predicted from (the policy's input at its newest
            tick, per camera, base frame) under this folder, as ``episode_NNN/tickTTTTTT_ROLE.{ply,pcd}``;
            None saves none. A policy that is fed no clouds (the scripted one) leaves nothing to save.
        save_clouds_format: ``ply`` or ``pcd``.
        save_clouds_every: save the clouds of every this-many-th chunk (1: every chunk).
        progress: a status line per episode on stderr (ticks of ``max_steps``, the loop's rate, chunks, held
            ticks; redrawn on a terminal) and its summary when the episode ends; False prints neither.
    """

    def __init__(
        self,
        env: RobotEnv,
        policy: ChunkPolicy,
        config: RunnerConfig | None = None,
        *,
        viewer=None,  # noqa: ANN001 - viewer.server.LiveViewer; imported lazily
        record_dir: str | Path | None = None,
        record_frames: bool = True,
        home_on_start: bool = True,
        robot_serial: str = "",
        save_clouds: str | Path | None = None,
        save_clouds_format: str = "ply",
        save_clouds_every: int = 1,
        progress: bool = False,
    ) -> None:
        if save_clouds_format not in ("ply", "pcd"):
            raise ValueError(f"save_clouds_format must be ply or pcd, got {save_clouds_format!r}")
        if save_clouds_every < 1:
            raise ValueError(f"save_clouds_every must be >= 1, got {save_clouds_every}")
        self.env = env
        self.runner = Runner(env, policy, config, on_tick=self._on_tick)
        self.viewer = viewer
        if viewer is not None:
            viewer.on_command = self.handle_command
        self.record_dir = None if record_dir is None else Path(record_dir)
        self.record_frames = record_frames
        self.home_on_start = home_on_start
        self.robot_serial = robot_serial
        self.results: list[EpisodeResult] = []
        self.recordings: list[Path] = []
        self._start = threading.Event()
        self._quit = threading.Event()
        self._instruction = ""
        self._recorder: RolloutRecorder | None = None
        self.save_clouds = None if save_clouds is None else Path(save_clouds)
        self.save_clouds_format = save_clouds_format
        self.save_clouds_every = save_clouds_every
        self.saved_clouds: list[Path] = []
        self._cloud_folder: Path | None = None
        self._last_saved_chunk = 0
        self.progress = progress
        self._bar: Progress | None = None
        self._holds = 0

    # Controls ------------------------------------------------------------------------------------

    def handle_command(self, command) -> None:  # noqa: ANN001 - viewer.server.ViewerCommand
        kind = command.kind
        if kind == "estop":
            self.runner.emergency_stop("emergency stop pressed in the viewer")
        elif kind == "stop":
            self.runner.request_stop()
        elif kind == "pause":
            self.runner.request_pause()
        elif kind == "start":
            if self.runner.state == "paused":
                self.runner.request_resume()
            elif self.runner.state != "running":
                self._instruction = command.instruction
                self._start.set()

    def quit(self) -> None:
        """End the session after the current episode (stops it too)."""
        self._quit.set()
        self._start.set()
        self.runner.request_stop()

    # Episodes ------------------------------------------------------------------------------------

    def run_episode(self, instruction: str) -> EpisodeResult:
        """Home (if configured), then run one episode; records it if a record folder was given."""
        self.runner.request_resume()
        if self.home_on_start and not self.env.robot.safety.stopped:
            with self.runner._io_lock:
                self.env.reset()
        if self.record_dir is not None:
            self._recorder = RolloutRecorder(
                self.record_dir,
                cameras=[(str(c.serial), c.role.value) for c in self.env.cameras],
                task=instruction,
                mode=self.runner.config.mode,
                robot_serial=self.robot_serial,
                record_frames=self.record_frames,
                pred_horizon=self.runner.config.pred_horizon,
            )
        if self.save_clouds is not None:
            self._cloud_folder = self.save_clouds / f"episode_{len(self.results):03d}"
            self._cloud_folder.mkdir(parents=True, exist_ok=True)
            self._last_saved_chunk = 0
        self._bar = Progress(
            label="run", total=self.runner.config.max_steps, unit="ticks", enabled=self.progress
        )
        self._holds = 0
        try:
            result = self.runner.run_episode(instruction)
        finally:
            if self._recorder is not None:
                self.recordings.append(self._recorder.close())
                self._recorder = None
            bar, self._bar = self._bar, None
        rate = result.ticks / bar.elapsed_s if bar.elapsed_s > 0 else 0.0
        bar.close(
            f"episode {len(self.results) + 1}: {result.state}, {result.ticks} ticks at {rate:.1f} Hz, "
            f"{result.chunks} chunks, {result.holds} held ticks"
        )
        self.results.append(result)
        log.info(
            "episode: %s after %d ticks, %d chunks, %d held ticks",
            result.state,
            result.ticks,
            result.chunks,
            result.holds,
        )
        self._publish_idle()
        return result

    def serve(self, instruction: str, *, autostart: bool = True, linger: bool = True) -> None:
        """Run episodes: the first at once if ``autostart``, later ones when Start is pressed; returns on
        :meth:`quit`, or after the first episode when ``linger`` is off (or there is no viewer)."""
        if not self._start.is_set():  # a Start pressed already carries the page's instruction
            self._instruction = instruction
        if self.viewer is not None:
            self._publish_idle()
        self.runner.warm_up(instruction)
        if autostart:
            self._start.set()
        while not self._quit.is_set():
            if not self._start.is_set():
                self._publish_idle()
                self._start.wait(0.2)
                continue
            self._start.clear()
            if self._quit.is_set():
                break
            self.run_episode(self._instruction)
            if not linger or self.viewer is None:
                break

    # Hooks ---------------------------------------------------------------------------------------

    def _on_tick(self, record: TickRecord, obs: Observation, current: PlannedChunk | None) -> None:
        if self._recorder is not None:
            self._recorder.add_tick(
                obs,
                sent=record.report.action,
                requested=record.requested,
                chunk=current,
                chunk_id=record.chunk_id,
                chunk_index=record.chunk_index,
                hold=record.hold,
            )
        if current is not None:
            self._save_chunk_clouds(current)
        if self._bar is not None:
            self._holds += bool(record.hold)
            elapsed = self._bar.elapsed_s
            rate = (record.tick + 1) / elapsed if elapsed > 0 else 0.0
            self._bar.set(
                record.tick + 1, note=f"{rate:.1f} Hz, chunk {record.newest_chunk_id}, {self._holds} held"
            )
        if self.viewer is not None:
            self.viewer.publish(viewer_frame(self.runner, record, obs, current))

    def _save_chunk_clouds(self, current: PlannedChunk) -> None:
        """Write a chunk's input clouds once, on the first tick it is current (chunk ids count from 1)."""
        folder = self._cloud_folder
        if folder is None or current.chunk_id <= self._last_saved_chunk or current.chunk.clouds is None:
            return
        self._last_saved_chunk = current.chunk_id
        if (current.chunk_id - 1) % self.save_clouds_every:
            return
        from robot.cloud_io import write_cloud

        for role, cloud in current.chunk.clouds.items():
            path = folder / f"tick{current.obs_tick:06d}_{role}.{self.save_clouds_format}"
            self.saved_clouds.append(write_cloud(path, cloud))

    def _publish_idle(self) -> None:
        if self.viewer is None:
            return
        from viewer.server import ViewerFrame

        try:
            with self.runner._io_lock:
                obs = self.env.observe(self._instruction)
        except Exception:  # noqa: BLE001 - the viewer just misses a frame
            log.exception("could not observe between episodes")
            return
        state = (
            "estopped"
            if self.env.robot.safety.stopped
            else ("idle" if self.runner.state == "running" else self.runner.state)
        )
        from viewer.server import ViewerStatus

        self.viewer.publish(
            ViewerFrame(
                observation=obs,
                status=ViewerStatus(state=state, message=self.runner.message, mode=self.runner.config.mode),
            )
        )
        time.sleep(0)  # let the viewer thread run


def viewer_frame(runner: Runner, record: TickRecord, obs: Observation, current: PlannedChunk | None) -> Any:
    """The live viewer's frame of one runner tick: the observation, the chunk being executed (with how many
    of its actions have run), the clouds the policy saw when this tick made the chunk, and the readouts."""
    from viewer.server import ChunkView, ViewerFrame, ViewerStatus

    chunk_view = None
    clouds = None
    if current is not None:
        executed = current.index_for(record.tick, runner.config.obs_horizon) + (0 if record.hold else 1)
        chunk_view = ChunkView(current.chunk.T_base_flange, current.chunk.gripper, executed, current.chunk_id)
        if record.tick - current.obs_tick <= 1:
            clouds = current.chunk.clouds
    status = ViewerStatus(
        state=runner.state,
        control_hz=runner.control_hz,
        inference_ms=1000.0 * runner.last_inference_s,
        tick=record.tick,
        message=runner.message,
        mode=runner.config.mode,
    )
    return ViewerFrame(observation=obs, clouds=clouds, chunk=chunk_view, status=status)
