"""fp3 eval: not implemented yet (issue #10)."""

from __future__ import annotations

import dataclasses

from fp3.commands._pending import not_implemented


@dataclasses.dataclass(frozen=True)
class Config:
    checkpoint: str = ""
    """policy checkpoint"""
    task: str = "clean_table"
    """task name"""


def main(config: Config) -> int:
    return not_implemented("eval", issue=10, missing="The twin's tasks and the evaluation protocol are not built.")
