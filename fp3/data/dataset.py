"""The FP3 training dataset: windows over processed episodes, aligned exactly as the released code does.

Alignment (robomimic ``SequenceDataset.get_sequence_from_demo`` with ``frame_stack=2``, ``seq_length=15``,
``pad_frame_stack=pad_seq_length=True``, then ``MDT.process_batch_for_training`` keeping ``obs[:, :To]`` and
``actions[:, :Tp]``): an episode of T steps gives T samples, one per t in [0, T). Sample t holds

- observations at steps ``t-1, t`` (To = 2);
- actions at steps ``t-1 .. t+14`` (Tp = 16);

with indices clamped to [0, T-1], i.e. the first / last step repeated (robomimic's ``pad_same``). Action
``k`` of the window is the target for step ``t-1+k``; the policy executes ``k = To-1 .. To-1+Ta-1``.

Each item is a dict of torch tensors:
``pointcloud/<role>`` (To, N, 6) float32, ``proprio`` (To, 7) (cartesian_position 6 + gripper 1, raw),
``actions`` (Tp, 10) normalised to [-1, 1] (abs_pos 3, abs_rot_6d 6, gripper 1), ``lang_emb`` (D,) when the files
have an embedding, plus ``instruction`` (str), ``episode`` and ``step`` (ints).

HDF5 handles are opened lazily per worker process (never shared through fork), so any number of DataLoader
workers is safe.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.utils.data

from fp3.data.errors import (
    EmptySplitError,
    EpisodeFormatError,
    ManifestError,
    MissingEpisodeError,
    NonFiniteSampleError,
)
from fp3.data.normalize import NormStats
from fp3.data.processed import ManifestEntry, ProcessedFile, read_manifest


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Attributes:
    obs_horizon: To, observation frames per sample (FP3: 2, t-1 and t).
    pred_horizon: Tp, actions per sample (FP3: 16, t-1 .. t+14).
    roles: the views to load.
    point_dropout: apply FP3's U(0, 0.8) point dropout to each cloud (a training transform; off for
        validation).
    dropout_max_ratio: upper bound of the dropout ratio.
    seed: seeds the augmentation (mixed with the sample index and the epoch-free worker RNG).
    max_open_files: HDF5 handles kept open per worker.
    """

    obs_horizon: int = 2
    pred_horizon: int = 16
    roles: tuple[str, ...] = ("wrist", "third_person")
    point_dropout: bool = False
    dropout_max_ratio: float = 0.8
    seed: int = 0
    max_open_files: int = 64


