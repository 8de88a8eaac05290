"""Min-max normalisation stats, as robomimic's ``action_stats_to_normalization_stats`` (the release) does it.

Per dimension: ``x_n = (x - offset) / scale`` with ``scale = (max - min) / (hi - lo)``, ``offset = min - scale * lo``
and ``[lo, hi] = [-bound, bound]`` (the release's bound is 0.999999, so a normalised value is always inside
[-1, 1]). A dimension whose range is under ``range_eps`` (1e-4) is left unscaled: ``scale = 1`` and
``offset = min``, so it maps to ``x - min`` (about 0).

Action (10): absolute flange position (3, m, base frame), 6D rotation (first two rows of R), gripper (1).
Proprio (7): DROID ``cartesian_position`` (xyz m, extrinsic Euler "xyz" rad) then gripper position.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

RELEASE_BOUND = 0.999999
RANGE_EPS = 1e-4
#: the released checkpoint's action keys, in the order they make up the 10-D action
RELEASE_ACTION_KEYS: tuple[tuple[str, int], ...] = (
    ("action/abs_pos", 3),
    ("action/abs_rot_6d", 6),
    ("action/gripper_position", 1),
)


class StatsError(ValueError):
    """Normalisation stats that are malformed (names the field)."""


def _tuple(x: npt.ArrayLike, n: int, name: str) -> tuple[float, ...]:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise StatsError(f"normalisation stats: {name} must have {n} numbers, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise StatsError(f"normalisation stats: {name} has non-finite values")
    return tuple(float(v) for v in a)


def _scale_offset(
    lo_in: np.ndarray, hi_in: np.ndarray, bound: float, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    rng = hi_in - lo_in
    ignore = rng < eps
    rng = np.where(ignore, 2 * bound, rng)
    scale = rng / (2 * bound)
    offset = lo_in + scale * bound
    offset = np.where(ignore, lo_in, offset)
    return scale, offset


@dataclasses.dataclass(frozen=True)
class NormStats:
    """Per-dimension min/max of the actions (10) and, optionally, the proprio (7)."""

    action_min: tuple[float, ...]
    action_max: tuple[float, ...]
    proprio_min: tuple[float, ...] | None = None
    proprio_max: tuple[float, ...] | None = None
    bound: float = RELEASE_BOUND
    range_eps: float = RANGE_EPS

    def __post_init__(self) -> None:
        n = len(self.action_min)
        object.__setattr__(self, "action_min", _tuple(self.action_min, n, "action_min"))
        object.__setattr__(self, "action_max", _tuple(self.action_max, n, "action_max"))
        if (self.proprio_min is None) != (self.proprio_max is None):
            raise StatsError("normalisation stats: give both proprio_min and proprio_max, or neither")
        if self.proprio_min is not None:
            m = len(self.proprio_min)
            object.__setattr__(self, "proprio_min", _tuple(self.proprio_min, m, "proprio_min"))
            object.__setattr__(self, "proprio_max", _tuple(self.proprio_max, m, "proprio_max"))
        if any(a > b for a, b in zip(self.action_min, self.action_max)):
            raise StatsError("normalisation stats: action_min exceeds action_max somewhere")

    # -------------------------------------------------------------------------------------------- maths
    def action_scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        return _scale_offset(np.array(self.action_min), np.array(self.action_max), self.bound, self.range_eps)

    def proprio_scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        if self.proprio_min is None:
            raise StatsError("normalisation stats have no proprio min/max")
        return _scale_offset(
            np.array(self.proprio_min), np.array(self.proprio_max), self.bound, self.range_eps
        )

    def normalize_action(self, a: npt.ArrayLike) -> np.ndarray:
        s, o = self.action_scale_offset()
        return (np.asarray(a, dtype=np.float64) - o) / s

    def unnormalize_action(self, a: npt.ArrayLike) -> np.ndarray:
        s, o = self.action_scale_offset()
        return np.asarray(a, dtype=np.float64) * s + o

    def normalize_proprio(self, p: npt.ArrayLike) -> np.ndarray:
        s, o = self.proprio_scale_offset()
        return (np.asarray(p, dtype=np.float64) - o) / s

    # -------------------------------------------------------------------------------------------- building
    @classmethod
    def from_data(cls, actions: npt.ArrayLike, proprio: npt.ArrayLike | None = None, **kw: Any) -> NormStats:
        """Stats of (T, 10) actions (and (T, 7) proprio) pooled over all training steps."""
        a = np.asarray(actions, dtype=np.float64)
        a = a.reshape(-1, a.shape[-1])
        p = None if proprio is None else np.asarray(proprio, dtype=np.float64)
        if p is not None:
            p = p.reshape(-1, p.shape[-1])
        return cls(
            action_min=a.min(0),
            action_max=a.max(0),
            proprio_min=None if p is None else p.min(0),
            proprio_max=None if p is None else p.max(0),
            **kw,
        )

    @classmethod
    def from_release(cls, stats: dict[str, Any], *, source: str = "checkpoint") -> NormStats:
        """From the released checkpoint's ``action_normalization_stats`` ``{key: {scale, offset}}``.

        ``min = offset - scale * bound`` and ``max = offset + scale * bound`` give the same map back, including
        the unscaled dimensions (their reconstructed range is 2 * bound, scale 1, offset ``min``).
        """
        mins: list[float] = []
        maxs: list[float] = []
        for key, n in RELEASE_ACTION_KEYS:
            if key not in stats:
                raise StatsError(f"{source}: action_normalization_stats lacks {key!r} (has {sorted(stats)})")
            entry = stats[key]
            try:
                scale = np.asarray(entry["scale"], dtype=np.float64).reshape(-1)
                offset = np.asarray(entry["offset"], dtype=np.float64).reshape(-1)
            except (KeyError, TypeError) as e:
                raise StatsError(
                    f"{source}: action_normalization_stats[{key!r}] needs 'scale' and 'offset'"
                ) from e
            if scale.shape != (n,) or offset.shape != (n,):
                raise StatsError(f"{source}: action_normalization_stats[{key!r}] must have {n} numbers")
            mins += list(offset - scale * RELEASE_BOUND)
            maxs += list(offset + scale * RELEASE_BOUND)
        return cls(action_min=mins, action_max=maxs, bound=RELEASE_BOUND)

    def to_release(self) -> dict[str, dict[str, np.ndarray]]:
        """The release's ``{key: {scale, offset}}`` form (arrays shaped (1, n), as robomimic stores them)."""
        s, o = self.action_scale_offset()
        out = {}
        i = 0
        for key, n in RELEASE_ACTION_KEYS:
            out[key] = {
                "scale": s[i : i + n].reshape(1, n).astype(np.float32),
                "offset": o[i : i + n].reshape(1, n).astype(np.float32),
            }
            i += n
        return out

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "stats") -> NormStats:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise StatsError(f"{source}: unknown normalisation-stats field(s) {unknown}")
        try:
            return cls(**d)
        except TypeError as e:
            raise StatsError(f"{source}: {e}") from e
