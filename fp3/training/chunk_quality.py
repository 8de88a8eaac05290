"""Chunk quality: how clean, steady and right the sampled action chunks are, beside the demos' own figures.

The held-out loss hides an under-trained denoiser (issue 24: loss 0.034, yet chunks that shake by 48 mm where
the demos move 1.5 mm). These figures show it. For held-out windows and fixed noise, S chunks are sampled per
window (one per noise seed) and compared, in robot units (metres, the 6D rotation, the gripper in [0, 1]):

* ``chunk_jerk_mm``: the within-chunk jerk, the norm of the second difference of the chunk's positions,
  ``|p[t+1] - 2 p[t] + p[t-1]|`` in mm, mean over the chunk's Tp - 2 inner steps, the seeds and the windows;
* ``chunk_seed_spread_mm``: the mean distance between two chunks of the same window sampled from different
  noise seeds, ``|p_s[t] - p_s'[t]|`` in mm, mean over every pair of seeds s < s', the chunk's steps and the
  windows (a mean pairwise distance, not a standard deviation; needs 2 seeds or more);
* ``chunk_pos_err_mm`` and ``chunk_rot_err_deg``: the distance (mm) and the rotation angle (degrees, between
  the rotations of the 6D actions) to the recorded actions over the executed steps, indices
  ``obs_horizon - 1 .. obs_horizon - 1 + action_horizon - 1``, mean over those steps, the seeds and windows;
* ``chunk_gripper_crossings``: how often the gripper action crosses 0.5 within a chunk (consecutive steps on
  either side of it, the whole chunk), mean over the seeds and windows.

Each comes with ``<name>_demos``, the same figure computed on the recorded action windows (the demos' jerk
and crossings; their spread and errors are 0 by definition), so a figure is read against what the data does.

:func:`chunk_quality` does the maths on chunks in robot units; :func:`held_out_chunks` samples them from any
``sample(batch, noise)`` callable (the training loop passes its wrapped model, :func:`checkpoint_chunk_quality`
a loaded checkpoint: ``scripts/chunk_quality.py``). Seed 0's noise is the one the loop's ``val/action_*``
figures have always used, so ``val/action_pos_err_mm`` is ``chunk_pos_err_mm`` of seed 0 alone.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

#: the figures, in the order they are logged (each also as ``<name>_demos``)
FIGURES = (
    "chunk_jerk_mm",
    "chunk_seed_spread_mm",
    "chunk_pos_err_mm",
    "chunk_rot_err_deg",
    "chunk_gripper_crossings",
)
#: the held-out noise of seed s is drawn from a generator seeded ``seed + NOISE_SEED_OFFSET + s``
NOISE_SEED_OFFSET = 12345
#: the gripper action's closed / open threshold (0 open, 1 closed)
GRIPPER_THRESHOLD = 0.5


# ------------------------------------------------------------------------------------------------ per chunk
def executed_steps(obs_horizon: int, action_horizon: int) -> slice:
    """The chunk steps a runner executes: ``obs_horizon - 1 .. obs_horizon - 1 + action_horizon - 1``."""
    return slice(obs_horizon - 1, obs_horizon - 1 + action_horizon)


def jerk_mm(chunks: np.ndarray) -> np.ndarray:
    """Per chunk (..., Tp, >=3) in metres: the mean norm of the positions' second difference, in mm (...)."""
    p = np.asarray(chunks)[..., :3]
    if p.shape[-2] < 3:
        raise ValueError(f"the jerk needs chunks of 3 steps or more, got {p.shape[-2]}")
    d2 = p[..., 2:, :] - 2.0 * p[..., 1:-1, :] + p[..., :-2, :]
    return np.linalg.norm(d2, axis=-1).mean(axis=-1) * 1000.0


