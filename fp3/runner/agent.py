"""A chunk policy as a ``robot.agent.Agent`` (``act(observation) -> Action``), executed as released (sync).

For code that drives agents through ``robot.env.run_episode`` (evaluation, collection-style loops): the same
indexing as :class:`~fp3.runner.loop.Runner` in ``sync`` mode (indices To-1 .. To-1+Ta-1 of each chunk),
without the inference thread, the watchdog or the viewer. Inference runs inside ``act``, so the loop waits
for it, as the released code does.
"""

from __future__ import annotations

from collections import deque

from fp3.runner.loop import RunnerConfig
from robot.chunk import ActionChunk, ChunkPolicy
from robot.types import Action, Observation


class ChunkAgent:
    """Calls ``policy.predict_chunk`` every ``action_horizon`` ticks and plays that chunk's indices 1..8.

    Args:
        policy: the chunk policy.
        config: only ``obs_horizon``, ``action_horizon`` and ``pred_horizon`` are used.
        instruction: passed to the policy when the observation carries none.
    """

    def __init__(
        self, policy: ChunkPolicy, config: RunnerConfig | None = None, *, instruction: str = ""
    ) -> None:
        self.policy = policy
        self.config = config or RunnerConfig()
        self.instruction = instruction
        self.chunks: list[ActionChunk] = []
        self._history: deque[Observation] = deque(maxlen=self.config.obs_horizon)
        self._chunk: ActionChunk | None = None
        self._step = 0

    def reset(self) -> None:
        self.policy.reset()
        self._history.clear()
        self._chunk = None
        self._step = 0
        self.chunks = []

    def act(self, observation: Observation) -> Action:
        cfg = self.config
        if not self._history:
            self._history.extend([observation] * cfg.obs_horizon)
        else:
            self._history.append(observation)
        if self._chunk is None or self._step >= cfg.action_horizon:
            self._chunk = self.policy.predict_chunk(
                list(self._history), observation.instruction or self.instruction
            )
            self.chunks.append(self._chunk)
            self._step = 0
        action = self._chunk.action(cfg.first_index + self._step)
        self._step += 1
        return action
