"""fp3 run: not implemented yet (issue #7)."""

from __future__ import annotations

import dataclasses

from fp3.commands._pending import not_implemented


@dataclasses.dataclass(frozen=True)
class Config:
    checkpoint: str = ""
    """policy checkpoint"""
    instruction: str = ""
    """language instruction"""


def main(config: Config) -> int:
    return not_implemented("run", issue=7, missing="The closed-loop policy runner and its viewer are not built.")
