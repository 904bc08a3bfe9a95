"""Training callbacks: throughput / memory monitor and a DDP replica-consistency check."""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import pytorch_lightning as pl
import torch

from murre.core.memory import peak_rss_bytes

__all__ = ["ThroughputMonitor", "ReplicaConsistencyCheck", "parameter_checksum", "peak_memory_bytes"]


def peak_memory_bytes(device: torch.device) -> int:
    """CUDA: peak allocated since the last reset; CPU: the process's peak RSS."""
    if device.type == "cuda":
        return int(torch.cuda.max_memory_allocated(device))
    return peak_rss_bytes()


class ThroughputMonitor(pl.Callback):
    """Logs ``perf/samples_per_sec`` (per device, over the last ``window`` optimizer steps) and
    ``perf/peak_mem_gb`` every ``log_every_n_steps`` steps."""

    def __init__(self, log_every_n_steps: int = 50, window: int = 20):
        self.log_every = max(1, int(log_every_n_steps))
        self.window = max(1, int(window))
        self._times: list[tuple[float, int]] = []
        self._samples = 0
        self._last_logged = -1

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.strategy.root_device.type == "cuda":
            torch.cuda.synchronize(trainer.strategy.root_device)
        self._samples += int(batch["image"].shape[0])
        self._times.append((time.perf_counter(), self._samples))
        self._times = self._times[-(self.window * max(1, trainer.accumulate_grad_batches) + 1):]
        step = trainer.global_step
        if len(self._times) >= 2 and step % self.log_every == 0 and step != self._last_logged:
            self._last_logged = step
            (t0, s0), (t1, s1) = self._times[0], self._times[-1]
            if t1 > t0:
                pl_module.log("perf/samples_per_sec", (s1 - s0) / (t1 - t0), on_step=True, batch_size=1)
            pl_module.log("perf/peak_mem_gb", peak_memory_bytes(trainer.strategy.root_device) / 2 ** 30,
                          on_step=True, batch_size=1)


def parameter_checksum(module: torch.nn.Module) -> str:
    """SHA-1 of every parameter's bytes (float32, CPU), in name order: equal iff the weights are equal."""
    h = hashlib.sha1()
    for name, p in sorted(module.named_parameters(), key=lambda kv: kv[0]):
        h.update(name.encode())
        h.update(p.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class ReplicaConsistencyCheck(pl.Callback):
    """Under DDP, checks that every rank holds the same UNet weights (every ``every_n_steps`` steps and
    at the end of training) while having trained on different data; writes ``output`` (JSON) on rank 0
    and raises if the replicas diverged (``fail=True``)."""

    def __init__(self, every_n_steps: int = 0, output: str | None = None, fail: bool = True):
        self.every = int(every_n_steps)
        self.output = output
        self.fail = fail
        self.records: list[dict] = []
        self._data_hash = hashlib.sha1()
        self._last_checked = -1

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self._data_hash.update(batch["image"].detach().float().cpu().numpy().tobytes()[:4096])

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        step = trainer.global_step
        if self.every > 0 and step % self.every == 0 and step != self._last_checked:
            self._last_checked = step
            self._check(trainer, pl_module, f"step {step}")

    def on_train_end(self, trainer, pl_module):
        self._check(trainer, pl_module, "end")

    def _gather(self, trainer, text: str) -> list[str]:
        if trainer.world_size <= 1 or not torch.distributed.is_initialized():
            return [text]
        out: list = [None] * trainer.world_size
        torch.distributed.all_gather_object(out, text)
        return out

    def _check(self, trainer, pl_module, when: str) -> None:
        weights = self._gather(trainer, parameter_checksum(pl_module.unet))
        data = self._gather(trainer, self._data_hash.hexdigest())
        rec = {"when": when, "global_step": int(trainer.global_step), "world_size": int(trainer.world_size),
               "weights": weights, "data": data, "replicas_equal": len(set(weights)) == 1,
               "data_distinct": len(set(data)) == len(data)}
        self.records.append(rec)
        if trainer.global_rank == 0 and self.output:
            path = Path(self.output)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.records, indent=2))
            os.replace(tmp, path)
        if self.fail and not rec["replicas_equal"]:
            raise RuntimeError(f"DDP replicas diverged at {when}: weight checksums {weights}")
