"""The action/proprio normalisation stats of a checkpoint: :class:`fp3.data.normalize.NormStats`, re-exported.

There is one ``NormStats`` (robomimic's min-max to [-0.999999, 0.999999], a range under 1e-4 left unscaled,
JSON save/load and the released ``action_normalization_stats`` form); it lives in :mod:`fp3.data.normalize`.
This module keeps the import path ``fp3.model.normalization`` that the runner, its tests and the benchmarks use.
"""

from __future__ import annotations

from fp3.data.errors import StatsError
from fp3.data.normalize import RANGE_EPS, RELEASE_ACTION_KEYS, RELEASE_BOUND, NormStats

__all__ = ["RANGE_EPS", "RELEASE_ACTION_KEYS", "RELEASE_BOUND", "NormStats", "StatsError"]
