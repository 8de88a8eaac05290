"""A resumable distributed sampler whose global batches do not depend on the world size.

The run reads one endless stream of sample indices: epoch ``e`` is a permutation of the dataset seeded by
``(seed, e)``, and the epochs follow one another. Optimiser step ``s`` takes stream items
``[s * G, (s + 1) * G)`` (G = global batch); process ``r`` of ``W`` takes the ``r``-th contiguous ``G / W`` of
them, in micro-batches. So the same step sees the same G items on 1 or 8 processes, the sampler's position is
the step (nothing else to save), and each item has a unique stream position that seeds its diffusion noise.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch.utils.data


class GlobalBatchSampler(torch.utils.data.Sampler[int]):
    """Yields this rank's sample indices for steps ``start_step .. total_steps - 1`` in order."""

    def __init__(
        self,
        n_items: int,
        *,
        global_batch: int,
        rank: int = 0,
        world_size: int = 1,
        seed: int = 0,
        start_step: int = 0,
        total_steps: int,
        shuffle: bool = True,
    ) -> None:
        if n_items < 1:
            raise ValueError("the dataset is empty")
        if global_batch % world_size:
            raise ValueError(f"global batch {global_batch} is not divisible by world size {world_size}")
        self.n = n_items
        self.G = global_batch
        self.rank = rank
        self.W = world_size
        self.seed = seed
        self.start_step = start_step
        self.total_steps = total_steps
        self.shuffle = shuffle
        self._perm_epoch = -1
        self._perm: np.ndarray | None = None

    @property
    def per_rank(self) -> int:
        return self.G // self.W

    def _permutation(self, epoch: int) -> np.ndarray:
        if epoch != self._perm_epoch:
            if self.shuffle:
                self._perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
            else:
                self._perm = np.arange(self.n)
            self._perm_epoch = epoch
        assert self._perm is not None
        return self._perm

    def stream_positions(self, step: int) -> np.ndarray:
        """The stream positions of this rank's items at ``step`` (unique over the run; they seed the noise)."""
        first = step * self.G + self.rank * self.per_rank
        return np.arange(first, first + self.per_rank, dtype=np.int64)

    def indices_for_step(self, step: int) -> list[int]:
        out = []
        for j in self.stream_positions(step):
            out.append(int(self._permutation(int(j // self.n))[j % self.n]))
        return out

    def __iter__(self) -> Iterator[int]:
        for s in range(self.start_step, self.total_steps):
            yield from self.indices_for_step(s)

    def __len__(self) -> int:
        return max(0, self.total_steps - self.start_step) * self.per_rank
