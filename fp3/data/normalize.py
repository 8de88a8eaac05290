"""Per-dimension min-max action normalisation to [-1, 1], as the released code does it.

``action_stats_to_normalization_stats`` (robomimic/utils/dataset.py, released): output range
[-0.999999, 0.999999]; ``scale = range / (out_max - out_min)``, ``offset = min - scale * out_min``; a dimension
whose range is under 1e-4 is left unscaled (scale 1, offset = its min). ``normalized = (x - offset) / scale``.
Saved as JSON with the dataset and, by the training code, with the checkpoint; ``to_released`` gives the
checkpoint's ``action_normalization_stats`` layout ``{key: {scale, offset}}``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

OUTPUT_MIN = -0.999999
OUTPUT_MAX = 0.999999
RANGE_EPS = 1e-4
#: file name of the statistics written beside a manifest by ``fp3 convert``
STATS_FILE = "norm_stats.json"
#: the 10-D action's parts, in order, with their widths (released action_keys)
ACTION_KEYS: tuple[tuple[str, int], ...] = (
    ("action/abs_pos", 3),
    ("action/abs_rot_6d", 6),
    ("action/gripper_position", 1),
)


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Min-max statistics of the 10-D action.

    Attributes:
        min: (D,) per-dimension minimum over the training set.
        max: (D,) per-dimension maximum.
        keys: the action keys and widths that make up the D dimensions.
    """

    min: np.ndarray
    max: np.ndarray
    keys: tuple[tuple[str, int], ...] = ACTION_KEYS

    @classmethod
    def from_data(cls, actions: npt.ArrayLike | Sequence[npt.ArrayLike]) -> NormStats:
        """From (T, D) arrays (one per episode, or one stacked array)."""
        arrs = (
            [np.asarray(a, np.float64) for a in actions]
            if isinstance(actions, (list, tuple))
            else [np.asarray(actions, np.float64)]
        )
        allv = np.concatenate([a.reshape(-1, a.shape[-1]) for a in arrs], axis=0)
        if allv.shape[0] == 0:
            raise ValueError("no actions to compute normalisation statistics from")
        if not np.all(np.isfinite(allv)):
            raise ValueError("actions hold NaN or inf; cannot compute normalisation statistics")
        return cls(min=allv.min(axis=0), max=allv.max(axis=0))

    def merge(self, other: NormStats) -> NormStats:
        """Statistics of the union of both data sets (min of mins, max of maxes)."""
        if self.keys != other.keys:
            raise ValueError(f"cannot merge statistics of different actions: {self.keys} vs {other.keys}")
        return NormStats(
            min=np.minimum(self.min, other.min), max=np.maximum(self.max, other.max), keys=self.keys
        )

    @property
    def ignored(self) -> np.ndarray:
        """(D,) True for the dimensions left unscaled (range < 1e-4)."""
        return (self.max - self.min) < RANGE_EPS

    @property
    def scale(self) -> np.ndarray:
        rng = (self.max - self.min).astype(np.float64)
        rng = np.where(self.ignored, OUTPUT_MAX - OUTPUT_MIN, rng)
        return rng / (OUTPUT_MAX - OUTPUT_MIN)

    @property
    def offset(self) -> np.ndarray:
        off = self.min - self.scale * OUTPUT_MIN
        return np.where(self.ignored, self.min - (OUTPUT_MAX + OUTPUT_MIN) / 2.0, off)

    def normalize(self, x: npt.ArrayLike) -> np.ndarray:
        """Raw actions (..., D) to the model's range."""
        return (np.asarray(x, np.float64) - self.offset) / self.scale

    def unnormalize(self, y: npt.ArrayLike) -> np.ndarray:
        """Model outputs (..., D) back to raw actions."""
        return np.asarray(y, np.float64) * self.scale + self.offset

    def to_dict(self) -> dict:
        return {
            "format": "fp3-minmax-1",
            "keys": [[k, w] for k, w in self.keys],
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "scale": self.scale.tolist(),
            "offset": self.offset.tolist(),
            "output_range": [OUTPUT_MIN, OUTPUT_MAX],
            "range_eps": RANGE_EPS,
        }

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        try:
            return cls(
                min=np.asarray(d["min"], np.float64),
                max=np.asarray(d["max"], np.float64),
                keys=tuple((str(k), int(w)) for k, w in d.get("keys", ACTION_KEYS)),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not normalisation statistics (need 'min' and 'max'): {e}") from e

    def save(self, path: str | os.PathLike) -> None:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | os.PathLike) -> NormStats:
        p = Path(path)
        try:
            return cls.from_dict(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError, ValueError) as e:
            raise ValueError(f"{p}: cannot read normalisation statistics: {e}") from e

    def to_released(self) -> dict[str, dict[str, np.ndarray]]:
        """The released checkpoint's ``action_normalization_stats``: ``{key: {"scale": (1, w), "offset": (1, w)}}``."""
        out, i = {}, 0
        for key, w in self.keys:
            out[key] = {
                "scale": self.scale[i : i + w][None].astype(np.float32),
                "offset": self.offset[i : i + w][None].astype(np.float32),
            }
            i += w
        return out


def stats_beside(manifest: str | os.PathLike) -> NormStats | None:
    """The statistics ``fp3 convert`` wrote beside ``manifest`` (``norm_stats.json``), or None if there are none."""
    p = Path(manifest).parent / STATS_FILE
    return NormStats.load(p) if p.is_file() else None
