"""Min-max normalisation stats, as robomimic's ``action_stats_to_normalization_stats`` (the release) does it.

The one :class:`NormStats` of the project: ``fp3 convert`` writes it beside a manifest (``norm_stats.json``),
:class:`fp3.data.dataset.FP3Dataset` normalises actions with it, checkpoints carry it (``normalization.json``)
and :class:`fp3.model.policy.FP3Policy` un-normalises predictions with it. ``fp3.model.normalization`` re-exports
it under its old import path.

Per dimension: ``x_n = (x - offset) / scale`` with ``scale = (max - min) / (hi - lo)``, ``offset = min - scale * lo``
and ``[lo, hi] = [-bound, bound]`` (the release's bound is 0.999999, so a normalised value is always inside
[-1, 1]). A dimension whose range is under ``range_eps`` (1e-4) is left unscaled: ``scale = 1`` and
``offset = min``, so it maps to ``x - min`` (about 0).

Action (10): absolute flange position (3, m, base frame), 6D rotation (first two rows of R), gripper (1).
Proprio (7): DROID ``cartesian_position`` (xyz m, extrinsic Euler "xyz" rad) then gripper position.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fp3.data.errors import StatsError

RELEASE_BOUND = 0.999999
OUTPUT_MIN = -RELEASE_BOUND
OUTPUT_MAX = RELEASE_BOUND
RANGE_EPS = 1e-4
#: file name of the statistics written beside a manifest by ``fp3 convert``
STATS_FILE = "norm_stats.json"
#: the released checkpoint's action keys, in the order they make up the 10-D action, with their widths
RELEASE_ACTION_KEYS: tuple[tuple[str, int], ...] = (
    ("action/abs_pos", 3),
    ("action/abs_rot_6d", 6),
    ("action/gripper_position", 1),
)
ACTION_KEYS = RELEASE_ACTION_KEYS
#: the ``format`` tag of :meth:`NormStats.to_dict`
FORMAT = "fp3-normstats-1"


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


def _pooled(x: npt.ArrayLike | Sequence[npt.ArrayLike], name: str) -> np.ndarray:
    """(M, D) of one (..., D) array or of a list of them (one per episode, lengths may differ)."""
    arrs = (
        [np.asarray(a, np.float64) for a in x]
        if isinstance(x, (list, tuple))
        else [np.asarray(x, np.float64)]
    )
    if not arrs:
        raise StatsError(f"no {name} to compute normalisation statistics from")
    allv = np.concatenate([a.reshape(-1, a.shape[-1]) for a in arrs], axis=0)
    if allv.shape[0] == 0:
        raise StatsError(f"no {name} to compute normalisation statistics from")
    if not np.all(np.isfinite(allv)):
        raise StatsError(f"{name} hold NaN or inf; cannot compute normalisation statistics")
    return allv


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
        n = len(np.asarray(self.action_min).reshape(-1))
        object.__setattr__(self, "action_min", _tuple(self.action_min, n, "action_min"))
        object.__setattr__(self, "action_max", _tuple(self.action_max, n, "action_max"))
        if (self.proprio_min is None) != (self.proprio_max is None):
            raise StatsError("normalisation stats: give both proprio_min and proprio_max, or neither")
        if self.proprio_min is not None:
            m = len(np.asarray(self.proprio_min).reshape(-1))
            object.__setattr__(self, "proprio_min", _tuple(self.proprio_min, m, "proprio_min"))
            object.__setattr__(self, "proprio_max", _tuple(self.proprio_max, m, "proprio_max"))
        if any(a > b for a, b in zip(self.action_min, self.action_max)):
            raise StatsError("normalisation stats: action_min exceeds action_max somewhere")

    # -------------------------------------------------------------------------------------------- maths
    @property
    def ignored(self) -> np.ndarray:
        """(D,) True for the action dimensions left unscaled (range under ``range_eps``)."""
        return (np.array(self.action_max) - np.array(self.action_min)) < self.range_eps

    @property
    def scale(self) -> np.ndarray:
        """(D,) per-dimension action scale."""
        return _scale_offset(
            np.array(self.action_min), np.array(self.action_max), self.bound, self.range_eps
        )[0]

    @property
    def offset(self) -> np.ndarray:
        """(D,) per-dimension action offset."""
        return _scale_offset(
            np.array(self.action_min), np.array(self.action_max), self.bound, self.range_eps
        )[1]

    def proprio_scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        if self.proprio_min is None or self.proprio_max is None:
            raise StatsError("normalisation stats have no proprio min/max")
        return _scale_offset(
            np.array(self.proprio_min), np.array(self.proprio_max), self.bound, self.range_eps
        )

    def normalize_action(self, a: npt.ArrayLike) -> np.ndarray:
        """Raw actions (..., D) to the model's range."""
        s, o = _scale_offset(np.array(self.action_min), np.array(self.action_max), self.bound, self.range_eps)
        return (np.asarray(a, dtype=np.float64) - o) / s

    def unnormalize_action(self, a: npt.ArrayLike) -> np.ndarray:
        """Model outputs (..., D) back to raw actions."""
        s, o = _scale_offset(np.array(self.action_min), np.array(self.action_max), self.bound, self.range_eps)
        return np.asarray(a, dtype=np.float64) * s + o

    def normalize_proprio(self, p: npt.ArrayLike) -> np.ndarray:
        s, o = self.proprio_scale_offset()
        return (np.asarray(p, dtype=np.float64) - o) / s

    # -------------------------------------------------------------------------------------------- building
    @classmethod
    def from_data(
        cls,
        actions: npt.ArrayLike | Sequence[npt.ArrayLike],
        proprio: npt.ArrayLike | Sequence[npt.ArrayLike] | None = None,
        **kw: Any,
    ) -> NormStats:
        """Stats of (T, 10) actions (and (T, 7) proprio) pooled over all training steps; each may be one array
        or a list of per-episode arrays."""
        a = _pooled(actions, "actions")
        p = None if proprio is None else _pooled(proprio, "proprio")
        return cls(
            action_min=a.min(0),
            action_max=a.max(0),
            proprio_min=None if p is None else p.min(0),
            proprio_max=None if p is None else p.max(0),
            **kw,
        )

    def merge(self, other: NormStats) -> NormStats:
        """Statistics of the union of both data sets (min of mins, max of maxes)."""
        if len(self.action_min) != len(other.action_min):
            raise StatsError(
                f"cannot merge statistics of {len(self.action_min)}-D and {len(other.action_min)}-D actions"
            )
        if (self.bound, self.range_eps) != (other.bound, other.range_eps):
            raise StatsError("cannot merge statistics with different bound or range_eps")
        if (self.proprio_min is None) != (other.proprio_min is None):
            raise StatsError("cannot merge statistics where only one has proprio min/max")
        pmin = pmax = None
        if self.proprio_min is not None and other.proprio_min is not None:
            pmin = np.minimum(self.proprio_min, other.proprio_min)
            pmax = np.maximum(self.proprio_max, other.proprio_max)  # type: ignore[arg-type]
        return NormStats(
            action_min=np.minimum(self.action_min, other.action_min),
            action_max=np.maximum(self.action_max, other.action_max),
            proprio_min=pmin,
            proprio_max=pmax,
            bound=self.bound,
            range_eps=self.range_eps,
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
        width = sum(n for _, n in RELEASE_ACTION_KEYS)
        if len(self.action_min) != width:
            raise StatsError(
                f"the released stats layout is {width}-D ({RELEASE_ACTION_KEYS}); these are {len(self.action_min)}-D"
            )
        s, o = self.scale, self.offset
        out = {}
        i = 0
        for key, n in RELEASE_ACTION_KEYS:
            out[key] = {
                "scale": s[i : i + n].reshape(1, n).astype(np.float32),
                "offset": o[i : i + n].reshape(1, n).astype(np.float32),
            }
            i += n
        return out

    # -------------------------------------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, source: str = "stats") -> NormStats:
        """Read :meth:`to_dict` output; also the data layer's earlier ``fp3-minmax-1`` files (``min``/``max``)."""
        if not isinstance(d, dict):
            raise StatsError(f"{source}: normalisation stats must be a JSON object, got {type(d).__name__}")
        d = dict(d)
        fmt = d.pop("format", FORMAT)
        if fmt == "fp3-minmax-1":  # written by fp3 convert before the two stats classes became one
            try:
                return cls(
                    action_min=d["min"], action_max=d["max"], range_eps=float(d.get("range_eps", RANGE_EPS))
                )
            except KeyError as e:
                raise StatsError(f"{source}: normalisation stats lack {e.args[0]!r}") from None
        if fmt != FORMAT:
            raise StatsError(f"{source}: unknown normalisation-stats format {fmt!r} (expected {FORMAT!r})")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise StatsError(f"{source}: unknown normalisation-stats field(s) {unknown}")
        try:
            return cls(**d)
        except TypeError as e:
            raise StatsError(f"{source}: {e}") from e
        except StatsError as e:
            raise StatsError(f"{source}: {e}") from e

    def save(self, path: str | os.PathLike) -> None:
        """Write the stats as JSON (the folder is created)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | os.PathLike) -> NormStats:
        """Read stats saved by :meth:`save`; :class:`StatsError` names the file if it cannot."""
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise StatsError(f"{p}: cannot read normalisation statistics: {e}") from e
        return cls.from_dict(d, source=str(p))


def stats_beside(manifest: str | os.PathLike) -> NormStats | None:
    """The statistics ``fp3 convert`` wrote beside ``manifest`` (``norm_stats.json``), or None if there are none."""
    p = Path(manifest).parent / STATS_FILE
    return NormStats.load(p) if p.is_file() else None
