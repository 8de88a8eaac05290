"""Reference policies for the evaluation harness: one that does nothing (the floor of every table)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from robot.chunk import ActionChunk
from robot.types import Observation


class HoldPolicy:
    """A chunk policy that holds the pose of its newest observation with the gripper open: it never
    succeeds at a task that needs the object moved, so its table reads 0% everywhere."""

    def __init__(self, *, pred_horizon: int = 16) -> None:
        self.pred_horizon = pred_horizon

    def reset(self) -> None:
        pass

    def predict_chunk(self, history: Sequence[Observation], instruction: str) -> ActionChunk:
        T = history[-1].robot.T_base_flange
        return ActionChunk(
            T_base_flange=np.repeat(T[None], self.pred_horizon, axis=0), gripper=np.zeros(self.pred_horizon)
        )
