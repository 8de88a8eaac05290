"""Episodes and datasets: DROID-layout raw episodes, FP3's processed files, the converter, the training Dataset.

Submodules (import what you need; the torch Dataset pulls in torch):

- :mod:`fp3.data.raw`: the ``RawEpisode`` reader (DROID's SVO/MP4 too); the format, the crash-safe
  ``RawEpisodeWriter`` and ``recover_episode`` are :mod:`robot.episode` (re-exported).
- :mod:`fp3.data.processed`: ``trajectory_pcd.h5`` writer/reader and the manifest.
- :mod:`fp3.data.convert`: raw to processed (``fp3 convert``).
- :mod:`fp3.data.dataset`: ``FP3Dataset`` windows for training.
- :mod:`fp3.data.normalize`: ``NormStats`` min-max action normalisation.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RawEpisodeWriter": "robot.episode",
    "RawEpisode": "fp3.data.raw",
    "EpisodeMetadata": "robot.episode",
    "CameraSpec": "robot.episode",
    "recover_episode": "robot.episode",
    "incomplete_episodes": "robot.episode",
    "find_episodes": "robot.episode",
    "ProcessedFile": "fp3.data.processed",
    "ProcessedEpisode": "fp3.data.processed",
    "write_processed": "fp3.data.processed",
    "read_manifest": "fp3.data.processed",
    "write_manifest": "fp3.data.processed",
    "ManifestEntry": "fp3.data.processed",
    "ConvertSettings": "fp3.data.convert",
    "run_convert": "fp3.data.convert",
    "convert_episode": "fp3.data.convert",
    "FP3Dataset": "fp3.data.dataset",
    "DatasetConfig": "fp3.data.dataset",
    "window_indices": "fp3.data.dataset",
    "select_entries": "fp3.data.dataset",
    "NormStats": "fp3.data.normalize",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'fp3.data' has no attribute {name!r}")
