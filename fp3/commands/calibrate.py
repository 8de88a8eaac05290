"""fp3 calibrate: not implemented yet (issue #9)."""

from __future__ import annotations

import dataclasses

from fp3.commands._pending import not_implemented


@dataclasses.dataclass(frozen=True)
class Config:
    camera: str = "third_person"
    """third_person or wrist"""


def main(config: Config) -> int:
    return not_implemented("calibrate", issue=9, missing="ChArUco detection and the hand-eye solves are not built.")
