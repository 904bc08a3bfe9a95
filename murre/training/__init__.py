"""Training Murre: the Lightning module, EMA, callbacks, evaluation through the inference pipeline,
checkpoint export and the Hydra run driver (see ``docs/training.md``).

Import-light: names are re-exported lazily from their submodules."""
from __future__ import annotations

import importlib

_EXPORTS = {
    "MurreTrainingModule": "module", "NonFiniteLossError": "module", "latent_mask": "module",
    "training_target": "module", "EMA": "ema", "Components": "components",
    "ThroughputMonitor": "callbacks", "ReplicaConsistencyCheck": "callbacks",
    "evaluate_batch": "evaluate", "evaluate_dataset": "evaluate",
    "export_pipeline": "export", "pipeline_from_checkpoint": "export", "load_training_checkpoint": "export",
    "fit_vae": "vae_fit", "run": "run", "build": "run", "register_resolvers": "config",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"murre.training.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'murre.training' has no attribute {name!r}")
