"""The FP3 evaluation protocol in the twin: in-domain and in-the-wild trials, seeded, each one recorded.

The paper scores each task with 20 trials in the training scenes with the training objects ("in-domain")
and 20 in unseen scenes with unseen objects ("in the wild"), 5 trials per scene. Here each setting takes
``ceil(trials / trials_per_scene)`` scenes of the task (:mod:`robot.sim.tasks`): the in-domain ones spread
evenly over the 8 training scenes (0, 2, 5, 7 for 20 trials), the in-the-wild ones the 4 unseen scenes.

A trial: build (once per scene) the twin of the scene, draw the placement from the trial's seed, home the
arm, and run the policy with :class:`fp3.runner.Runner` (the loop ``fp3 run`` runs, sync by default) for
up to the task's time limit. The trial succeeds when the task's success check (simulator state) holds for
``success_hold_ticks`` consecutive ticks; the episode then ends. Everything is seeded from
``(seed, setting, scene, trial)``, so the same command gives the same trials.

Each trial also records how far it got, from the twin's ground truth (the furthest phase and the closest
gripper-object distance: :class:`robot.sim.tasks.PhaseTracker`), and what the policy sent (the gripper
command's first close and crossings, the chunks' jerk: :mod:`fp3.evaluation.metrics`). A trial whose policy
never produced a chunk ends as :data:`NO_CHUNK`: an error, which the reports count apart.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from fp3.evaluation.metrics import GripperCommands, mean_chunk_jerk_mm
from robot.errors import ConfigError

log = logging.getLogger(__name__)

Setting = Literal["in_domain", "in_the_wild"]
SETTINGS: tuple[Setting, ...] = ("in_domain", "in_the_wild")

#: builds the policy for a scene's twin: (twin, rng) -> a ``fp3.runner.ChunkPolicy``
PolicyFactory = Callable[[Any, np.random.Generator], Any]
#: sees every tick of every trial: (spec, runner, record, observation, current chunk) -> None
TickObserver = Callable[[Any, Any, Any, Any, Any], None]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The protocol's settings (defaults: the paper's).

    Attributes:
        task: the task name (``clean_table``, ``stand_up_cup``).
        trials: trials per setting (the paper: 20).
        trials_per_scene: trials in each scene (the paper: 5).
        settings: which settings to run.
        seed: the base seed of every placement and of the policy's noise.
        mode: the runner's chunk execution (``sync``: as released).
        max_seconds: the time limit of a trial (s); None: the task's.
        success_hold_ticks: the success check must hold this many consecutive ticks.
        width, height: camera resolution (FP3: 320 x 180).
        cameras: which camera roles the policy sees (both, as FP3; empty for a policy that needs none).
        record_rollouts: also write each trial as a raw episode (with frames) under ``out/rollouts``.
        realtime: pace the twin to wall time (15 Hz), for a person watching; the scores do not depend on it
            in sync mode, while in async mode they do (the chunk's latency is then real time).
        scene: a ``robot.sim.SceneConfig`` placing the cameras elsewhere (camera-angle robustness); None: the
            default layout.
        inference_timeout_s: the longest the runner waits (wall time) for a chunk it needs now. Unbounded by
            default: the twin does not advance while the loop waits, so in sync mode a slow or loaded machine
            scores exactly as a fast one (a bound would discard a late chunk and hold the pose, a failure the
            policy did not make).
        action_horizon: actions executed per chunk; None: the policy's trained horizon (a checkpoint's), fewer
            replans sooner, more is refused.
    """

    task: str = "clean_table"
    trials: int = 20
    trials_per_scene: int = 5
    settings: tuple[Setting, ...] = SETTINGS
    seed: int = 0
    mode: Literal["sync", "async"] = "sync"
    max_seconds: float | None = None
    success_hold_ticks: int = 8
    width: int = 320
    height: int = 180
    cameras: tuple[str, ...] = ("third_person", "wrist")
    record_rollouts: bool = False
    realtime: bool = False
    scene: Any = None
    inference_timeout_s: float = math.inf
    action_horizon: int | None = None

    def __post_init__(self) -> None:
        if self.trials < 1 or self.trials_per_scene < 1:
            raise ConfigError(
                f"--trials ({self.trials}) and --trials-per-scene ({self.trials_per_scene}) must be >= 1"
            )
        bad = [s for s in self.settings if s not in SETTINGS]
        if bad or not self.settings:
            raise ConfigError(f"--settings must be a non-empty subset of {SETTINGS}, got {self.settings}")
        if self.success_hold_ticks < 1:
            raise ConfigError(f"success_hold_ticks must be >= 1, got {self.success_hold_ticks}")
        if self.trials_per_scene > self.trials:
            raise ConfigError(
                f"--trials-per-scene ({self.trials_per_scene}) exceeds --trials ({self.trials}): every trial "
                "would be in one scene; lower --trials-per-scene"
            )
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise ConfigError(f"--max-seconds must be > 0 (or unset for the task's), got {self.max_seconds}")
        if self.width < 1 or self.height < 1:
            raise ConfigError(f"--width and --height must be >= 1, got {self.width} x {self.height}")


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """One planned trial.

    Attributes:
        setting: ``in_domain`` or ``in_the_wild``.
        scene_id: the task scene.
        scene_index: the scene's index in its list (training or unseen).
        trial: the trial's number within its scene, from 0.
        seed: the integer seed of the trial (placement and policy noise).
    """

    setting: Setting
    scene_id: str
    scene_index: int
    trial: int
    seed: int

    def rng(self) -> np.random.Generator:
        return np.random.default_rng(self.seed)


