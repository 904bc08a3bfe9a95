"""The Murre LightningModule: fine-tune the UNet on (image, SfM conditioning) -> GT depth latents.

One training step (paper section 3.4; ``../shared/docs/method.md`` section 6):

1. the batch holds, per view, the image in [-1, 1], the KNN-densified sparse depth and distance map from
   :func:`murre.depth.conditioning.build_conditioning` (the inference code path) and the GT depth normalised
   with *that view's SfM range* (:mod:`murre.datasets.base`);
2. the condition latents come from :meth:`MurrePipeline.encode_conditions` -- the very function inference
   uses: image latent | densified-depth latent | distance map resized (nearest) to latent size -- and the
   GT latent from :func:`murre.depth.model.codec.encode_depth` (2n - 1, 3 channels, VAE mean x scaling);
3. DDPM forward process: ``t ~ U{0..T-1}``, ``x_t = sqrt(a_t) x_0 + sqrt(1 - a_t) eps``;
4. the UNet sees ``[condition | x_t]`` (13 channels for SD) and the empty-text embedding; the target is
   the scheduler's prediction type (``epsilon`` as in the paper, ``v_prediction`` or ``sample``);
5. MSE on latents, masked where the GT is invalid (the pixel mask average-pooled to latent resolution,
   a latent cell counts when at least ``loss_mask_threshold`` of its pixels are valid).

The VAE is frozen (eval mode, no gradients, optionally cast to bf16); only the UNet trains.  Noise and
timesteps are drawn from a generator seeded by (seed, epoch, step, rank), so a resumed run reproduces the
uninterrupted one exactly; the data position, EMA and RNG states travel in the checkpoint.
"""
from __future__ import annotations

import logging
import math
import random
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from murre.core.errors import ConfigError
from murre.core.schema import build_options
from murre.depth.model.codec import encode_depth, vae_scale_factor
from murre.depth.model.runtime import DTYPE_NAMES
from murre.training.components import Components
from murre.training.config import PREDICTION_TYPES, LrSchedulerOptions, ModuleOptions
from murre.training.ema import EMA
from murre.training.evaluate import evaluate_batch, visual_row

__all__ = ["MurreTrainingModule", "NonFiniteLossError", "CHECKPOINT_FORMAT", "latent_mask", "masked_mse",
           "training_target", "lr_schedule", "PREDICTION_TYPES"]

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1


class NonFiniteLossError(RuntimeError):
    """The training loss became NaN or infinite; a checkpoint of the last good weights was saved."""


def latent_mask(valid: torch.Tensor, factor: int, threshold: float = 0.5) -> torch.Tensor:
    """(B, 1, H, W) bool pixel mask -> (B, 1, H/f, W/f) float {0, 1} latent mask."""
    frac = F.avg_pool2d(valid.float(), kernel_size=factor, stride=factor)
    return (frac >= threshold - 1e-6).float()


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the latent cells where ``mask`` (B, 1, h, w) is 1 (all channels); 0 if none."""
    err = (pred.float() - target.float()) ** 2
    denom = (mask.sum() * err.shape[1]).clamp_min(1.0)
    return (err * mask).sum() / denom


def training_target(scheduler, latents: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
    """What the UNet must predict under the scheduler's ``prediction_type``."""
    pt = scheduler.config.prediction_type
    if pt == "epsilon":
        return noise
    if pt == "v_prediction":
        return scheduler.get_velocity(latents, noise, timesteps)
    if pt == "sample":
        return latents
    raise ValueError(f"unsupported prediction_type {pt!r} (use one of {PREDICTION_TYPES})")


def _seed_of(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1, np.uint64)[0] >> 1)


