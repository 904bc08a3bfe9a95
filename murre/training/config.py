"""Hydra/OmegaConf helpers for the training configs: resolvers and a DDP strategy factory.

Resolvers (registered by :func:`register_resolvers`, which ``scripts/train.py`` and the tests call):

* ``${murre_root:}`` -- the repository root (``$MURRE_ROOT`` if set);
* ``${murre_accum:EFFECTIVE,PER_DEVICE,DEVICES,NODES}`` -- gradient-accumulation steps so that
  ``PER_DEVICE x accumulation x DEVICES x NODES == EFFECTIVE`` (``EFFECTIVE`` null: 1); a non-integer
  ratio is an error, so the paper's 128 is reproduced exactly or not at all.
"""
from __future__ import annotations

import datetime
import os
from dataclasses import asdict
from pathlib import Path

from murre.depth.conditioning import ConditioningConfig

__all__ = ["register_resolvers", "accumulation_steps", "ddp_strategy", "repo_root", "CONFIG_DIR"]

REPO_ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = REPO_ROOT / "configs"


def repo_root() -> str:
    return os.environ.get("MURRE_ROOT", str(REPO_ROOT))


def _devices(devices) -> int:
    if devices in (None, "auto", -1, "-1"):
        try:
            import torch

            return max(1, torch.cuda.device_count())
        except Exception:  # pragma: no cover
            return 1
    if isinstance(devices, (list, tuple)):
        return len(devices)
    if isinstance(devices, str):
        return len([d for d in devices.split(",") if d.strip()]) if "," in devices else int(devices)
    return int(devices)


def accumulation_steps(effective, per_device, devices=1, nodes=1) -> int:
    if effective in (None, "null", "None"):
        return 1
    world = _devices(devices) * int(nodes or 1)
    per_step = int(per_device) * world
    effective = int(effective)
    if effective % per_step:
        raise ValueError(f"effective batch {effective} is not a multiple of batch_size {per_device} x {world} "
                         f"device(s); change data.batch_size, trainer.devices or effective_batch_size")
    return effective // per_step


def register_resolvers() -> None:
    """The resolvers configs/train.yaml uses, and its schema nodes in Hydra's ConfigStore: ``conditioning/default``
    (:class:`murre.depth.conditioning.ConditioningConfig`, the keys and defaults of train.yaml's ``conditioning``).
    Idempotent; call it before Hydra composes train.yaml."""

    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    ConfigStore.instance().store(group="conditioning", name="default", node=asdict(ConditioningConfig()))

    if not OmegaConf.has_resolver("murre_root"):
        OmegaConf.register_new_resolver("murre_root", repo_root)
    if not OmegaConf.has_resolver("murre_accum"):
        OmegaConf.register_new_resolver("murre_accum", accumulation_steps)


def ddp_strategy(timeout_s: float = 1800, backend: str | None = None, find_unused_parameters: bool = False,
                 static_graph: bool = False, gradient_as_bucket_view: bool = True):
    """``DDPStrategy`` with a collective timeout (gloo on CPU, NCCL on GPU unless ``backend`` says)."""
    from pytorch_lightning.strategies import DDPStrategy

    return DDPStrategy(process_group_backend=backend, timeout=datetime.timedelta(seconds=float(timeout_s)),
                       find_unused_parameters=find_unused_parameters, static_graph=static_graph,
                       gradient_as_bucket_view=gradient_as_bucket_view)