def window_indices(
    t: int, length: int, *, obs_horizon: int = 2, pred_horizon: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """(observation steps, action steps) of sample ``t`` in an episode of ``length`` steps, edge-padded."""
    first = t - (obs_horizon - 1)
    obs = np.clip(np.arange(first, t + 1), 0, length - 1)
    act = np.clip(np.arange(first, first + pred_horizon), 0, length - 1)
    return obs, act


SPLITS = ("train", "val", "all")


def select_entries(
    source: str | os.PathLike | Sequence[ManifestEntry | str | os.PathLike], split: str = "train"
) -> list[ManifestEntry]:
    """The entries of ``split`` (``train``: train true, ``val``: train false, ``all``), every file checked to exist.

    ``source`` is a manifest path or a sequence of :class:`ManifestEntry` / file paths (all counted as train).
    Raises :class:`ManifestError` (no or unreadable manifest), :class:`EmptySplitError` (nothing in the split)
    or :class:`MissingEpisodeError` (listed files that are not there), each naming the manifest, split and paths.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
    if isinstance(source, (str, os.PathLike)):
        if not str(source):
            raise ManifestError("no manifest given (the manifest.json that `fp3 convert` writes)")
        name = f"manifest {Path(source)}"
        if Path(source).is_dir():
            raise ManifestError(f"{name}: is a folder; give the manifest.json in it")
        if not Path(source).is_file():
            raise ManifestError(f"{name}: no such file")
        entries = read_manifest(source)
    else:
        name = "episode list"
        entries = [e if isinstance(e, ManifestEntry) else ManifestEntry(path=str(e), lang="") for e in source]
    if not entries:
        raise EmptySplitError(f"{name} lists no episodes")
    chosen = [e for e in entries if split == "all" or e.train == (split == "train")]
    if not chosen:
        n = len(entries)
        why = f"no entry has train true (all {n} are held out)" if split == "train" else f"all {n} are train"
        raise EmptySplitError(f"{name}: no episodes for split {split!r}: {why}")
    missing = [e.path for e in chosen if not Path(e.path).is_file()]
    if missing:
        more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
        raise MissingEpisodeError(
            f"{name}: {len(missing)} episode file(s) of split {split!r} missing: {', '.join(missing[:3])}{more}"
        )
    return chosen


class FP3Dataset(torch.utils.data.Dataset):
    """A torch ``Dataset`` over a manifest (or a list of processed files).

    Args:
        source: a manifest path, or a sequence of :class:`ManifestEntry` / file paths.
        split: ``"train"`` (entries with train true), ``"val"`` or ``"all"``.
        stats: action normalisation statistics; ``None`` computes them from this dataset's episodes (use the
            training set's stats for validation).
        config: windows and augmentation.

    Raises the manifest errors of :func:`select_entries` (each names the manifest, the split and the paths),
    :class:`EpisodeFormatError` for a file that lacks a view or disagrees with the others, and
    :class:`NonFiniteSampleError` for NaN/inf actions or proprio.
    """

    def __init__(
        self,
        source: str | os.PathLike | Sequence[ManifestEntry | str | os.PathLike],
        *,
        split: str = "train",
        stats: NormStats | None = None,
        config: DatasetConfig | None = None,
    ) -> None:
        self.config = config or DatasetConfig()
        entries = select_entries(source, split)
        self.entries = entries
        self.paths = [Path(e.path) for e in entries]
        self.proprio: list[np.ndarray] = []
        self.actions: list[np.ndarray] = []
        self.instructions: list[str] = []
        self.lang: list[np.ndarray | None] = []
        self.lengths: list[int] = []
        self.n_points: dict[str, int] = {}
        perception: dict[str, Any] = {}
        for e, p in zip(entries, self.paths):
            with ProcessedFile(p) as f:
                missing = [r for r in self.config.roles if r not in f.roles]
                if missing:
                    raise EpisodeFormatError(f"{p}: no cloud for view(s) {missing}")
                ld = f.low_dim()
                self.proprio.append(
                    np.concatenate([ld["cartesian_position"], ld["gripper_position"]], axis=1).astype(
                        np.float32
                    )
                )
                self.actions.append(
                    np.concatenate([ld["abs_pos"], ld["abs_rot_6d"], ld["action_gripper"]], axis=1)
                )
                self.instructions.append(f.instruction or e.lang)
                self.lang.append(f.language_embedding())
                self.lengths.append(f.length)
                self.n_points[str(p)] = f.n_points
                perception[str(p)] = (f.settings or {}).get("perception")
            for name, arr in (("proprio", self.proprio[-1]), ("actions", self.actions[-1])):
                bad = np.argwhere(~np.isfinite(arr))
                if bad.size:
                    raise NonFiniteSampleError(f"{p}: non-finite {name} at step {int(bad[0, 0])}")
        with_lang = [p for p, e in zip(self.paths, self.lang) if e is not None]
        if with_lang and len(with_lang) != len(self.paths):
            without = next(p for p, e in zip(self.paths, self.lang) if e is None)
            raise EpisodeFormatError(
                f"{without}: no language embedding, while {with_lang[0]} has one; convert all episodes with the same "
                "--text-encoder (or none) so that batches agree"
            )
        if len(set(self.n_points.values())) > 1:
            first, n_first = next(iter(self.n_points.items()))
            other, n_other = next((k, v) for k, v in self.n_points.items() if v != n_first)
            raise EpisodeFormatError(
                f"{other}: {n_other} points per view, but {first} has {n_first}; "
                "convert all episodes with the same --n-points"
            )
        kinds = {json.dumps(v, sort_keys=True) for v in perception.values()}
        if len(kinds) > 1:
            first, v_first = next(iter(perception.items()))
            other = next(k for k, v in perception.items() if v != v_first)
            raise EpisodeFormatError(
                f"{other} was converted with other perception settings than {first} "
                f"({perception[other]} against {v_first}); convert all episodes with the same crop box and points"
            )
        #: the perception settings every file was converted with (``fp3.perception.PerceptionConfig`` fields),
        #: None for files that do not record them; a policy trained on them must see clouds made the same way
        self.perception: dict[str, Any] | None = next(iter(perception.values()), None)
        self.stats = stats if stats is not None else NormStats.from_data(self.actions)
        self._starts = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        self._handles: OrderedDict[int, ProcessedFile] = OrderedDict()
        self._pid = os.getpid()
        self._draws = 0

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(episode, step) of a flat sample index."""
        if not 0 <= index < len(self):
            raise IndexError(f"sample {index} out of range [0, {len(self)})")
        ep = int(np.searchsorted(self._starts, index, side="right") - 1)
        return ep, int(index - self._starts[ep])

    def _file(self, ep: int) -> ProcessedFile:
        if os.getpid() != self._pid:  # a forked worker: never reuse the parent's handles
            self._handles = OrderedDict()
            self._pid = os.getpid()
        f = self._handles.get(ep)
        if f is None:
            f = ProcessedFile(self.paths[ep])
            self._handles[ep] = f
            while len(self._handles) > self.config.max_open_files:
                _, old = self._handles.popitem(last=False)
                old.close()
        else:
            self._handles.move_to_end(ep)
        return f

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_handles"] = OrderedDict()
        return state

    def raw_item(self, index: int) -> dict[str, Any]:
        """The sample as numpy arrays with raw (unnormalised) actions under ``actions_raw``."""
        ep, t = self.locate(index)
        cfg = self.config
        T = self.lengths[ep]
        obs_idx, act_idx = window_indices(t, T, obs_horizon=cfg.obs_horizon, pred_horizon=cfg.pred_horizon)
        f = self._file(ep)
        lo, hi = int(obs_idx.min()), int(obs_idx.max()) + 1
        item: dict[str, Any] = {}
        rng = None
        if cfg.point_dropout:
            # torch seeds each worker (and each epoch) differently; the counter varies repeated draws
            self._draws += 1
            rng = np.random.default_rng([cfg.seed, index, torch.initial_seed() % 2**63, self._draws])
        for role in cfg.roles:
            block = f.clouds(role, lo, hi)
            clouds = block[obs_idx - lo]
            if rng is not None:
                from fp3.perception.cloud import PointDropout

                drop = PointDropout(cfg.dropout_max_ratio)
                clouds = np.stack([drop(c, rng) for c in clouds])
            item[f"pointcloud/{role}"] = clouds
        item["proprio"] = self.proprio[ep][obs_idx]
        item["actions_raw"] = self.actions[ep][act_idx]
        item["instruction"] = self.instructions[ep]
        if self.lang[ep] is not None:
            item["lang_emb"] = self.lang[ep]
        item["episode"] = ep
        item["step"] = t
        for key, value in item.items():
            if isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.isfinite(value).all():
                bad = np.argwhere(~np.isfinite(value))
                if bad.size:
                    step = (
                        int((obs_idx if key.startswith(("pointcloud", "proprio")) else act_idx)[bad[0, 0]])
                        if value.ndim > 1
                        else t
                    )
                    raise NonFiniteSampleError(
                        f"{self.paths[ep]}: non-finite {key} at step {step} (sample for t={t})"
                    )
        return item

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.raw_item(int(index))
        out: dict[str, Any] = {}
        for key, value in item.items():
            if key == "actions_raw":
                out["actions"] = torch.from_numpy(self.stats.normalize_action(value).astype(np.float32))
            elif isinstance(value, np.ndarray):
                out[key] = torch.from_numpy(np.ascontiguousarray(value, dtype=np.float32))
            else:
                out[key] = value
        return out

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles.clear()