def gripper_crossings(chunks: np.ndarray, threshold: float = GRIPPER_THRESHOLD) -> np.ndarray:
    """Per chunk (..., Tp, 10): how many times the gripper action (the last number) crosses ``threshold``."""
    closed = np.asarray(chunks)[..., -1] >= threshold
    return (closed[..., 1:] != closed[..., :-1]).sum(axis=-1).astype(np.float64)


def step_distances(pred: np.ndarray, truth: np.ndarray, steps: slice = slice(None)) -> np.ndarray:
    """Per chunk step (..., Tp, >=3) in metres: the distance (m) to ``truth`` at the chunk steps ``steps``."""
    d = np.asarray(pred)[..., steps, :3] - np.asarray(truth)[..., steps, :3]
    return np.linalg.norm(d, axis=-1)


def position_error_mm(pred: np.ndarray, truth: np.ndarray, steps: slice = slice(None)) -> np.ndarray:
    """Per chunk (..., Tp, >=3): the mean distance (mm) to ``truth`` over the chunk steps ``steps``."""
    return step_distances(pred, truth, steps).mean(axis=-1) * 1000.0


def rotation_error_deg(pred: np.ndarray, truth: np.ndarray, steps: slice = slice(None)) -> np.ndarray:
    """Per chunk (..., Tp, >=9): the mean angle (degrees) between the rotations of the 6D actions (numbers 3..8,
    the first two rows of R; robot.geometry's conversion, as ``fp3.model.fast.chunk_errors``) over ``steps``."""
    from robot.geometry import rotation_from_6d

    Ra = rotation_from_6d(np.asarray(pred)[..., steps, 3:9])
    Rb = rotation_from_6d(np.asarray(truth)[..., steps, 3:9])
    cos = (np.einsum("...ji,...ji->...", Ra, Rb) - 1.0) / 2.0  # trace(Ra^T Rb) = sum_ij Ra_ji Rb_ji
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).mean(axis=-1)


def seed_spread_mm(chunks: np.ndarray) -> np.ndarray:
    """Per window, chunks (S, ..., Tp, >=3) of S noise seeds: the mean distance (mm) between two seeds' chunks,
    over every pair s < s' and the chunk's steps (...). Needs S >= 2."""
    c = np.asarray(chunks)
    if c.shape[0] < 2:
        raise ValueError(f"the spread across noise seeds needs 2 seeds or more, got {c.shape[0]}")
    pairs = [position_error_mm(c[a], c[b]) for a, b in itertools.combinations(range(c.shape[0]), 2)]
    return np.mean(pairs, axis=0)


# ------------------------------------------------------------------------------------------------ the figures
def chunk_quality(
    pred: np.ndarray, demos: np.ndarray, *, obs_horizon: int, action_horizon: int
) -> dict[str, float]:
    """The figures (module docstring) of sampled chunks ``pred`` (S, B, Tp, 10), S noise seeds of B windows, or
    (B, Tp, 10) for one seed, against the recorded windows ``demos`` (B, Tp, 10), both in robot units.

    Returns each of :data:`FIGURES` and ``<name>_demos``; ``chunk_seed_spread_mm`` only with 2 seeds or more."""
    p = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(demos, dtype=np.float64)
    if p.ndim == 3:
        p = p[None]
    if p.ndim != 4 or p.shape[1:] != gt.shape or gt.shape[-1] < 10:
        raise ValueError(
            f"chunks (S, B, Tp, 10) and demos (B, Tp, 10) of the same windows, got {p.shape} and {gt.shape}"
        )
    ex = executed_steps(obs_horizon, action_horizon)
    if not 0 <= ex.start < ex.stop <= gt.shape[-2]:
        raise ValueError(
            f"obs_horizon {obs_horizon} and action_horizon {action_horizon} do not fit chunks of {gt.shape[-2]}"
        )
    out = {
        "chunk_jerk_mm": float(jerk_mm(p).mean()),
        "chunk_jerk_mm_demos": float(jerk_mm(gt).mean()),
    }
    if p.shape[0] > 1:
        out["chunk_seed_spread_mm"] = float(seed_spread_mm(p).mean())
        out["chunk_seed_spread_mm_demos"] = 0.0
    out["chunk_pos_err_mm"] = float(position_error_mm(p, gt[None], ex).mean())
    out["chunk_pos_err_mm_demos"] = 0.0
    out["chunk_rot_err_deg"] = float(rotation_error_deg(p, gt[None], ex).mean())
    out["chunk_rot_err_deg_demos"] = 0.0
    out["chunk_gripper_crossings"] = float(gripper_crossings(p).mean())
    out["chunk_gripper_crossings_demos"] = float(gripper_crossings(gt).mean())
    return out


