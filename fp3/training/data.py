"""From a manifest to model batches: checks with clear errors, the collate adapter, the stats adapter.

The Dataset (:class:`fp3.data.dataset.FP3Dataset`) yields items ``pointcloud/<role>`` (To, N, 6),
``proprio`` (To, 7), ``actions`` (Tp, 10) normalised, ``lang_emb`` (D,), ``episode``, ``step``; the model
takes ``point_clouds`` (B, To, V, N, 6) in its view order, ``proprio``, ``lang`` (B, D) and ``actions``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fp3.training.errors import ActionRangeError, TrainingDataError


def check_manifest(path: str | os.PathLike) -> tuple[int, int]:
    """(train episodes, held-out episodes) of a manifest, or a :class:`TrainingDataError` naming what is wrong."""
    from fp3.data.errors import EpisodeFormatError
    from fp3.data.processed import read_manifest

    p = Path(path)
    if not str(path):
        raise TrainingDataError(
            "no manifest given (--manifest PATH, the manifest.json that `fp3 convert` writes)"
        )
    if not p.is_file():
        raise TrainingDataError(f"manifest {p}: no such file")
    try:
        entries = read_manifest(p)
    except EpisodeFormatError as e:
        raise TrainingDataError(str(e)) from e
    if not entries:
        raise TrainingDataError(f"manifest {p}: it lists no episodes")
    missing = [e.path for e in entries if not Path(e.path).is_file()]
    if missing:
        more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
        raise TrainingDataError(
            f"manifest {p}: {len(missing)} episode file(s) missing: {', '.join(missing[:3])}{more}"
        )
    n_train = sum(e.train for e in entries)
    if n_train == 0:
        raise TrainingDataError(f"manifest {p}: no entry has train true (all {len(entries)} are held out)")
    return n_train, len(entries) - n_train


def model_stats(data_stats: Any):
    """The data layer's :class:`fp3.data.normalize.NormStats` as the model's :class:`fp3.model.normalization.NormStats`
    (same min/max, so the same map: both follow robomimic's min-max to +-0.999999, unscaled under 1e-4)."""
    from fp3.model.normalization import NormStats as ModelStats

    if isinstance(data_stats, ModelStats):
        return data_stats
    return ModelStats(
        action_min=np.asarray(data_stats.min).tolist(), action_max=np.asarray(data_stats.max).tolist()
    )


def data_stats(model_stats_: Any):
    """The model's stats as the data layer's (for a fine-tune that keeps its base's normalisation)."""
    from fp3.data.normalize import NormStats as DataStats

    if isinstance(model_stats_, DataStats):
        return model_stats_
    return DataStats(
        min=np.asarray(model_stats_.action_min, np.float64),
        max=np.asarray(model_stats_.action_max, np.float64),
    )


def check_action_range(dataset: Any, *, tol: float = 1e-6) -> None:
    """Every normalised action of ``dataset`` within [-1, 1], or an :class:`ActionRangeError` naming file and step."""
    for ep, acts in enumerate(dataset.actions):
        n = dataset.stats.normalize(acts)
        bad = np.argwhere(np.abs(n) > 1.0 + tol)
        if bad.size:
            t, d = (int(x) for x in bad[0])
            raise ActionRangeError(
                f"{dataset.paths[ep]}: action dimension {d} at step {t} is {acts[t, d]:.6g}, which normalises to "
                f"{n[t, d]:.4f}, outside [-1, 1]: the normalisation stats (min {dataset.stats.min[d]:.6g}, max "
                f"{dataset.stats.max[d]:.6g}) do not cover this data. Recompute them from this data (the default) "
                "or remove the episode."
            )


class Collate:
    """A DataLoader ``collate_fn`` turning dataset items into the model's batch dict (plus ``episode``/``step``).

    A class, not a closure, so it pickles for DataLoader workers started with ``spawn``.
    """

    def __init__(self, views: Sequence[str]) -> None:
        self.views = tuple(views)

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, Any]:
        if any("lang_emb" not in it for it in items):
            raise TrainingDataError(
                "episode(s) without a language embedding (observation/lang_fixed/language_distilbert): re-run "
                "`fp3 convert` with a text encoder so each file stores its instruction's CLIP embedding"
            )
        try:
            pcs = torch.stack(
                [torch.stack([it[f"pointcloud/{v}"] for v in self.views], dim=1) for it in items]
            )
        except KeyError as e:
            raise TrainingDataError(
                f"a sample lacks the point cloud {e.args[0]!r}; the model's views are {list(self.views)}"
            ) from None
        except RuntimeError as e:
            raise TrainingDataError(
                f"point clouds of different sizes in one batch ({e}); convert all episodes with one N"
            ) from None
        return {
            "point_clouds": pcs,
            "proprio": torch.stack([it["proprio"] for it in items]),
            "lang": torch.stack([it["lang_emb"] for it in items]),
            "actions": torch.stack([it["actions"] for it in items]),
            "episode": [int(it["episode"]) for it in items],
            "step": [int(it["step"]) for it in items],
        }


def make_collate(views: Sequence[str]) -> Collate:
    return Collate(views)


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {
        k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()
    }


def describe_items(dataset: Any, batch: dict[str, Any], limit: int = 8) -> str:
    """``file@step`` for the first items of a batch (for error messages)."""
    pairs = [f"{dataset.paths[e]}@{t}" for e, t in zip(batch.get("episode", []), batch.get("step", []))]
    more = f" (+{len(pairs) - limit} more)" if len(pairs) > limit else ""
    return ", ".join(pairs[:limit]) + more
