"""Latent consistency distillation of a trained Murre UNet (the paper's supplementary, sec. "LCM").

The trained UNet is the frozen **teacher**; it initialises the **student** (trained) and the **target**
(an EMA of the student, never trained directly).  On the LCM schedule ``t_i = i k - 1`` (``k = T / N``,
``N = num_ddim_timesteps``; the schedule ``diffusers.LCMScheduler`` samples from at inference):

1. ``x_t = sqrt(a_t) x_0 + sqrt(1 - a_t) eps`` for the GT depth latent ``x_0`` at ``t = t_i``;
2. student: ``f_s = c_skip(t) x_t + c_out(t) x0_hat(student(x_t, t))``;
3. teacher: one DDIM step from ``t`` to ``s = t - k`` with its own ``x0_hat`` and ``eps_hat``;
4. target: ``f_tgt = c_skip(s) x_s + c_out(s) x0_hat(target(x_s, s))`` (no gradient);
5. loss: pseudo-Huber ``sqrt(|f_s - f_tgt|^2 + c^2) - c`` on latents, masked like the base objective;
6. after every optimizer step ``target <- decay target + (1 - decay) student``.

``c_skip`` / ``c_out`` are ``LCMScheduler.get_scalings_for_boundary_condition_discrete`` of the same
config, so distillation and 1-4 step inference agree.  Conditioning is exactly the base module's
(:meth:`MurrePipeline.encode_conditions`); Murre has no text guidance, so there is no guidance scale.
Export writes the target UNet with an ``LCMScheduler`` (``scripts/export_pipeline.py`` reads the
checkpoint's metadata).
"""
from __future__ import annotations

import copy

import torch

from murre.training.components import Components
from murre.training.module import MurreTrainingModule, latent_mask

__all__ = ["MurreLCMModule", "predicted_x0_eps"]


def predicted_x0_eps(output: torch.Tensor, x_t: torch.Tensor, alpha_t: torch.Tensor, prediction_type: str):
    """(x0_hat, eps_hat) from a UNet output under ``prediction_type`` (alpha_t = cumulative alpha, (B,1,1,1))."""
    a, s = alpha_t.sqrt(), (1 - alpha_t).sqrt()
    if prediction_type == "epsilon":
        eps = output
        x0 = (x_t - s * eps) / a
    elif prediction_type == "v_prediction":
        x0 = a * x_t - s * output
        eps = a * output + s * x_t
    elif prediction_type == "sample":
        x0 = output
        eps = (x_t - a * x0) / s
    else:
        raise ValueError(f"unsupported prediction_type {prediction_type!r}")
    return x0, eps


