"""Mixed-dataset batch sampling: one source per batch (so one batch has one resolution), chosen by
probability; deterministic in (seed, epoch); resumable mid-epoch; rank-aware for DDP.

For epoch ``e`` the sampler draws a *global* plan from ``numpy.random.default_rng([seed, e])``: for each
of ``num_batches`` steps a source (probabilities ``p``) and ``batch_size x world_size`` frames of it.
Frames of a source are visited without replacement in a fresh permutation per pass.  Rank ``r`` takes
slot ``r`` of each step, so all ranks use the same source (and resolution) at the same step and see
disjoint frames.  Each item is ``(source, index, seed, epoch, step)``: the per-item seed drives the
augmentation (see :class:`murre.datasets.base.FrameDataset`), and ``(epoch, step)`` travels with the
batch (``batch["position"]``) so the training module knows exactly which step it trained last --
prefetching cannot blur it -- and a resumed run continues with the next one
(:meth:`MixtureBatchSampler.set_resume`).
"""
from __future__ import annotations

import math
from typing import Iterator, Sequence

import numpy as np
from torch.utils.data import Sampler

__all__ = ["MixtureBatchSampler", "MixtureDataset", "normalize_probabilities"]


def normalize_probabilities(probabilities: Sequence[float] | None, sizes: Sequence[int]) -> np.ndarray:
    """``None`` = proportional to the source sizes; sources with no frames get probability 0."""
    sizes = np.asarray(sizes, np.float64)
    p = sizes.copy() if probabilities is None else np.asarray(probabilities, np.float64)
    if p.shape != sizes.shape:
        raise ValueError(f"{len(p)} probabilities for {len(sizes)} sources")
    if (p < 0).any() or not np.isfinite(p).all():
        raise ValueError(f"probabilities must be finite and >= 0, got {p.tolist()}")
    p = np.where(sizes > 0, p, 0.0)
    if p.sum() <= 0:
        raise ValueError("no source with frames and a positive probability")
    return p / p.sum()


class _EpochHook:
    """Lightning calls ``set_epoch`` on ``dataloader.batch_sampler.sampler``; forward it to the batch sampler."""

    def __init__(self, owner: "MixtureBatchSampler"):
        self._owner = owner

    def set_epoch(self, epoch: int) -> None:
        self._owner.set_epoch(epoch)


class MixtureBatchSampler(Sampler):
    def __init__(self, sizes: Sequence[int], probabilities: Sequence[float] | None = None, batch_size: int = 1,
                 num_batches: int | None = None, seed: int = 0, rank: int = 0, world_size: int = 1,
                 shuffle: bool = True):
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} not in [0, {world_size})")
        self.sizes = [int(s) for s in sizes]
        self.p = normalize_probabilities(probabilities, self.sizes)
        self.batch_size = int(batch_size)
        self.rank, self.world_size = int(rank), int(world_size)
        total = sum(self.sizes)
        self.num_batches = int(num_batches) if num_batches else max(1, math.ceil(total / (self.batch_size * self.world_size)))
        self.seed = int(seed)
        self.shuffle = shuffle
        self.epoch = 0
        self._start = 0
        self.sampler = _EpochHook(self)

    def __len__(self) -> int:
        return self.num_batches

    def set_epoch(self, epoch: int) -> None:
        if self._start and int(epoch) != self.epoch:
            self._start = 0  # a pending resume was for another epoch
        self.epoch = int(epoch)

    def set_resume(self, epoch: int, next_step: int) -> None:
        """Start the next iteration at ``next_step`` of ``epoch`` (what a resumed run has not trained yet)."""
        epoch, next_step = int(epoch), int(next_step)
        if next_step >= self.num_batches:
            epoch, next_step = epoch + 1, 0
        self.epoch, self._start = epoch, next_step

    def plan(self, epoch: int) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Global plan of one epoch: per step (source, frame indices (B*world,), item seeds (B*world,))."""
        rng = np.random.default_rng([self.seed, int(epoch)])
        n_items = self.batch_size * self.world_size
        sources = rng.choice(len(self.sizes), size=self.num_batches, p=self.p)
        streams = [(np.zeros(0, np.int64), 0) for _ in self.sizes]  # (current permutation, position)
        passes = [0] * len(self.sizes)
        out = []
        for sid in sources:
            sid = int(sid)
            perm, pos = streams[sid]
            idx = np.empty(n_items, np.int64)
            k = 0
            while k < n_items:
                if pos >= len(perm):
                    prng = np.random.default_rng([self.seed, int(epoch), sid, passes[sid]])
                    perm = prng.permutation(self.sizes[sid]) if self.shuffle else np.arange(self.sizes[sid])
                    passes[sid] += 1
                    pos = 0
                take = min(n_items - k, len(perm) - pos)
                idx[k:k + take] = perm[pos:pos + take]
                k += take
                pos += take
            streams[sid] = (perm, pos)
            out.append((sid, idx, rng.integers(0, 2 ** 31 - 1, size=n_items)))
        return out

    def __iter__(self) -> Iterator[list[tuple[int, int, int, int, int]]]:
        epoch, start = self.epoch, self._start
        self._start = 0
        plan = self.plan(epoch)
        B, r = self.batch_size, self.rank
        for step in range(start, self.num_batches):
            sid, idx, seeds = plan[step]
            sl = slice(r * B, (r + 1) * B)
            yield [(sid, int(i), int(s), epoch, step) for i, s in zip(idx[sl], seeds[sl])]


class MixtureDataset:
    """Items ``(source, index, seed, epoch, step)`` (training) or ``(source, index, seed, padding)``
    (validation) -> the sample of ``datasets[source][(index, seed)]``."""

    def __init__(self, datasets: Sequence):
        self.datasets = list(datasets)

    def __len__(self) -> int:
        return sum(len(d) for d in self.datasets)

    def __getitem__(self, key):
        sid, index, seed = int(key[0]), int(key[1]), int(key[2])
        out = self.datasets[sid][(index, seed)]
        if len(key) >= 5:
            out["position"] = np.array([int(key[3]), int(key[4])], np.int64)
        elif len(key) == 4:  # validation item: (source, index, seed, padding flag)
            out["val_padding"] = np.bool_(key[3])
        out["source_id"] = np.int64(sid)
        return out
