"""fp3 train: not implemented yet (issue #6)."""

from __future__ import annotations

import dataclasses

from fp3.commands._pending import not_implemented


@dataclasses.dataclass(frozen=True)
class Config:
    manifest: str = ""
    """manifest JSON of processed episodes"""


def main(config: Config) -> int:
    return not_implemented("train", issue=6, missing="The training loop (AdamW, cosine schedule, DDP) is not built.")
