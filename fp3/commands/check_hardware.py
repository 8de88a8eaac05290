"""fp3 check-hardware: not implemented yet (issue #3)."""

from __future__ import annotations

import dataclasses

from fp3.commands._pending import not_implemented


@dataclasses.dataclass(frozen=True)
class Config:
    config: str = ""
    """site config (TOML)"""


def main(config: Config) -> int:
    return not_implemented("check-hardware", issue=3, missing="The Polymetis and ZED drivers and the site config are not built.")