def describe(figures: dict[str, float], prefix: str = "") -> str:
    """``name value (demos value), ...``: each figure beside its ``_demos`` partner (others as ``name value``)."""
    parts = []
    for k, x in figures.items():
        if k.endswith("_demos") and k.removesuffix("_demos") in figures:
            continue
        demo = figures.get(k + "_demos")
        parts.append(f"{k.removeprefix(prefix)} {x:.4g}" + ("" if demo is None else f" (demos {demo:.4g})"))
    return ", ".join(parts)


# ------------------------------------------------------------------------------------------------ sampling
def held_out_windows(n_windows: int, n_items: int) -> list[int]:
    """``n_items`` window indices spread evenly over ``n_windows`` held-out windows (fixed from step to step)."""
    return sorted({round(x) for x in np.linspace(0, n_windows - 1, min(n_items, n_windows))})


def seed_noise(seed: int, n_seeds: int, shape: Sequence[int]) -> torch.Tensor:
    """(S, *shape) standard-normal noise; seed s's from a generator seeded ``seed + NOISE_SEED_OFFSET + s``."""
    return torch.stack(
        [
            torch.randn(tuple(shape), generator=torch.Generator().manual_seed(seed + NOISE_SEED_OFFSET + s))
            for s in range(n_seeds)
        ]
    )


