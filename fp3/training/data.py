"""From dataset items to model batches: the action-range check with a clear error, the collate adapter.

Manifest and episode-file checks are :func:`fp3.data.dataset.select_entries`' (the Dataset runs them).

The Dataset (:class:`fp3.data.dataset.FP3Dataset`) yields items ``pointcloud/<role>`` (To, N, 6),
``proprio`` (To, 7), ``actions`` (Tp, 10) normalised, ``lang_emb`` (D,), ``episode``, ``step``; the model
takes ``point_clouds`` (B, To, V, N, 6) in its view order, ``proprio``, ``lang`` (B, D) and ``actions``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from fp3.training.errors import ActionRangeError, TrainingDataError


def check_action_range(dataset: Any, *, tol: float = 1e-6) -> None:
    """Every normalised action of ``dataset`` within [-1, 1], or an :class:`ActionRangeError` naming file and step."""
    for ep, acts in enumerate(dataset.actions):
        n = dataset.stats.normalize_action(acts)
        bad = np.argwhere(np.abs(n) > 1.0 + tol)
        if bad.size:
            t, d = (int(x) for x in bad[0])
            raise ActionRangeError(
                f"{dataset.paths[ep]}: action dimension {d} at step {t} is {acts[t, d]:.6g}, which normalises to "
                f"{n[t, d]:.4f}, outside [-1, 1]: the normalisation stats (min {dataset.stats.action_min[d]:.6g}, max "
                f"{dataset.stats.action_max[d]:.6g}) do not cover this data. Recompute them from this data (the default) "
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
                "`fp3 convert` with a text encoder so each file stores its instruction's CLIP embedding (without "
                "CLIP weights: --text-encoder fp3.model.language:zero_embedding, a language-free policy)"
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
