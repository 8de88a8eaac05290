"""The closed-loop policy runner: sync and async chunk execution, the watchdog, rollout recording.

``Runner`` drives a ``robot.RobotEnv`` with any :class:`ChunkPolicy`; ``RunSession`` adds the live viewer and
the recorder; ``fp3 run`` builds both. See docs/viewer.md.
"""

from fp3.runner.agent import ChunkAgent
from fp3.runner.chunk import ActionChunk, ChunkError, ChunkPolicy, PlannedChunk
from fp3.runner.loop import EpisodeResult, Runner, RunnerConfig, TickRecord
from fp3.runner.policies import CircleConfig, FP3ChunkPolicy, PolicyUnavailableError, ScriptedCirclePolicy
from fp3.runner.recording import RolloutRecorder, read_rollout
from fp3.runner.session import RunSession

__all__ = [
    "ActionChunk",
    "ChunkAgent",
    "ChunkError",
    "ChunkPolicy",
    "CircleConfig",
    "EpisodeResult",
    "FP3ChunkPolicy",
    "PlannedChunk",
    "PolicyUnavailableError",
    "RolloutRecorder",
    "RunSession",
    "Runner",
    "RunnerConfig",
    "ScriptedCirclePolicy",
    "TickRecord",
    "read_rollout",
]
