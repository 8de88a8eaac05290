"""The runner's view of a chunk in time (:class:`PlannedChunk`); the chunk type and the policy protocol are
:mod:`robot.chunk`'s (re-exported here).

Indexing (DESIGN, as released): a chunk predicted from the observations of ticks (t-1, t) has ``Tp = 16``
actions; index ``To - 1 = 1`` is the target for tick t, index ``1 + k`` the target for tick ``t + k``. The
release executes indices 1..8 and then predicts again.
"""

from __future__ import annotations

import dataclasses

from robot.chunk import ActionChunk, ChunkError, ChunkPolicy

__all__ = ["ActionChunk", "ChunkError", "ChunkPolicy", "PlannedChunk"]


@dataclasses.dataclass(frozen=True)
class PlannedChunk:
    """A chunk the runner received, with where it sits in time.

    Attributes:
        chunk: the policy's output.
        chunk_id: counts up from 1 within a run, in the order the chunks were requested.
        obs_tick: the tick of the newest observation it was predicted from (its index ``To - 1`` is for
            that tick).
        inference_s: wall time the policy took.
        ready_ns: ``time.monotonic_ns()`` when it became available to the loop.
    """

    chunk: ActionChunk
    chunk_id: int
    obs_tick: int
    inference_s: float
    ready_ns: int

    def index_for(self, tick: int, obs_horizon: int) -> int:
        """The chunk index whose action is meant for ``tick``."""
        return obs_horizon - 1 + (tick - self.obs_tick)