class MurreLCMModule(MurreTrainingModule):
    """``lcm``: ``num_ddim_timesteps`` (N, default 50), ``target_decay`` (0.95), ``huber_c`` (0.001)."""

    def __init__(self, components: Components, lcm: dict | None = None, **kwargs):
        kwargs.setdefault("ema", {"enabled": False})
        teacher_pt = dict(components.scheduler_config).get("prediction_type")
        want = kwargs.get("prediction_type", "epsilon")
        if teacher_pt is not None and teacher_pt != want:
            raise ValueError(f"the teacher was trained with prediction_type={teacher_pt!r}; set "
                             f"module.prediction_type={teacher_pt} (got {want!r})")
        super().__init__(components, **kwargs)
        from diffusers import LCMScheduler

        cfg = {"num_ddim_timesteps": 50, "target_decay": 0.95, "huber_c": 0.001, **(lcm or {})}
        self.lcm_cfg = cfg
        T = int(self.noise_scheduler.config.num_train_timesteps)
        N = int(cfg["num_ddim_timesteps"])
        if not 1 <= N <= T:
            raise ValueError(f"lcm.num_ddim_timesteps must be in [1, {T}], got {N}")
        self.skip = T // N
        self.register_buffer("lcm_timesteps", torch.arange(1, N + 1, dtype=torch.long) * self.skip - 1, persistent=False)
        self.lcm_scheduler = LCMScheduler.from_config({**self.scheduler_config, "original_inference_steps": N})
        self.teacher_unet = copy.deepcopy(self.unet).requires_grad_(False).eval()
        self.target_unet = copy.deepcopy(self.unet).requires_grad_(False).eval()

    def train(self, mode: bool = True):
        super().train(mode)
        self.teacher_unet.eval()
        self.target_unet.eval()
        return self

    def _scalings(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cs, co = self.lcm_scheduler.get_scalings_for_boundary_condition_discrete(t.float())
        return cs.view(-1, 1, 1, 1), co.view(-1, 1, 1, 1)

    def compute_loss(self, batch: dict, position: tuple[int, int] = (0, 0)):
        cond, x0 = self.encode_batch(batch)
        B = x0.shape[0]
        g = self._generator(position)
        noise = torch.randn(x0.shape, generator=g, device=self.device, dtype=torch.float32)
        idx = torch.randint(0, len(self.lcm_timesteps), (B,), generator=g, device=self.device)
        t = self.lcm_timesteps.to(self.device)[idx]
        s = (t - self.skip).clamp_min(0)
        ac = self.noise_scheduler.alphas_cumprod.to(self.device)
        a_t, a_s = ac[t].view(-1, 1, 1, 1), ac[s].view(-1, 1, 1, 1)
        x_t = self.noise_scheduler.add_noise(x0, noise, t)
        emb = self.empty_text_embedding.expand(B, -1, -1)
        ptype = self.noise_scheduler.config.prediction_type

        def run(unet, x, tt):
            inp = torch.cat([cond, x], dim=1)
            if self.hparams.channels_last:
                inp = inp.contiguous(memory_format=torch.channels_last)
            return unet(inp, tt, encoder_hidden_states=emb).sample.float()

        cs_t, co_t = self._scalings(t)
        x0_s, _ = predicted_x0_eps(run(self.unet, x_t, t), x_t, a_t, ptype)
        f_student = cs_t * x_t + co_t * x0_s
        with torch.no_grad():
            x0_te, eps_te = predicted_x0_eps(run(self.teacher_unet, x_t, t), x_t, a_t, ptype)
            x_s = a_s.sqrt() * x0_te + (1 - a_s).sqrt() * eps_te  # DDIM step t -> s
            cs_s, co_s = self._scalings(s)
            x0_tg, _ = predicted_x0_eps(run(self.target_unet, x_s, s), x_s, a_s, ptype)
            f_target = cs_s * x_s + co_s * x0_tg
        mask = latent_mask(batch["depth_valid"], self.latent_factor, self.loss_mask_threshold).to(x0.device)
        c = float(self.lcm_cfg["huber_c"])
        err = torch.sqrt((f_student - f_target) ** 2 + c * c) - c
        loss = (err * mask).sum() / (mask.sum() * err.shape[1]).clamp_min(1.0)
        return loss, {"mask_fraction": mask.mean().detach()}

    @torch.no_grad()
    def _update_target(self) -> None:
        d = float(self.lcm_cfg["target_decay"])
        tgt = [p for p in self.target_unet.parameters()]
        src = [p.detach() for p in self.unet.parameters()]
        torch._foreach_lerp_(tgt, src, 1.0 - d)

    def optimizer_step(self, *args, **kwargs) -> None:
        super().optimizer_step(*args, **kwargs)
        self._update_target()

    def on_validation_epoch_start(self) -> None:
        super().on_validation_epoch_start()
        # validate what is exported: the target UNet with the LCM scheduler
        self._val_backup = ([p.detach().clone() for p in self.unet.parameters()], self.pipeline.scheduler)
        with torch.no_grad():
            for p, q in zip(self.unet.parameters(), self.target_unet.parameters()):
                p.copy_(q)
        from diffusers import LCMScheduler

        self.pipeline.scheduler = LCMScheduler.from_config(self.lcm_scheduler.config)

    def on_validation_epoch_end(self) -> None:
        params, sched = self._val_backup
        with torch.no_grad():
            for p, b in zip(self.unet.parameters(), params):
                p.copy_(b)
        self.pipeline.scheduler = sched
        super().on_validation_epoch_end()

    def murre_metadata(self) -> dict:
        meta = super().murre_metadata()
        meta["export_unet"] = "target_unet."
        meta["scheduler_class"] = "LCMScheduler"
        meta["scheduler_config"] = {k: v for k, v in dict(self.lcm_scheduler.config).items() if not k.startswith("_")}
        meta["lcm"] = dict(self.lcm_cfg)
        return meta

