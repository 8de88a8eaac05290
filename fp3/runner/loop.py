"""The closed loop: observations in, chunks from a policy, one action per control tick out.

Two ways to execute chunks (``RunnerConfig.mode``):

``sync`` (as released): at tick t, with the observations of (t-1, t), wait for the policy, then execute the
chunk's indices ``To-1 .. To-1+Ta-1`` (1..8) on ticks t .. t+7, then predict again. The arm holds its last
target while the policy thinks.

``async``: the next chunk is requested while the current one still executes, early enough (from the measured
latency, in ticks) that it arrives before the current chunk's 8 actions are used up. The newest chunk that
has arrived is always the one executed, at the index meant for the current tick (``index_for``); the switch
is smoothed by blending: the offset between the old chunk's target (with its own blend, where that still
runs) and the new chunk's target at the switch tick decays linearly to zero over ``blend_ticks`` ticks, so the
executed action still comes from the newest chunk but never jumps. A final step limiter keeps consecutive
commands within the safety bounds (7.5 cm, 0.15 rad per tick) whatever the policy does.

The watchdog: when no chunk has an action for this tick (inference late, stalled, or failed), the loop
commands the measured pose (``Action.hold``), says so in the log and in the viewer, and carries on; the arm
never executes a stale chunk past its end. The emergency stop latches the robot's safety stop at once, from
any thread, so every later command is refused.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from fp3.runner.chunk import PlannedChunk
from robot.chunk import ActionChunk, ChunkError, ChunkPolicy
from robot.env import RobotEnv
from robot.errors import ConfigError
from robot.safety import SafetyReport
from robot.types import Action, Observation

log = logging.getLogger(__name__)

EpisodeState = Literal["idle", "running", "paused", "stopped", "estopped", "done", "error"]


@dataclasses.dataclass(frozen=True)
class RunnerConfig:
    """How chunks are executed (defaults: the released FP3's).

    Attributes:
        mode: ``sync`` (wait for each chunk, execute 8) or ``async`` (predict the next chunk while this one
            runs).
        obs_horizon: observations per prediction (To = 2: ticks t-1 and t).
        pred_horizon: actions per chunk (Tp = 16).
        action_horizon: actions executed per chunk (Ta = 8, indices To-1 .. To-1+Ta-1).
        max_steps: control ticks per episode.
        inference_timeout_s: the longest the loop waits for a chunk it needs now (wall time); past it the
            watchdog holds the pose and keeps ticking.
        blend_ticks: async: ticks over which the switch to a new chunk is blended (0: switch at once).
        max_step_translation: bound (m) on the distance between consecutive commanded flange targets.
        max_step_rotation: bound (rad) on the rotation between consecutive commanded flange targets.
        max_consecutive_failures: the episode ends in ``error`` after this many inference failures in a row.
        async_lead_ticks: async: request the next chunk this many ticks before the current one's executed
            part ends; None estimates it from the measured inference latency (in ticks).
    """

    mode: Literal["sync", "async"] = "sync"
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    max_steps: int = 600
    inference_timeout_s: float = 2.0
    blend_ticks: int = 4
    max_step_translation: float = 0.075
    max_step_rotation: float = 0.15
    max_consecutive_failures: int = 3
    async_lead_ticks: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("sync", "async"):
            raise ConfigError(f"runner.mode must be 'sync' or 'async', got {self.mode!r}")
        if self.obs_horizon < 1 or self.action_horizon < 1:
            raise ConfigError("runner.obs_horizon and runner.action_horizon must be >= 1")
        if self.obs_horizon - 1 + self.action_horizon > self.pred_horizon:
            raise ConfigError(
                f"runner: obs_horizon - 1 + action_horizon ({self.obs_horizon - 1 + self.action_horizon}) "
                f"exceeds pred_horizon ({self.pred_horizon})"
            )
        if self.max_steps < 1:
            raise ConfigError(f"runner.max_steps must be >= 1, got {self.max_steps}")
        if not self.inference_timeout_s > 0:
            raise ConfigError(f"runner.inference_timeout_s must be positive, got {self.inference_timeout_s}")
        if self.blend_ticks < 0:
            raise ConfigError(f"runner.blend_ticks must be >= 0, got {self.blend_ticks}")
        if not (self.max_step_translation > 0 and self.max_step_rotation > 0):
            raise ConfigError("runner.max_step_translation and runner.max_step_rotation must be positive")

    @property
    def first_index(self) -> int:
        """The chunk index for the tick of its newest observation (To - 1)."""
        return self.obs_horizon - 1

    @property
    def last_executed_index(self) -> int:
        """The last chunk index executed in sync mode (To - 1 + Ta - 1)."""
        return self.obs_horizon - 1 + self.action_horizon - 1


@dataclasses.dataclass(frozen=True)
class TickRecord:
    """What happened at one control tick.

    Attributes:
        tick: the tick in the episode, from 0.
        chunk_id: the chunk the action came from (0: none, a hold).
        chunk_index: the index in that chunk (-1 for a hold).
        newest_chunk_id: the newest chunk available to the loop when it chose the action.
        requested: the action the runner asked for (before the safety layer).
        report: the safety layer's report; ``report.action`` is what was sent.
        hold: why the pose was held this tick ("" when a chunk action ran).
        blend_weight: async: the weight of the old chunk's offset in this action (0 outside a blend).
        limited: whether the step limiter clipped the action.
        decided_ns: ``time.monotonic_ns()`` when the action was chosen.
        checked_ns: ``time.monotonic_ns()`` when the loop last took the policy's results before choosing it:
            every chunk ready before this instant was available to this tick.
    """

    tick: int
    chunk_id: int
    chunk_index: int
    newest_chunk_id: int
    requested: Action
    report: SafetyReport
    hold: str
    blend_weight: float
    limited: bool
    decided_ns: int
    checked_ns: int = 0


@dataclasses.dataclass(frozen=True)
class EpisodeResult:
    """How an episode ended.

    Attributes:
        state: ``done`` (max_steps), ``stopped``, ``estopped`` or ``error``.
        ticks: ticks run.
        chunks: chunks received.
        holds: ticks on which the watchdog (or a pause) held the pose.
        message: why it ended, when not ``done``.
    """

    state: EpisodeState
    ticks: int
    chunks: int
    holds: int
    message: str = ""


@dataclasses.dataclass
class _Result:
    chunk_id: int
    obs_tick: int
    chunk: ActionChunk | None
    error: BaseException | None
    inference_s: float
    ready_ns: int


class _InferenceWorker:
    """One background thread that runs the policy, one request at a time; keeps only the newest result."""

    def __init__(self, policy: ChunkPolicy) -> None:
        self.policy = policy
        self._cond = threading.Condition()
        self._job: tuple[list[Observation], str, int, int] | None = None
        self._result: _Result | None = None
        self._busy = False
        self._closed = False
        self.latest_ready_id = 0
        # When the loop last took results (under the lock): any result posted before it was taken.
        self.last_checked_ns = 0
        self._thread = threading.Thread(target=self._run, name="fp3-inference", daemon=True)
        self._thread.start()

    @property
    def busy(self) -> bool:
        with self._cond:
            return self._busy

    def submit(
        self, history: Sequence[Observation], instruction: str, *, obs_tick: int, chunk_id: int
    ) -> bool:
        with self._cond:
            if self._busy:
                return False
            self._job = (list(history), instruction, obs_tick, chunk_id)
            self._busy = True
            self._cond.notify_all()
            return True

    def take(self) -> _Result | None:
        with self._cond:
            result, self._result = self._result, None
            self.last_checked_ns = time.monotonic_ns()
            return result

    def wait(self, timeout: float, abort: Callable[[], bool]) -> _Result | None:
        """Wait up to ``timeout`` s for a result (polling ``abort`` so a stop is never delayed)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._result is None and not self._closed and not abort():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(min(remaining, 0.01))
            result, self._result = self._result, None
            self.last_checked_ns = time.monotonic_ns()
            return result

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        # a chunk in flight cannot be interrupted: let it finish (one chunk's time), or the interpreter may exit
        # while the thread is inside torch, which aborts the process ("terminate called without an active
        # exception", seen on a loaded machine with the old 0.5 s bound)
        self._thread.join(timeout=30.0)
        if self._thread.is_alive():
            log.warning("the inference thread did not finish its chunk within 30 s of the loop's end")

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._job is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                history, instruction, obs_tick, chunk_id = self._job  # type: ignore[misc]
                self._job = None
            t0 = time.perf_counter()
            chunk: ActionChunk | None = None
            error: BaseException | None = None
            try:
                chunk = self.policy.predict_chunk(history, instruction)
                if not isinstance(chunk, ActionChunk):
                    raise TypeError(f"predict_chunk returned {type(chunk).__name__}, not an ActionChunk")
            except Exception as exc:  # noqa: BLE001 - reported to the loop, which holds the pose
                error = exc
            dt = time.perf_counter() - t0
            with self._cond:
                self._result = _Result(chunk_id, obs_tick, chunk, error, dt, time.monotonic_ns())
                if error is None:
                    self.latest_ready_id = chunk_id
                self._busy = False
                self._cond.notify_all()


class Runner:
    """Runs a :class:`ChunkPolicy` on a :class:`robot.env.RobotEnv`, tick by tick.

    Args:
        env: a connected environment; every command goes through its robot's safety layer.
        policy: the chunk policy.
        config: chunk execution settings.
        on_tick: called after each tick with its record and observation (the viewer and the recorder hook in
            here); must return quickly. Returning True ends the episode (``stopped``).
        on_chunk: called with each chunk as it is adopted.
    """

    def __init__(
        self,
        env: RobotEnv,
        policy: ChunkPolicy,
        config: RunnerConfig | None = None,
        *,
        on_tick: Callable[[TickRecord, Observation, PlannedChunk | None], bool | None] | None = None,
        on_chunk: Callable[[PlannedChunk], None] | None = None,
    ) -> None:
        self.env = env
        self.policy = policy
        self.config = config or RunnerConfig()
        self.on_tick = on_tick
        self.on_chunk = on_chunk
        self.records: list[TickRecord] = []
        self.chunks: list[PlannedChunk] = []
        self.state: EpisodeState = "idle"
        self.message = ""
        self.instruction = ""
        self.last_inference_s = 0.0
        self._io_lock = threading.RLock()
        self._estop = threading.Event()
        self._stop = threading.Event()
        self._pause = threading.Event()
        self._next_chunk_id = 1
        self._worker: _InferenceWorker | None = None
        self._periods: deque[float] = deque(maxlen=60)

    # Controls (any thread) ------------------------------------------------------------------------

    def emergency_stop(self, reason: str = "emergency stop pressed") -> None:
        """Latch the robot's stop now (every later command is refused), then halt it; ends the episode."""
        self._estop.set()
        self.env.robot.safety.latch_stop(reason)
        log.error("EMERGENCY STOP: %s", reason)
        with self._io_lock:
            self.env.robot.stop(reason)

    def request_stop(self) -> None:
        """End the episode at the next tick, holding the pose."""
        self._stop.set()

    def request_pause(self) -> None:
        """Hold the pose from the next tick until :meth:`request_resume`."""
        self._pause.set()

    def request_resume(self) -> None:
        self._pause.clear()

    @property
    def estopped(self) -> bool:
        return self._estop.is_set()

    @property
    def control_hz(self) -> float:
        """Achieved control rate over the recent ticks (wall time)."""
        if len(self._periods) < 2:
            return 0.0
        span = self._periods[-1] - self._periods[0]
        return (len(self._periods) - 1) / span if span > 0 else 0.0

    def warm_up(self, instruction: str = "") -> float:
        """Run the policy once on the current observation, untimed by the watchdog (first calls are slow:
        allocation, compilation, caches); returns the seconds it took. Nothing is sent to the robot."""
        with self._io_lock:
            obs = self.env.observe(instruction)
        t0 = time.perf_counter()
        self.policy.predict_chunk([obs] * self.config.obs_horizon, instruction)
        dt = time.perf_counter() - t0
        log.info("policy warm-up: %.2f s", dt)
        return dt

    # The episode ----------------------------------------------------------------------------------

    def run_episode(self, instruction: str = "") -> EpisodeResult:
        """Run one episode from the robot's current pose; returns how it ended."""
        cfg = self.config
        if self._estop.is_set() or self.env.robot.safety.stopped:
            self.state = "estopped"
            reason = self.env.robot.safety.stop_reason or "emergency stop"
            return EpisodeResult("estopped", 0, 0, 0, f"the robot's stop is latched ({reason})")
        self._stop.clear()
        self.instruction = instruction
        self.records = []
        self.chunks = []
        self.policy.reset()
        worker = self._worker = _InferenceWorker(self.policy)
        history: deque[Observation] = deque(maxlen=cfg.obs_horizon)
        current: PlannedChunk | None = None
        previous: PlannedChunk | None = None
        blend: tuple[np.ndarray, np.ndarray, float, int] | None = None  # (dp, rotvec, dg, adoption tick)
        prev_sent: Action | None = None
        failures = 0
        latency_ticks = 1
        holds = 0
        end_state: EpisodeState = "done"
        end_message = ""
        in_hold = False
        self.state = "running"
        self.message = ""
        self.env.rate.start()
        try:
            for tick in range(cfg.max_steps):
                if self._estop.is_set():
                    end_state, end_message = "estopped", self.env.robot.safety.stop_reason or "emergency stop"
                    break
                if self._stop.is_set():
                    end_state, end_message = "stopped", "stop requested"
                    break
                self._periods.append(time.monotonic())
                with self._io_lock:
                    obs = self.env.observe(instruction)
                if not history:
                    history.extend([obs] * cfg.obs_horizon)  # the release repeats the first observation
                else:
                    history.append(obs)

                hold = ""
                paused = self._pause.is_set()
                if paused:
                    self.state = "paused"
                    current, previous, blend = None, None, None
                    worker.take()  # a chunk from before the pause is stale
                    hold = "paused"
                else:
                    self.state = "running"
                    result = worker.take()
                    if cfg.mode == "sync":
                        if result is not None and result.chunk is not None and result.obs_tick != tick:
                            log.warning(
                                "chunk %d arrived %d ticks late; discarded",
                                result.chunk_id,
                                tick - result.obs_tick,
                            )
                            result = None
                        need = (
                            current is None
                            or current.index_for(tick, cfg.obs_horizon) > cfg.last_executed_index
                        )
                        if need:
                            current = None
                            if result is None and worker.submit(
                                list(history), instruction, obs_tick=tick, chunk_id=self._next_chunk_id
                            ):
                                self._next_chunk_id += 1
                                result = worker.wait(cfg.inference_timeout_s, self._interrupted)
                            if result is not None and result.chunk is not None and result.obs_tick != tick:
                                result = None  # answered a request from an earlier tick: stale
                    else:
                        if current is None and result is None and not worker.busy:
                            if worker.submit(
                                list(history), instruction, obs_tick=tick, chunk_id=self._next_chunk_id
                            ):
                                self._next_chunk_id += 1
                                if not self.chunks:
                                    # The first chunk of an episode: the arm is at rest, so waiting is safe.
                                    result = worker.wait(cfg.inference_timeout_s, self._interrupted)
                    if result is not None and result.chunk is not None:
                        need_len = cfg.last_executed_index + 1
                        if result.chunk.horizon < need_len:
                            result.error = ChunkError(
                                f"the policy returned {result.chunk.horizon} actions; this runner needs at "
                                f"least {need_len} (obs_horizon - 1 + action_horizon)"
                            )
                            result.chunk = None
                    if result is not None:
                        if result.error is not None:
                            failures += 1
                            what = f"{type(result.error).__name__}: {result.error}"
                            self.message = f"inference failed ({what}); holding pose"
                            log.error("inference failed (%d in a row): %r", failures, result.error)
                            if failures >= cfg.max_consecutive_failures:
                                end_state = "error"
                                end_message = (
                                    f"{failures} inference failures in a row; last: {result.error!r}"
                                )
                        else:
                            failures = 0
                            planned = PlannedChunk(
                                chunk=result.chunk,  # type: ignore[arg-type]
                                chunk_id=result.chunk_id,
                                obs_tick=result.obs_tick,
                                inference_s=result.inference_s,
                                ready_ns=result.ready_ns,
                            )
                            self.last_inference_s = result.inference_s
                            latency_ticks = max(1, tick - result.obs_tick)
                            previous, current = current, planned
                            self.chunks.append(planned)
                            if self.on_chunk is not None:
                                self.on_chunk(planned)
                            if cfg.mode == "async" and cfg.blend_ticks > 0 and prev_sent is not None:
                                blend = self._blend_offset(previous, planned, tick, prev_sent, blend)
                            else:
                                blend = None
                    if end_state == "error":
                        break
                    if cfg.mode == "async" and current is not None and not worker.busy:
                        lead = cfg.async_lead_ticks if cfg.async_lead_ticks is not None else latency_ticks
                        # Ask so that the next chunk lands on the tick after the last executed index.
                        if current.index_for(tick, cfg.obs_horizon) + lead > cfg.last_executed_index and (
                            worker.latest_ready_id == current.chunk_id
                        ):
                            if worker.submit(
                                list(history), instruction, obs_tick=tick, chunk_id=self._next_chunk_id
                            ):
                                self._next_chunk_id += 1

                chunk_id, index, weight = 0, -1, 0.0
                requested: Action
                if not hold and current is not None:
                    index = current.index_for(tick, cfg.obs_horizon)
                    limit = cfg.last_executed_index if cfg.mode == "sync" else cfg.pred_horizon - 1
                    limit = min(limit, current.chunk.horizon - 1)
                    if index < cfg.first_index or index > limit:
                        hold = "chunk exhausted: the next chunk is late"
                if not hold and current is None:
                    hold = self.message if failures else "no chunk yet: inference is late"
                if hold:
                    requested = Action.hold(obs.robot)
                    if hold != "paused":
                        holds += 1
                        if not in_hold:
                            log.warning("watchdog: %s; holding pose", hold)
                        self.message = f"watchdog: {hold}; holding pose"
                        in_hold = True
                else:
                    assert current is not None
                    chunk_id = current.chunk_id
                    requested = current.chunk.action(index)
                    if blend is not None:
                        requested, weight = self._apply_blend(requested, blend, tick)
                    if in_hold:
                        log.info("watchdog: chunk %d arrived; moving again", chunk_id)
                    in_hold = False
                    if not failures:
                        self.message = ""
                decided_ns = time.monotonic_ns()
                newest = current.chunk_id if current is not None else 0
                sent, limited = self._limit_step(requested, prev_sent)
                with self._io_lock:
                    if self._estop.is_set():
                        end_state, end_message = (
                            "estopped",
                            self.env.robot.safety.stop_reason or "emergency stop",
                        )
                        break
                    report = self.env.step(sent)
                prev_sent = report.action
                record = TickRecord(
                    tick=tick,
                    chunk_id=chunk_id,
                    chunk_index=index if chunk_id else -1,
                    newest_chunk_id=newest,
                    requested=sent,
                    report=report,
                    hold=hold,
                    blend_weight=weight,
                    limited=limited,
                    decided_ns=decided_ns,
                    checked_ns=worker.last_checked_ns,
                )
                self.records.append(record)
                if self.on_tick is not None and self.on_tick(record, obs, current):
                    end_state, end_message = "stopped", "ended by the caller"
                    break
        finally:
            worker.close()
            self._worker = None
        self.state = end_state
        self.message = end_message if end_state != "done" else ""
        if end_state != "done":
            log.warning("episode ended: %s (%s)", end_state, end_message)
        return EpisodeResult(end_state, len(self.records), len(self.chunks), holds, end_message)

    def _interrupted(self) -> bool:
        return self._estop.is_set() or self._stop.is_set()

    # Blending and limiting ------------------------------------------------------------------------

    def _blend_offset(
        self,
        old: PlannedChunk | None,
        new: PlannedChunk,
        tick: int,
        prev_sent: Action,
        old_blend: tuple[np.ndarray, np.ndarray, float, int] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float, int] | None:
        """The (translation, rotation vector, gripper) offset from the new chunk's target to the old plan's
        at ``tick``, and the tick the blend starts. The old plan's target includes its own blend where that is
        still going (a chunk that lands mid-blend, as the one after a late chunk does): from the old chunk's raw
        target the command would jump by the blend still to go."""
        cfg = self.config
        i_new = new.index_for(tick, cfg.obs_horizon)
        if not 0 <= i_new < new.chunk.horizon:
            return None
        target = prev_sent
        if old is not None:
            i_old = old.index_for(tick, cfg.obs_horizon)
            if 0 <= i_old < old.chunk.horizon:
                target = old.chunk.action(i_old)
                if old_blend is not None:
                    target, _ = self._apply_blend(target, old_blend, tick)
        T_new = new.chunk.T_base_flange[i_new]
        dp = target.T_base_flange[:3, 3] - T_new[:3, 3]
        rotvec = Rotation.from_matrix(target.T_base_flange[:3, :3] @ T_new[:3, :3].T).as_rotvec()
        dg = float(target.gripper_position) - float(new.chunk.gripper[i_new])
        return dp, rotvec, dg, tick

    def _apply_blend(
        self, action: Action, blend: tuple[np.ndarray, np.ndarray, float, int], tick: int
    ) -> tuple[Action, float]:
        dp, rotvec, dg, start = blend
        B = self.config.blend_ticks
        k = tick - start
        w = (B - k) / (B + 1) if 0 <= k < B else 0.0
        if w <= 0:
            return action, 0.0
        T = action.T_base_flange.copy()
        T[:3, 3] = T[:3, 3] + w * dp
        T[:3, :3] = Rotation.from_rotvec(w * rotvec).as_matrix() @ T[:3, :3]
        g = float(np.clip(action.gripper_position + w * dg, 0.0, 1.0))
        return Action(T_base_flange=T, gripper_position=g), w

    def _limit_step(self, action: Action, prev: Action | None) -> tuple[Action, bool]:
        """``action`` moved toward ``prev`` so that consecutive commands stay within the per-tick bounds."""
        if prev is None:
            return action, False
        cfg = self.config
        T = action.T_base_flange.copy()
        limited = False
        d = T[:3, 3] - prev.T_base_flange[:3, 3]
        dist = float(np.linalg.norm(d))
        if dist > cfg.max_step_translation:
            T[:3, 3] = prev.T_base_flange[:3, 3] + d * (cfg.max_step_translation / dist)
            limited = True
        R_prev = prev.T_base_flange[:3, :3]
        rotvec = Rotation.from_matrix(T[:3, :3] @ R_prev.T).as_rotvec()
        angle = float(np.linalg.norm(rotvec))
        if angle > cfg.max_step_rotation and math.isfinite(angle):
            T[:3, :3] = Rotation.from_rotvec(rotvec * (cfg.max_step_rotation / angle)).as_matrix() @ R_prev
            limited = True
        if not limited:
            return action, False
        log.info(
            "step limiter: command moved back within %.3f m / %.2f rad of the last one",
            cfg.max_step_translation,
            cfg.max_step_rotation,
        )
        return Action(T_base_flange=T, gripper_position=action.gripper_position), True
