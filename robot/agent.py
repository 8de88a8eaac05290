"""Agents: anything that maps an observation to an action. Teleoperators and policies alike (DROID's insight)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from robot.types import Action, Observation


@runtime_checkable
class Agent(Protocol):
    """Maps the current observation to this tick's absolute target."""

    def act(self, observation: Observation) -> Action:
        """The action for this control tick."""
        ...

    def reset(self) -> None:
        """Forget the episode (called before each one)."""
        ...