#: the end_state of a trial whose policy never produced a chunk: an error of the policy or its set-up (a
#: checkpoint that cannot run here), not a failure at the task; the reports count it apart
NO_CHUNK = "no_chunk"


@dataclasses.dataclass(frozen=True)
class TrialResult:
    """What one trial did (one row of ``trials.csv``, one line of ``trials.jsonl``).

    The fields after ``holds`` came later: an older ``trials.jsonl`` lacks them, and reads back
    (:meth:`from_record`) with their defaults (None, ``""``: not recorded).

    Attributes:
        end_state: ``success``; the runner's end otherwise (``done``: the time limit, ``error``, ...);
            :data:`NO_CHUNK` when the policy never produced a chunk (``chunks`` 0), which is not a failure.
        holds: ticks on which the runner's watchdog held the pose (no chunk in time, an inference failure).
        chunks: chunks the policy produced (the runner received).
        closest_distance_mm: the closest the gripper's collision geoms came to the object (mm, 0: touching).
        first_close_tick: the first tick the commanded gripper crossed 0.5 upwards; -1: it never closed.
        gripper_crossings: how many times the commanded gripper crossed 0.5, either way (a demo: 2).
        chunk_jerk_mm: the mean over the trial's chunks of their within-chunk jerk (mm; the mean norm of the
            second difference of each chunk's positions); None without chunks.
        furthest_phase: the furthest of ``reached``, ``grasped``, ``lifted``, ``over_target``, ``success``
            the trial got to, or ``none`` (:class:`robot.sim.tasks.PhaseTracker`).
    """

    task: str
    setting: str
    scene_id: str
    object_id: str
    trial: int
    seed: int
    success: bool
    ticks: int
    sim_seconds: float
    end_state: str
    message: str
    placement: str
    wall_seconds: float
    rollout: str = ""
    holds: int = 0
    chunks: int | None = None
    closest_distance_mm: float | None = None
    first_close_tick: int | None = None
    gripper_crossings: int | None = None
    chunk_jerk_mm: float | None = None
    furthest_phase: str = ""

    @property
    def no_chunk(self) -> bool:
        """Whether the policy never produced a chunk (an error, counted apart from the failures)."""
        return self.end_state == NO_CHUNK

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> TrialResult:
        """A result from a ``trials.jsonl`` line (an older one lacks the later fields: their defaults)."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        missing = [
            n
            for n, f in fields.items()
            if n not in record
            and f.default is dataclasses.MISSING
            and f.default_factory is dataclasses.MISSING
        ]
        if missing:
            raise ValueError(f"a trial record lacks {', '.join(missing)}")
        return cls(**{k: v for k, v in record.items() if k in fields})


def load_trials(path: str | Path) -> list[TrialResult]:
    """The results in ``path`` (an eval's ``trials.jsonl``, or the folder holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / "trials.jsonl"
    out = []
    for i, line in enumerate(p.read_text().splitlines()):
        if line.strip():
            try:
                out.append(TrialResult.from_record(json.loads(line)))
            except ValueError as e:
                raise ConfigError(f"{p}: line {i + 1}: {e}") from e
    return out


def plan_trials(task: Any, config: EvalConfig) -> list[TrialSpec]:
    """The trials of the protocol, in the order they run (scene by scene)."""
    out: list[TrialSpec] = []
    for s_idx, setting in enumerate(SETTINGS):
        if setting not in config.settings:
            continue
        scenes = task.train_scenes if setting == "in_domain" else task.unseen_scenes
        n_scenes = math.ceil(config.trials / config.trials_per_scene)
        if n_scenes <= len(scenes):
            picks = [round(x) for x in np.linspace(0, len(scenes) - 1, n_scenes)] if n_scenes > 1 else [0]
        else:  # more trials than the scenes hold at this rate: go round the scenes again
            picks = [i % len(scenes) for i in range(n_scenes)]
        remaining = config.trials
        counts: dict[int, int] = {}
        for pick in picks:
            n = min(config.trials_per_scene, remaining)
            remaining -= n
            for _ in range(n):
                k = counts.get(pick, 0)
                counts[pick] = k + 1
                seed = int(np.random.SeedSequence([config.seed, s_idx, pick, k]).generate_state(1)[0])
                out.append(TrialSpec(setting, scenes[pick].scene_id, pick, k, seed))
    return out


class Evaluation:
    """Runs the protocol for one task and one policy, writing every trial as it finishes.

    Args:
        config: the protocol's settings.
        policy_factory: ``(twin, rng) -> ChunkPolicy`` called once per scene (a loaded checkpoint can return
            the same instance every time; a privileged expert needs the scene's twin).
        out: the folder for ``trials.jsonl``, ``trials.csv``, ``results.md``, ``results.csv`` (and rollouts);
            None writes nothing.
        policy_name: how the tables name the policy.
        on_tick: called after every tick of every trial (a live viewer); it cannot end a trial.
    """

    def __init__(
        self,
        config: EvalConfig,
        policy_factory: PolicyFactory,
        *,
        out: str | Path | None = None,
        policy_name: str = "policy",
        on_tick: TickObserver | None = None,
    ) -> None:
        from robot.sim.tasks import get_task

        self.config = config
        self.task = get_task(config.task)
        self.policy_factory = policy_factory
        self.out = None if out is None else Path(out)
        self.policy_name = policy_name
        self.on_tick = on_tick
        self.results: list[TrialResult] = []

    def trials(self) -> list[TrialSpec]:
        return plan_trials(self.task, self.config)

    def run(self, *, progress: Callable[[TrialResult, int, int], None] | None = None) -> list[TrialResult]:
        """Run every trial; returns the results (also written to ``out`` as they come)."""
        specs = self.trials()
        if self.out is not None:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "trials.jsonl").write_text("")
        done = 0
        for scene_id, group in _by_scene(specs):
            scene = self.task.scene(scene_id)
            for result in self._run_scene(scene, group):
                self.results.append(result)
                done += 1
                if self.out is not None:
                    with open(self.out / "trials.jsonl", "a") as f:
                        f.write(json.dumps(dataclasses.asdict(result)) + "\n")
                if progress is not None:
                    progress(result, done, len(specs))
        if self.out is not None:
            from fp3.evaluation.report import write_reports

            write_reports(self.results, self.out, policy=self.policy_name)
        return self.results

    def _run_scene(self, scene: Any, specs: Sequence[TrialSpec]) -> Iterator[TrialResult]:
        from fp3.runner import RunnerConfig
        from fp3.runner.policies import runner_horizons
        from robot.sim import TwinConfig
        from robot.types import CameraRole

        cfg = self.config
        roles = tuple(CameraRole(r) for r in cfg.cameras)
        twin = self.task.make_twin(
            scene,
            TwinConfig(
                width=cfg.width,
                height=cfg.height,
                realtime=cfg.realtime,
                seed=specs[0].seed % (2**31),
                **({} if cfg.scene is None else {"scene": cfg.scene}),
            ),
        )
        max_seconds = cfg.max_seconds if cfg.max_seconds is not None else self.task.max_seconds
        try:
            with twin.env(roles=roles) as env:
                policy = self.policy_factory(twin, np.random.default_rng(specs[0].seed))
                # the horizons the policy was trained with, not the runner's defaults (To 2, Ta 8)
                runner_config = RunnerConfig(
                    mode=cfg.mode,
                    max_steps=max(1, round(max_seconds * twin.config.control_hz)),
                    inference_timeout_s=cfg.inference_timeout_s,
                    **runner_horizons(policy, action_horizon=cfg.action_horizon),
                )
                for spec in specs:
                    yield self._run_trial(twin, env, scene, spec, policy, runner_config)
        finally:
            twin.close()

    def _run_trial(
        self, twin: Any, env: Any, scene: Any, spec: TrialSpec, policy: Any, runner_config: Any
    ) -> TrialResult:
        from fp3.runner import Runner

        cfg = self.config
        t_wall = time.perf_counter()
        rng = spec.rng()
        placement = self.task.place(twin, scene, rng)
        env.reset()
        if hasattr(policy, "seed") and not callable(policy.seed):
            # FP3ChunkPolicy: chunk k of this trial draws its diffusion noise from seed + k, whatever ran before
            policy.seed = spec.seed % (2**31)
            if hasattr(policy, "_calls"):
                policy._calls = 0
        recorder = (
            self._recorder(env, spec, runner_config.pred_horizon)
            if cfg.record_rollouts and self.out is not None
            else None
        )
        streak = [0]
        achieved = [False]
        runner_ref: list[Any] = []
        # the ground truth (the closest distance, the phases) and the commanded gripper, tick by tick
        phases = self.task.phase_tracker(twin)
        gripper = GripperCommands()

        def on_tick(record: Any, obs: Any, current: Any) -> bool:
            phases.update()
            if record.chunk_id:  # a watchdog hold repeats the measured gripper: not the policy's command
                gripper.add(record.tick, record.requested.gripper_position)
            if recorder is not None:
                recorder.add_tick(
                    obs,
                    sent=record.report.action,
                    requested=record.requested,
                    chunk=current,
                    chunk_id=record.chunk_id,
                    chunk_index=record.chunk_index,
                    hold=record.hold,
                )
            if self.on_tick is not None:
                self.on_tick(spec, runner_ref[0], record, obs, current)
            streak[0] = streak[0] + 1 if self.task.success(twin) else 0
            if streak[0] >= cfg.success_hold_ticks:
                achieved[0] = True
                return True
            return False

        t0 = twin.world.time_ns
        runner = Runner(env, policy, runner_config, on_tick=on_tick)
        runner_ref.append(runner)
        episode = runner.run_episode(self.task.instruction)
        success = achieved[0]
        rollout = "" if recorder is None else str(recorder.close(success=success))
        if success:
            end_state = "success"
        elif episode.chunks == 0:
            end_state = NO_CHUNK
        else:
            end_state = episode.state
        jerk = mean_chunk_jerk_mm(runner.chunks)
        return TrialResult(
            task=self.task.name,
            setting=spec.setting,
            scene_id=spec.scene_id,
            object_id=scene.obj.object_id,
            trial=spec.trial,
            seed=spec.seed,
            success=success,
            ticks=episode.ticks,
            sim_seconds=(twin.world.time_ns - t0) * 1e-9,
            end_state=end_state,
            message=episode.message if not success else "",
            placement=json.dumps(placement, sort_keys=True),
            wall_seconds=time.perf_counter() - t_wall,
            rollout=rollout,
            holds=episode.holds,
            chunks=episode.chunks,
            closest_distance_mm=round(1e3 * phases.closest, 2) if math.isfinite(phases.closest) else None,
            first_close_tick=gripper.first_close_tick,
            gripper_crossings=gripper.crossings,
            chunk_jerk_mm=None if jerk is None else round(jerk, 3),
            furthest_phase=phases.furthest(success),
        )

    def _recorder(self, env: Any, spec: TrialSpec, pred_horizon: int) -> Any:
        from fp3.runner import RolloutRecorder

        assert self.out is not None
        return RolloutRecorder(
            self.out / "rollouts",
            cameras=[(str(c.serial), c.role.value) for c in env.cameras],
            task=self.task.instruction,
            mode=self.config.mode,
            robot_serial="sim",
            pred_horizon=pred_horizon,
        )


def _by_scene(specs: Sequence[TrialSpec]) -> Iterator[tuple[str, list[TrialSpec]]]:
    group: list[TrialSpec] = []
    for s in specs:
        if group and s.scene_id != group[0].scene_id:
            yield group[0].scene_id, group
            group = []
        group.append(s)
    if group:
        yield group[0].scene_id, group