@torch.no_grad()
def held_out_chunks(
    sample: Callable[[dict[str, Any], torch.Tensor], torch.Tensor],
    dataset: Any,
    *,
    pred_horizon: int,
    action_dim: int,
    items: int,
    seeds: int,
    seed: int,
    collate: Callable[[list[dict[str, Any]]], dict[str, Any]],
    device: torch.device | str = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """(sampled chunks (S, B, Tp, A), recorded windows (B, Tp, A)), both normalised, for ``items`` windows of
    ``dataset`` (:func:`held_out_windows`) and ``seeds`` noise seeds (:func:`seed_noise`).

    ``sample(batch, noise (B, Tp, A)) -> chunk (B, Tp, A)`` runs once per seed on the whole batch of windows;
    the caller puts the model in eval mode."""
    from fp3.training.data import to_device

    idx = held_out_windows(len(dataset), items)
    batch = to_device(collate([dataset[i] for i in idx]), torch.device(device))
    noise = seed_noise(seed, seeds, (len(idx), pred_horizon, action_dim))
    pred = np.stack([sample(batch, noise[s].to(device)).float().cpu().numpy() for s in range(seeds)])
    return pred, batch["actions"].float().cpu().numpy()


# ------------------------------------------------------------------------------------------------ checkpoints
def checkpoint_folders(path: str | Path) -> list[Path]:
    """The checkpoint folders ``path`` names: itself, or every ``checkpoints/step_*`` of a run folder (in order)."""
    from fp3.training import state as tstate

    p = Path(path)
    if (p / "checkpoints").is_dir():
        found = [f for _, f in tstate.list_checkpoints(p)]
        if not found:
            raise FileNotFoundError(f"{p}: no complete checkpoint in {p / 'checkpoints'}")
        return found
    return [p]


def load_for_quality(path: str | Path, *, ema: bool = True, device: str = "cpu"):
    """(model in eval mode, stats, extra, which weights: "ema" or "raw") of one checkpoint folder: ours, a
    training run's ``step_*`` (with its EMA weights when ``ema`` and the run kept them) or a LoRA one (on the base
    it recorded)."""
    from safetensors.torch import load_file

    from fp3.model.checkpoint import load_checkpoint, load_extra
    from fp3.training import lora as tlora
    from fp3.training import state as tstate

    p = Path(path)
    if tlora.is_adapter_checkpoint(p):
        model, stats, _ = tlora.load_lora_checkpoint(p, device=device)
        extra = load_extra(p)
    else:
        model, stats, extra = load_checkpoint(p, device=device)
    weights = "raw"
    if ema and (p / tstate.EMA_FILE).is_file():
        params = dict(model.named_parameters())
        with torch.no_grad():
            for k, v in load_file(str(p / tstate.EMA_FILE)).items():
                params[k].copy_(v.to(params[k].dtype))
        weights = "ema"
    if stats is None:
        raise ValueError(f"checkpoint {p}: no normalization.json (an untrained model has no action range)")
    return model.eval(), stats, extra, weights


def checkpoint_chunk_quality(
    path: str | Path,
    manifest: str | Path,
    *,
    ema: bool = True,
    items: int | None = None,
    seeds: int | None = None,
    seed: int | None = None,
    device: str = "cpu",
) -> dict[str, Any]:
    """The figures of one checkpoint folder on the held-out windows of ``manifest`` (entries with train false).

    ``items``, ``seeds`` and ``seed`` default to the run's own (``action_eval_items``, ``chunk_seeds``, ``seed``
    of the train config the checkpoint records; else 16, 3, 1), so the raw weights of a run's checkpoint give
    the figures its training log shows at that step. Returns the figures plus ``step``, ``weights``,
    ``windows`` and ``seeds``."""
    from fp3.data.dataset import DatasetConfig, FP3Dataset
    from fp3.training.data import make_collate

    model, stats, extra, weights = load_for_quality(path, ema=ema, device=device)
    mc = model.cfg
    tc = extra.get("train_config") or {}
    items = int(tc.get("action_eval_items", 16)) if items is None else items
    seeds = int(tc.get("chunk_seeds", 3) or 3) if seeds is None else seeds
    seed = int(tc.get("seed", 1)) if seed is None else seed
    if items < 1 or seeds < 1:
        raise ValueError(f"windows and seeds must be >= 1, got {items} and {seeds}")
    ds_cfg = DatasetConfig(obs_horizon=mc.obs_horizon, pred_horizon=mc.pred_horizon, roles=tuple(mc.views))
    val = FP3Dataset(manifest, split="val", stats=stats, config=ds_cfg)
    pred, gt = held_out_chunks(
        lambda batch, noise: model.sample(batch, noise=noise),
        val,
        pred_horizon=mc.pred_horizon,
        action_dim=mc.action_dim,
        items=items,
        seeds=seeds,
        seed=seed,
        collate=make_collate(mc.views),
        device=device,
    )
    figures = chunk_quality(
        stats.unnormalize_action(pred),
        stats.unnormalize_action(gt),
        obs_horizon=mc.obs_horizon,
        action_horizon=mc.action_horizon,
    )
    return {
        "step": extra.get("step"),
        "weights": weights,
        "windows": len(held_out_windows(len(val), items)),
        "seeds": seeds,
        **figures,
    }


__all__ = [
    "FIGURES",
    "checkpoint_chunk_quality",
    "checkpoint_folders",
    "chunk_quality",
    "describe",
    "executed_steps",
    "gripper_crossings",
    "held_out_chunks",
    "held_out_windows",
    "jerk_mm",
    "load_for_quality",
    "position_error_mm",
    "rotation_error_deg",
    "seed_noise",
    "step_distances",
]
