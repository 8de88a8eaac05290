"""What a trial's commands and chunks say about the policy, beside its outcome: the gripper command's
crossings of 0.5 and its first close, and the within-chunk jerk of the chunks it produced.

These read only what the policy sent (the runner's records and chunks), not the simulator; the ground-truth
measures of a trial (the closest gripper-object distance, the furthest phase) are
:class:`robot.sim.tasks.PhaseTracker`'s.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

#: the gripper command counts as "close" at or above this (0 open, 1 closed)
GRIPPER_THRESHOLD = 0.5


def chunk_jerk_mm(chunk: Any) -> float:
    """The within-chunk jerk of an ``ActionChunk`` (mm): the mean over its interior steps of the norm of the
    second difference of its flange positions, ``|p[i+1] - 2 p[i] + p[i-1]|``; 0 for a chunk of fewer than 3
    steps. A straight line at constant speed gives 0; the scripted demos about 1.5 mm."""
    p = np.asarray(chunk.T_base_flange, dtype=np.float64)[:, :3, 3]
    if len(p) < 3:
        return 0.0
    return float(np.linalg.norm(p[2:] - 2.0 * p[1:-1] + p[:-2], axis=1).mean() * 1e3)


def mean_chunk_jerk_mm(chunks: Iterable[Any]) -> float | None:
    """The mean of :func:`chunk_jerk_mm` over ``chunks`` (``ActionChunk`` or the runner's ``PlannedChunk``);
    None when there are none."""
    values = [chunk_jerk_mm(getattr(c, "chunk", c)) for c in chunks]
    return float(np.mean(values)) if values else None


class GripperCommands:
    """Counts how the commanded gripper crosses :data:`GRIPPER_THRESHOLD`, tick by tick.

    A crossing is a tick whose command is on the other side of the threshold from the previous command's
    (upwards: from below to at-or-above); before the first tick the command is ``start`` (open: every trial
    starts from home with the gripper open). A demo closes once and opens once: 2 crossings.

    Attributes:
        crossings: crossings so far, both ways.
        first_close_tick: the tick of the first upward crossing; -1 while there has been none.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._closed = start >= GRIPPER_THRESHOLD
        self.crossings = 0
        self.first_close_tick = -1

    def add(self, tick: int, command: float) -> None:
        closed = float(command) >= GRIPPER_THRESHOLD
        if closed != self._closed:
            self.crossings += 1
            if closed and self.first_close_tick < 0:
                self.first_close_tick = int(tick)
        self._closed = closed
