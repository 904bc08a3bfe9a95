"""Training data: dataset readers in their published formats, the shared sample transform, mixed
batch sampling and the LightningDataModule (see ``docs/training.md``).

Import-light: the readers are imported from their submodules (``murre.datasets.hypersim`` ...)."""
from __future__ import annotations

import importlib

_EXPORTS = {
    "FrameRef": "base", "FrameSource": "base", "FrameDataset": "base", "make_sample": "base",
    "SampleError": "base", "read_split_file": "base",
    "AugmentationConfig": "augmentation",
    "SceneFolderSource": "scene_folder", "SyntheticSource": "synthetic", "HypersimSource": "hypersim",
    "KenBurnsSource": "kenburns", "MixtureBatchSampler": "sampler", "MixtureDataset": "sampler",
    "MurreDataModule": "datamodule", "read_exr": "exr",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"murre.datasets.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'murre.datasets' has no attribute {name!r}")
