"""LightningDataModule: mixed training sources, a fixed validation split, resumable batch sampling.

Config shape (``configs/data/*.yaml``)::

    train:                       # name -> entry; one batch comes from one entry
      hypersim: {source: <FrameSource>, probability: 0.65, resolution: [384, 512]}
      kenburns: {source: <FrameSource>, probability: 0.35}
    val:
      hypersim_val: {source: <FrameSource>, max_frames: 64, frame_stride: 10}
    resolution: [384, 512]       # default per-entry resolution (H, W)
    batch_size: 16               # per device
    conditioning: {knn_k: 3, use_distance: true, max_depth: null, keep_near_outliers: false}  # build_conditioning
    augmentation: {hflip: 0.5, point_dropout: 0.5, ...}          # murre.datasets.augmentation

``prepare_data()`` runs each source's ``prepare()`` (rendering/SfM; resumable) when ``prepare: true``.
Training uses :class:`murre.datasets.sampler.MixtureBatchSampler` (no Lightning distributed sampler:
set ``trainer.use_distributed_sampler=false``, the configs do).  A resumed run skips exactly the batches
already trained: the training module records ``batch["position"]`` and exposes
``resume_data_position`` (read here when the loader is built).
"""
from __future__ import annotations

import logging
from typing import Any

import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader, Sampler

from murre.datasets.base import DataError, FrameDataset, FrameSource
from murre.datasets.sampler import MixtureBatchSampler, MixtureDataset

__all__ = ["MurreDataModule", "ValBatchSampler", "worker_init"]

log = logging.getLogger(__name__)

ENTRY_KEYS = {"source", "probability", "resolution", "frame_stride", "max_frames", "min_points"}


def worker_init(_worker_id: int) -> None:
    """Data-loader workers: one thread each (the training process owns the cores)."""
    torch.set_num_threads(1)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass


class ValBatchSampler(Sampler):
    """Fixed validation batches: each dataset in order, ``batch_size`` frames per batch (one source per
    batch), item seeds fixed by the frame index; batches dealt round-robin to the ranks.  Every rank gets
    the same number of batches (Lightning requires at least one): the last ranks repeat early batches,
    flagged ``val_padding`` so they are not scored twice."""

    def __init__(self, sizes, batch_size: int, seed: int = 0, rank: int = 0, world_size: int = 1):
        self.batches = []
        for sid, n in enumerate(sizes):
            for s in range(0, int(n), batch_size):
                self.batches.append([(sid, i, seed + i) for i in range(s, min(int(n), s + batch_size))])
        per_rank = -(-len(self.batches) // world_size) if self.batches else 0
        self.mine = []
        for j in range(per_rank):
            k = j * world_size + rank
            pad = k >= len(self.batches)
            self.mine.append([(sid, i, sd, int(pad)) for sid, i, sd in self.batches[k % len(self.batches)]])

    def __len__(self) -> int:
        return len(self.mine)

    def __iter__(self):
        return iter(self.mine)


class MurreDataModule(pl.LightningDataModule):
    def __init__(self, train: dict[str, Any], val: dict[str, Any] | None = None, resolution=(384, 512),
                 batch_size: int = 16, val_batch_size: int = 4, num_workers: int = 0, batches_per_epoch: int | None = None,
                 augmentation: dict | None = None, conditioning: dict | None = None, seed: int = 0,
                 prepare: bool = True, min_points: int = 8, min_valid_fraction: float = 0.05,
                 pin_memory: bool = False, persistent_workers: bool = False, prefetch_factor: int | None = None):
        super().__init__()
        if not train:
            raise DataError("data.train needs at least one source")
        self.train_entries = {k: self._entry(k, v) for k, v in dict(train).items()}
        self.val_entries = {k: self._entry(k, v) for k, v in dict(val or {}).items()}
        self.resolution = tuple(int(x) for x in resolution)
        self.batch_size, self.val_batch_size = int(batch_size), int(val_batch_size)
        self.num_workers = int(num_workers)
        self.batches_per_epoch = batches_per_epoch
        self.augmentation = dict(augmentation) if augmentation else None
        self.conditioning = dict(conditioning or {})
        self.seed = int(seed)
        self.do_prepare = bool(prepare)
        self.min_points, self.min_valid_fraction = int(min_points), float(min_valid_fraction)
        self.pin_memory, self.persistent_workers = bool(pin_memory), bool(persistent_workers)
        self.prefetch_factor = prefetch_factor
        self.train_sets: list[FrameDataset] = []
        self.val_sets: list[FrameDataset] = []
        self.train_batch_sampler: MixtureBatchSampler | None = None

    @staticmethod
    def _entry(name: str, v) -> dict:
        v = dict(v)
        if "source" not in v:
            raise DataError(f"data entry {name!r} has no 'source'")
        unknown = set(v) - ENTRY_KEYS
        if unknown:
            raise DataError(f"data entry {name!r}: unknown keys {sorted(unknown)} (allowed: {sorted(ENTRY_KEYS)})")
        if not isinstance(v["source"], FrameSource):
            raise DataError(f"data entry {name!r}: its source is not a frame source (no _target_): an experiment's "
                            f"data overrides probably name an entry this data config does not have (experiment=debug "
                            f"and tiny_synthetic expect data=synthetic)")
        return v

    # -- preparation --------------------------------------------------------------------------
    def sources(self):
        seen = []
        for e in list(self.train_entries.values()) + list(self.val_entries.values()):
            if not any(e["source"] is s for s in seen):
                seen.append(e["source"])
        return seen

    def prepare_data(self) -> None:
        if not self.do_prepare:
            return
        for src in self.sources():
            stats = src.prepare(log=lambda s: log.info(s))
            if stats:
                log.info("prepared %s: %s", src.name, stats)

    def _dataset(self, e: dict, train: bool) -> FrameDataset:
        e["source"].refresh()
        return FrameDataset(
            source=e["source"], resolution=e.get("resolution") or self.resolution,
            augmentation=self.augmentation if train else None, conditioning=self.conditioning,
            min_points=int(e.get("min_points", self.min_points)), min_valid_fraction=self.min_valid_fraction,
            frame_stride=int(e.get("frame_stride", 1)), max_frames=e.get("max_frames"), seed=self.seed)

    def setup(self, stage: str | None = None) -> None:
        if not self.train_sets:
            self.train_sets = [self._dataset(e, True) for e in self.train_entries.values()]
            self.val_sets = [self._dataset(e, False) for e in self.val_entries.values()]
            for name, ds in zip(self.train_entries, self.train_sets):
                log.info("train source %s: %d frames at %s", name, len(ds), ds.resolution)
            if sum(len(d) for d in self.train_sets) == 0:
                def why(e) -> str:
                    root = getattr(e["source"], "root", None)
                    if root is not None and not root.exists():
                        return f"{root}: folder does not exist"
                    return f"{root}: no usable frames" if root is not None else f"{e['source'].name}: no usable frames"
                raise DataError("no training frames: " + "; ".join(
                    f"data.train.{n} ({type(e['source']).__name__}) {why(e)}" for n, e in self.train_entries.items())
                    + " (a folder of the data, or run scripts/prepare_training_data.py first)")

    def _rank_world(self) -> tuple[int, int]:
        t = getattr(self, "trainer", None)
        if t is not None:
            return int(t.global_rank), int(t.world_size)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def _loader(self, dataset, batch_sampler) -> DataLoader:
        kw: dict[str, Any] = {}
        if self.num_workers > 0:
            kw.update(persistent_workers=self.persistent_workers, worker_init_fn=worker_init)
            if self.prefetch_factor is not None:
                kw["prefetch_factor"] = int(self.prefetch_factor)
        return DataLoader(dataset, batch_sampler=batch_sampler, num_workers=self.num_workers,
                          pin_memory=self.pin_memory, **kw)

    def make_train_sampler(self, rank: int = 0, world_size: int = 1) -> MixtureBatchSampler:
        self.setup("fit")
        probs = [e.get("probability") for e in self.train_entries.values()]
        sizes = [len(d) for d in self.train_sets]
        if any(p is None for p in probs):
            if not all(p is None for p in probs):
                raise ValueError("give a probability for every training source or for none (= by size)")
            probs = None
        return MixtureBatchSampler(sizes, probs, self.batch_size, self.batches_per_epoch, self.seed, rank, world_size)

    def train_dataloader(self) -> DataLoader:
        rank, world = self._rank_world()
        sampler = self.make_train_sampler(rank, world)
        trainer = getattr(self, "trainer", None)
        module = getattr(trainer, "lightning_module", None) if trainer is not None else None
        pos = getattr(module, "resume_data_position", None)
        if pos is not None:
            sampler.set_resume(*pos)
            log.info("resuming the data stream at epoch %d, step %d", sampler.epoch, sampler._start)
        self.train_batch_sampler = sampler
        return self._loader(MixtureDataset(self.train_sets), sampler)

    def val_dataloader(self):
        self.setup("validate")
        if not self.val_sets or sum(len(d) for d in self.val_sets) == 0:
            return []
        rank, world = self._rank_world()
        return self._loader(MixtureDataset(self.val_sets),
                            ValBatchSampler([len(d) for d in self.val_sets], self.val_batch_size, self.seed, rank, world))

    def state_dict(self) -> dict:
        return {}