class MurreTrainingModule(pl.LightningModule):
    """``components``: see :mod:`murre.training.components`.  ``options``: the ``module`` section of
    ``configs/train.yaml`` (:class:`murre.training.config.ModuleOptions`: every key with its one default
    there; unknown keys and bad values are a :class:`~murre.core.errors.ConfigError` naming the key)."""

    options_class = ModuleOptions

    def __init__(self, components: Components, **options):
        super().__init__()
        from diffusers import DDIMScheduler, DDPMScheduler

        from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, tqdm

        options.setdefault("_target_", self.options_class._target_)
        opts = build_options(self.options_class, options, "module")
        opts.validate()
        self.options = opts
        self.save_hyperparameters(asdict(opts))
        self.unet = components.unet
        self.vae = components.vae
        self.vae.requires_grad_(False)
        self.vae.eval()
        self.unet.requires_grad_(True)
        self.register_buffer("empty_text_embedding", components.empty_text_embedding.detach().float().clone(),
                             persistent=True)
        self.source = components.source
        self.components_info = dict(components.info)
        sched_cfg = {k: v for k, v in dict(components.scheduler_config).items() if not k.startswith("_")}
        sched_cfg["prediction_type"] = opts.prediction_type
        self.scheduler_config = sched_cfg
        self.noise_scheduler = DDPMScheduler.from_config(sched_cfg)
        self.loss_mask_threshold = float(opts.loss_mask_threshold)
        # every knob with a value: the configured ones, the release's for the rest
        self.conditioning = opts.conditioning.resolved()
        self.seed = int(opts.seed)
        self.check_finite = bool(opts.check_finite)
        self.nonfinite_checkpoint_dir = opts.nonfinite_checkpoint_dir
        self.latent_factor = vae_scale_factor(self.vae)

        if opts.gradient_checkpointing:
            self.unet.enable_gradient_checkpointing()
        if opts.channels_last:
            torch.nn.Module.to(self.unet, memory_format=torch.channels_last)
            torch.nn.Module.to(self.vae, memory_format=torch.channels_last)
        if opts.frozen_dtype:
            torch.nn.Module.to(self.vae, dtype=DTYPE_NAMES[opts.frozen_dtype])
        self.pipeline = MurrePipeline(
            unet=self.unet, vae=self.vae, scheduler=DDIMScheduler.from_config(sched_cfg),
            empty_text_embedding=self.empty_text_embedding.detach().cpu(),
            knn_k=int(self.conditioning["knn_k"]), use_distance=bool(self.conditioning["use_distance"]),
            keep_near_outliers=bool(self.conditioning["keep_near_outliers"]),
            **opts.inference.checkpoint_config())
        self.ema: EMA | None = None
        self._ema_state_to_load: dict | None = None
        self.resume_data_position: tuple[int, int] | None = None
        self._last_position: tuple[int, int] | None = None
        self._val_results: list[dict] = []
        self._val_images: list[np.ndarray] = []

    # ------------------------------------------------------------------ modes / setup
    def train(self, mode: bool = True):
        super().train(mode)
        self.vae.eval()  # frozen: always in eval mode
        return self

    def _ensure_ema(self) -> None:
        e = self.options.ema
        if self.ema is None and e.enabled:
            self.ema = EMA(self.unet, decay=e.decay, start_step=e.start_step, update_every=e.update_every,
                           warmup=e.warmup)
            if self._ema_state_to_load is not None:
                self.ema.load_state_dict(self._ema_state_to_load)
                self._ema_state_to_load = None
        if self.ema is not None:
            self.ema.to(self.unet.conv_in.weight.device)

    def on_fit_start(self) -> None:
        self._ensure_ema()

    def on_validation_start(self) -> None:
        self._ensure_ema()

    # ------------------------------------------------------------------ the objective
    def _generator(self, position: tuple[int, int]) -> torch.Generator:
        g = torch.Generator(device=self.device)
        g.manual_seed(_seed_of(self.seed, position[0], position[1], self.global_rank, 0x6E6F6973))
        return g

    def encode_batch(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(condition latents (B, 2L+1, h, w), GT depth latents (B, L, h, w)), both float32, no grad."""
        H, W = batch["image"].shape[-2:]
        m = self.pipeline.pad_multiple
        if H % m or W % m:
            raise ValueError(f"training resolution {H}x{W} must be a multiple of {m} (VAE x UNet down-sampling); "
                             f"change data.resolution")
        with torch.no_grad():
            cond = self.pipeline.encode_conditions(batch["image"], batch["dense"], batch["distance"],
                                                   batch_size=batch["image"].shape[0])
            gt = encode_depth(self.vae, batch["depth"])
        return cond.float(), gt.float()

    def compute_loss(self, batch: dict, position: tuple[int, int] = (0, 0)) -> tuple[torch.Tensor, dict]:
        cond, gt_lat = self.encode_batch(batch)
        B = gt_lat.shape[0]
        g = self._generator(position)
        noise = torch.randn(gt_lat.shape, generator=g, device=self.device, dtype=torch.float32)
        t = torch.randint(0, int(self.noise_scheduler.config.num_train_timesteps), (B,), generator=g,
                          device=self.device, dtype=torch.long)
        noisy = self.noise_scheduler.add_noise(gt_lat, noise, t)
        x = torch.cat([cond, noisy], dim=1)
        if self.options.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        emb = self.empty_text_embedding.expand(B, -1, -1)
        pred = self.unet(x, t, encoder_hidden_states=emb).sample
        target = training_target(self.noise_scheduler, gt_lat, noise, t)
        mask = latent_mask(batch["depth_valid"], self.latent_factor, self.loss_mask_threshold).to(pred.device)
        loss = masked_mse(pred, target, mask)
        return loss, {"mask_fraction": mask.mean().detach()}

    def training_step(self, batch: dict, batch_idx: int):
        pos = batch.get("position")
        position = (int(pos[0, 0]), int(pos[0, 1])) if pos is not None else (int(self.current_epoch), int(batch_idx))
        loss, extra = self.compute_loss(batch, position)
        if self.check_finite:
            self._check_finite(loss)
        self._last_position = position
        B = batch["image"].shape[0]
        self.log("train/loss", loss.detach(), on_step=True, on_epoch=False, prog_bar=True, batch_size=B)
        self.log("train/mask_fraction", extra["mask_fraction"], on_step=True, on_epoch=False, batch_size=B)
        return loss

    def _check_finite(self, loss: torch.Tensor) -> None:
        bad = (~torch.isfinite(loss.detach())).float().reshape(1)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(bad, op=torch.distributed.ReduceOp.MAX)
        if bad.item() == 0:
            return
        step = int(self.global_step)
        path = None
        if self._trainer is not None:
            folder = Path(self.nonfinite_checkpoint_dir or Path(self.trainer.default_root_dir) / "checkpoints")
            path = folder / f"nonfinite-step{step:08d}.ckpt"
            self.trainer.save_checkpoint(str(path))
        raise NonFiniteLossError(
            f"training loss is {float(loss.detach().cpu())} at global step {step} (epoch {self.current_epoch}); "
            f"stopped before updating the weights"
            + (f"; checkpoint of the last good state: {path}" if path else "")
            + ". Try a lower learning rate, fp32/bf16 instead of fp16, or gradient clipping.")

    def optimizer_step(self, *args, **kwargs) -> None:
        super().optimizer_step(*args, **kwargs)
        # right after the weights change, before any callback (checkpoints!) sees this step
        if self.ema is not None:
            self.ema.update(self.unet, int(self.global_step))

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self):
        from hydra.utils import instantiate

        cfg = asdict(self.options.optimizer)
        params = [p for p in self.unet.parameters() if p.requires_grad]
        cfg["betas"] = tuple(float(b) for b in cfg["betas"])
        fused = cfg.pop("fused", None)
        if fused is None:
            fused = self.device.type == "cuda"
        if fused:
            cfg["fused"] = True
        try:
            factory = instantiate(cfg, _partial_=True, _convert_="all")
        except Exception as e:  # an unknown class: one line naming the key
            msg = str(e).splitlines()[0].split(", set env var HYDRA_FULL_ERROR")[0] if str(e) else type(e).__name__
            raise ConfigError(f"module.optimizer._target_: {msg}") from None
        try:
            opt = factory(params)
        except TypeError as e:  # an argument this optimizer does not take (betas for SGD, ...)
            raise ConfigError(f"module.optimizer ({cfg['_target_']}): {e}") from None
        total = self.options.lr_scheduler.total_steps
        if total is None and self.options.lr_scheduler.name != "constant":
            total = _trainer_steps(self)
        sched = lr_schedule(opt, self.options.lr_scheduler, total)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    # ------------------------------------------------------------------ validation
    def on_validation_epoch_start(self) -> None:
        self._val_results, self._val_images = [], []
        self._ensure_ema()
        self._ema_swapped = bool(self.ema is not None and self.options.validation.use_ema)
        if self._ema_swapped:
            self.ema.store(self.unet)
            self.ema.copy_to(self.unet)

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        v = self.options.validation
        pad = batch.get("val_padding")
        if pad is not None and bool(pad.all()):
            return  # a repeated batch that only keeps the ranks' batch counts equal
        if pad is not None and bool(pad.any()):
            keep = ~pad
            batch = {k: (val[keep] if isinstance(val, torch.Tensor) else [x for x, f in zip(val, keep.tolist()) if f])
                     for k, val in batch.items()}
        want_images = self.global_rank == 0 and len(self._val_images) < v.num_images
        res = evaluate_batch(self.pipeline, batch, v.num_inference_steps, v.ensemble_size, v.alignment,
                             v.seed + 1000 * batch_idx, keep_arrays=want_images,
                             max_depth=self.conditioning["max_depth"])
        for r in res:
            if want_images and len(self._val_images) < v.num_images:
                self._val_images.append(visual_row(r))
            self._val_results.append({"model": {k: r["model"][k] for k in ("abs_rel", "delta1", "rmse")},
                                      "knn": {k: r["knn"][k] for k in ("abs_rel", "delta1", "rmse")}})

    def on_validation_epoch_end(self) -> None:
        if getattr(self, "_ema_swapped", False):
            self.ema.restore(self.unet)
            self._ema_swapped = False
        keys = ("abs_rel", "delta1", "rmse")
        vec = []
        for who in ("model", "knn"):
            for k in keys:
                vals = [r[who][k] for r in self._val_results if np.isfinite(r[who][k])]
                vec += [float(np.sum(vals)), float(len(vals))]
        t = torch.tensor(vec, dtype=torch.float64, device=self.device)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.all_reduce(t)
        t = t.cpu().numpy()
        metrics, i = {}, 0
        for who, prefix in (("model", ""), ("knn", "knn_")):
            for k in keys:
                s, n = t[i], t[i + 1]
                metrics[f"val/{prefix}{k}"] = float(s / n) if n > 0 else float("nan")
                i += 2
        if np.isfinite(metrics["val/abs_rel"]) and np.isfinite(metrics["val/knn_abs_rel"]):
            metrics["val/abs_rel_gain_over_knn"] = metrics["val/knn_abs_rel"] - metrics["val/abs_rel"]
        for k, val in metrics.items():
            self.log(k, val, sync_dist=False, rank_zero_only=False)
        self.last_validation = dict(metrics)
        self._log_images()

    def _log_images(self) -> None:
        if not self._val_images or self.global_rank != 0 or self.logger is None:
            return
        exp = getattr(self.logger, "experiment", None)
        if exp is None or not hasattr(exp, "add_image"):
            return
        w = max(im.shape[1] for im in self._val_images)
        rows = [np.pad(im, ((0, 0), (0, w - im.shape[1]), (0, 0))) for im in self._val_images]
        grid = np.concatenate(rows, axis=0)
        exp.add_image("val/image|points|condition|prediction|gt|error", grid, int(self.global_step), dataformats="HWC")

    # ------------------------------------------------------------------ checkpoints
    def murre_metadata(self) -> dict:
        """What :mod:`murre.training.export` needs to write a pipeline folder without this code's config."""
        return {
            "format": CHECKPOINT_FORMAT,
            "unet_config": dict(self.unet.config),
            "vae_config": dict(self.vae.config),
            "scheduler_config": dict(self.scheduler_config),
            "prediction_type": self.options.prediction_type,
            "pipeline_config": {k: v for k, v in dict(self.pipeline.config).items() if not k.startswith("_")
                                and k not in ("unet", "vae", "scheduler", "text_encoder", "tokenizer")},
            "empty_text_embedding": self.empty_text_embedding.detach().cpu().clone(),
            "source": self.source,
        }

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["murre"] = self.murre_metadata()
        if self.ema is not None:
            checkpoint["murre_ema"] = self.ema.state_dict()
        checkpoint["murre_position"] = list(self._last_position) if self._last_position is not None else None
        kind, keys, pos, has_gauss, cached = np.random.get_state()
        checkpoint["murre_rng"] = {  # plain types and tensors only, so torch.load(weights_only=True) reads it
            "torch": torch.get_rng_state(), "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), int(pos),
                                                      int(has_gauss), float(cached)],
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        stored = checkpoint.get("state_dict", {}).get("empty_text_embedding")
        if stored is not None and tuple(stored.shape) != tuple(self.empty_text_embedding.shape):
            raise ValueError(f"the checkpoint's empty-prompt embedding is {tuple(stored.shape)}, this run's is "
                             f"{tuple(self.empty_text_embedding.shape)}: a run started before the unpadded 2-token "
                             f"embedding (method.md section 5) cannot be resumed; start it again")
        if checkpoint.get("murre_ema") is not None:
            self._ema_state_to_load = checkpoint["murre_ema"]
            if self.ema is not None:
                self.ema.load_state_dict(self._ema_state_to_load)
                self._ema_state_to_load = None
        pos = checkpoint.get("murre_position")
        if pos is not None:
            self._last_position = (int(pos[0]), int(pos[1]))
            self.resume_data_position = (int(pos[0]), int(pos[1]) + 1)
        rng = checkpoint.get("murre_rng")
        if rng:
            torch.set_rng_state(rng["torch"])
            kind, keys, pos, has_gauss, cached = rng["numpy"]
            np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
            random.setstate(rng["python"])
            if rng.get("cuda") is not None and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(rng["cuda"])

    def exported_unet_state(self, weights: str = "auto") -> dict[str, torch.Tensor]:
        """UNet weights to export: ``ema`` (the average), ``raw`` (training weights), ``auto`` (EMA if any)."""
        if weights not in ("auto", "ema", "raw"):
            raise ValueError("weights must be auto, ema or raw")
        if weights != "raw" and self.ema is not None:
            state = {k: v.detach().cpu() for k, v in self.unet.state_dict().items()}
            state.update(self.ema.shadow_state())
            return state
        if weights == "ema":
            raise ValueError("no EMA weights in this module (module.ema.enabled was false)")
        return {k: v.detach().cpu() for k, v in self.unet.state_dict().items()}


def describe(module: MurreTrainingModule) -> dict[str, Any]:
    n_train = sum(p.numel() for p in module.unet.parameters() if p.requires_grad)
    n_vae = sum(p.numel() for p in module.vae.parameters())
    return {"unet_trainable_params": n_train, "vae_frozen_params": n_vae, "source": module.source,
            "prediction_type": module.options.prediction_type}


def lr_schedule(optimizer, options: LrSchedulerOptions, total_steps: int | None = None):
    """The LR schedule (per optimizer step) of ``module.lr_scheduler``: ``diffusers.optimization.get_scheduler``
    (``constant`` is its ``constant_with_warmup``); the warm-up ramps as ``step / warmup_steps`` (step 0 at LR 0;
    murre's earlier hand-written schedule used ``(step + 1) / warmup_steps``), ``linear`` / ``cosine`` decay to 0
    at ``total_steps``."""
    from diffusers.optimization import get_scheduler

    options.validate()
    if options.name == "constant":
        return get_scheduler("constant_with_warmup", optimizer, num_warmup_steps=options.warmup_steps)
    if total_steps is None or total_steps <= options.warmup_steps:
        raise ConfigError(f"module.lr_scheduler.total_steps must be set (or trainer.max_steps) and > warmup_steps "
                          f"({options.warmup_steps}) for name={options.name}, got {total_steps}")
    return get_scheduler(options.name, optimizer, num_warmup_steps=options.warmup_steps,
                         num_training_steps=int(total_steps))


def _trainer_steps(module) -> int | None:
    """The attached trainer's number of optimizer steps (None without a trainer or when unbounded)."""
    trainer = getattr(module, "_trainer", None)
    if trainer is None:
        return None
    n = trainer.estimated_stepping_batches
    return int(n) if math.isfinite(n) else None

