"""Action chunks and the chunk-policy protocol: what a learned policy, a scripted expert and a test agent
return.

It lives in ``robot`` because it crosses package borders: ``teleop``'s experts and ``fp3``'s policies
both produce it, and ``fp3.runner`` executes it. A chunk here is in robot units (absolute flange targets
and gripper positions); the network's own prediction, which also carries its normalised output and the
indices to execute, is ``fp3.model.policy.ModelChunk``.

Indexing (DESIGN, as released): a chunk predicted from the observations of ticks (t-1, t) has ``Tp = 16``
actions; index ``To - 1 = 1`` is the target for tick t, index ``1 + k`` the target for tick ``t + k``. The
release executes indices 1..8 and then predicts again.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from robot.geometry import FloatArray, is_rotation
from robot.types import Action, Observation


class ChunkError(ValueError):
    """A policy returned a malformed chunk (the message says what is wrong)."""


@dataclasses.dataclass(frozen=True)
class ActionChunk:
    """What a policy predicts from an observation history.

    Attributes:
        T_base_flange: (Tp, 4, 4) float64 absolute flange targets in the base frame.
        gripper: (Tp,) gripper targets in [0, 1] (0 open, 1 closed).
        clouds: optionally, per camera role (value), the (N, 6) float32 base-frame clouds the policy saw at
            tick t, for the viewer.
    """

    T_base_flange: FloatArray
    gripper: npt.NDArray[np.float64]
    clouds: Mapping[str, npt.NDArray[np.float32]] | None = None

    def __post_init__(self) -> None:
        T = np.asarray(self.T_base_flange)
        g = np.asarray(self.gripper)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ChunkError(f"chunk T_base_flange must be (Tp, 4, 4), got {T.shape}")
        if g.shape != (T.shape[0],):
            raise ChunkError(f"chunk gripper must be ({T.shape[0]},), got {g.shape}")
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(g))):
            raise ChunkError("chunk contains NaN or inf")

    @property
    def horizon(self) -> int:
        return int(self.T_base_flange.shape[0])

    def action(self, index: int) -> Action:
        """The chunk's ``index``-th action."""
        return Action(
            T_base_flange=np.array(self.T_base_flange[index], dtype=np.float64),
            gripper_position=float(self.gripper[index]),
        )

    def is_well_formed(self, atol: float = 1e-3) -> bool:
        """Whether every pose is a proper rigid transform."""
        return all(
            is_rotation(T[:3, :3], atol=atol) and np.allclose(T[3], [0, 0, 0, 1]) for T in self.T_base_flange
        )


@runtime_checkable
class ChunkPolicy(Protocol):
    """A policy that maps the last ``To`` observations to an action chunk.

    ``history`` is oldest first and always ``To`` long (the first tick of an episode repeats its observation,
    as the release does). Called from the runner's inference thread, one call at a time.
    """

    def predict_chunk(self, history: Sequence[Observation], instruction: str) -> ActionChunk:
        """The chunk whose index ``To - 1`` is the action for the newest observation's tick."""
        ...

    def reset(self) -> None:
        """Forget the episode (called before each one)."""
        ...
