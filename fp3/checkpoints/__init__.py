"""Checkpoints that ship with the package (small enough for git; each folder has a README with its recipe).

* ``clean_table_twin``: the ``twin`` config trained with ``fp3 train`` on 80 twin demos of ``clean_table``
  (8 training scenes x 10, scripted expert), without language (run it with a zero language embedding).
  What ``fp3 demo`` runs. Its recipe, curves and ``fp3 eval`` table: ``clean_table_twin/README.md``.
"""

from __future__ import annotations

from pathlib import Path

#: the folder of the shipped checkpoints
ROOT = Path(__file__).resolve().parent

#: what ``fp3 demo`` runs
DEMO_CHECKPOINT = "clean_table_twin"


class ShippedCheckpointMissing(FileNotFoundError):
    """A shipped checkpoint is not in this installation (a checkout without its files, or a partial copy)."""


def shipped_checkpoint(name: str = DEMO_CHECKPOINT) -> Path:
    """The folder of the shipped checkpoint ``name``, checked to hold its weights and config."""
    folder = ROOT / name
    missing = [
        f for f in ("model.safetensors", "config.json", "normalization.json") if not (folder / f).is_file()
    ]
    if missing:
        known = sorted(p.name for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith("_"))
        raise ShippedCheckpointMissing(
            f"shipped checkpoint {folder}: {', '.join(missing)} missing (shipped: {known or 'none'}); "
            "reinstall the package, or give --checkpoint PATH"
        )
    return folder
