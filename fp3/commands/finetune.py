"""fp3 finetune: not implemented yet (issue #6)."""

from __future__ import annotations

import dataclasses

from fp3.commands._pending import not_implemented


@dataclasses.dataclass(frozen=True)
class Config:
    checkpoint: str = ""
    """pre-trained checkpoint"""


def main(config: Config) -> int:
    return not_implemented("finetune", issue=6, missing="LoRA fine-tuning is not built.")
