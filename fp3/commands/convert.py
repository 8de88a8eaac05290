"""fp3 convert: not implemented yet (issue #4)."""

from __future__ import annotations

import dataclasses

from fp3.commands._pending import not_implemented


@dataclasses.dataclass(frozen=True)
class Config:
    input: str = ""
    """folder of raw episodes"""
    output: str = ""
    """folder for the processed files"""


def main(config: Config) -> int:
    return not_implemented("convert", issue=4, missing="Depth-to-point-cloud conversion and the FP3 training files are not built.")
