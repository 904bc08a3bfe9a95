"""Exponential moving average of the UNet weights.

``shadow <- shadow + (1 - d) (param - shadow)`` after every optimizer step (``update_every`` > 1 skips
steps), with ``d = min(decay, (1 + n) / (10 + n))`` (``n`` = updates so far; warm-up so early averages are
not dominated by the initial weights) and no averaging before ``start_step``.  Shadows are float32 on
the parameters' device.  Not an ``nn.Module`` on purpose: the shadows must not be broadcast by DDP as
buffers nor be part of the module's ``state_dict``; the training module saves :meth:`state_dict` in the
Lightning checkpoint itself.  :meth:`swapped` temporarily puts the average into the model (validation,
export).

Why not ``diffusers.training_utils.EMAModel``: its warm-up starts one update later (decays 0, 2/11, 3/12, ...
against 1/10, 2/11, ... here, so the averages differ), it has no constant-decay mode (``warmup: false``) and
no ``update_every``, keeps its shadows in the parameters' dtype (bf16 weights would be averaged in bf16), and
its state names no parameters (a resumed EMA could not be checked against the model); matching this class
would mean overriding most of it, and existing checkpoints' ``murre_ema`` states would no longer load.
"""
from __future__ import annotations

from contextlib import contextmanager

import torch

from murre.training.config import EmaOptions

__all__ = ["EMA"]


class EMA:
    def __init__(self, model: torch.nn.Module, decay: float = EmaOptions.decay, start_step: int = EmaOptions.start_step,
                 update_every: int = EmaOptions.update_every, warmup: bool = EmaOptions.warmup):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"ema decay must be in [0, 1), got {decay}")
        self.decay, self.start_step, self.update_every, self.warmup = float(decay), int(start_step), int(update_every), bool(warmup)
        self.names = [n for n, p in model.named_parameters() if p.requires_grad]
        params = dict(model.named_parameters())
        with torch.inference_mode(False), torch.no_grad():  # may be built during validation (inference mode)
            self.shadow = [params[n].detach().float().clone() for n in self.names]
        self.num_updates = 0
        self.last_step = -1
        self._backup: list[torch.Tensor] | None = None

    def _params(self, model):
        params = dict(model.named_parameters())
        missing = [n for n in self.names if n not in params]
        if missing:
            raise KeyError(f"EMA: model has no parameter {missing[0]!r}")
        return [params[n] for n in self.names]

    def current_decay(self) -> float:
        if not self.warmup:
            return self.decay
        return min(self.decay, (1.0 + self.num_updates) / (10.0 + self.num_updates))

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> bool:
        """Average after optimizer step ``step`` (called once per step); returns whether it updated."""
        if step <= self.last_step:
            return False
        self.last_step = int(step)
        if step < self.start_step:
            for s, p in zip(self.shadow, self._params(model)):
                s.copy_(p.detach().float())
            return True
        if self.update_every > 1 and step % self.update_every:
            return False
        d = self.current_decay()
        params = [p.detach().float() for p in self._params(model)]
        torch._foreach_lerp_(self.shadow, params, 1.0 - d)
        self.num_updates += 1
        return True

    def to(self, device) -> "EMA":
        with torch.inference_mode(False), torch.no_grad():
            self.shadow = [s.to(device) if s.device != torch.device(device) else s for s in self.shadow]
        return self

    @torch.no_grad()
    def copy_to(self, model: torch.nn.Module) -> None:
        for s, p in zip(self.shadow, self._params(model)):
            p.copy_(s.to(device=p.device, dtype=p.dtype))

    @torch.no_grad()
    def store(self, model: torch.nn.Module) -> None:
        self._backup = [p.detach().clone() for p in self._params(model)]

    @torch.no_grad()
    def restore(self, model: torch.nn.Module) -> None:
        if self._backup is None:
            raise RuntimeError("EMA.restore without EMA.store")
        for b, p in zip(self._backup, self._params(model)):
            p.copy_(b)
        self._backup = None

    @contextmanager
    def swapped(self, model: torch.nn.Module):
        """Run a block with the averaged weights in ``model``; the training weights come back after."""
        self.store(model)
        self.copy_to(model)
        try:
            yield model
        finally:
            self.restore(model)

    def shadow_state(self, prefix: str = "") -> dict[str, torch.Tensor]:
        """``{prefix + name: averaged weight}`` (CPU), e.g. to load into a fresh UNet."""
        return {prefix + n: s.detach().cpu() for n, s in zip(self.names, self.shadow)}

    def state_dict(self) -> dict:
        return {"decay": self.decay, "start_step": self.start_step, "update_every": self.update_every,
                "warmup": self.warmup, "num_updates": self.num_updates, "last_step": self.last_step,
                "names": list(self.names), "shadow": [s.detach().cpu() for s in self.shadow]}

    def load_state_dict(self, state: dict) -> None:
        if list(state["names"]) != self.names:
            raise ValueError("EMA state does not match the model's trainable parameters")
        dev = self.shadow[0].device if self.shadow else "cpu"
        with torch.inference_mode(False), torch.no_grad():
            self.shadow = [s.to(dev).float().clone() for s in state["shadow"]]
        self.num_updates, self.last_step = int(state["num_updates"]), int(state["last_step"])
