"""fp3 collect: not implemented yet (issue #8)."""

from __future__ import annotations

import dataclasses

from fp3.commands._pending import not_implemented


@dataclasses.dataclass(frozen=True)
class Config:
    robot: str = "sim"
    """sim or franka"""
    teleop: str = "browser"
    """oculus, browser or scripted"""
    plan: str | None = None
    """collection plan (TOML)"""


def main(config: Config) -> int:
    return not_implemented("collect", issue=8, missing="Teleoperated collection (Quest 2, browser teleop, collection plans) is not built.")
