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

Optional, off by default (``lcm.teacher_output.weight: 0``, the paper's LCM): a **teacher-output term**.
Consistency distillation makes the one-step student approximate the teacher's ODE solution for *one* noise
sample (one ensemble member); Murre's actual output is the pixel-wise median of ``members`` such samples
(DDIM, ``steps`` steps).  With ``weight > 0``, at the start of training the frozen teacher computes that
output, exactly as inference does (its DDIM scheduler, ``members`` seeded noises, decode, median), for a
fixed pool of ``views`` training samples (one augmentation draw each), and the student's one-step output
from pure noise at the last LCM timestep (what 1-step LCM inference runs) is also pulled towards the
VAE latent of that median depth: ``loss = CD + weight * pseudo-Huber(f_s(eps, T-1) - E(median))`` on a
pool mini-batch of the training batch's size.  No ground truth is used: both targets come from the teacher.

``c_skip`` / ``c_out`` are ``LCMScheduler.get_scalings_for_boundary_condition_discrete`` of the same
config, so distillation and 1-4 step inference agree.  Conditioning is exactly the base module's
(:meth:`MurrePipeline.encode_conditions`); Murre has no text guidance, so there is no guidance scale.
Export writes the target UNet with an ``LCMScheduler`` (``scripts/export_pipeline.py`` reads the
checkpoint's metadata).
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import asdict

import numpy as np
import torch

from murre.core.errors import ConfigError
from murre.depth.model.codec import decode_depth, encode_depth
from murre.depth.options import InferenceDefaults
from murre.training.components import Components
from murre.training.config import LcmModuleOptions
from murre.training.evaluate import evaluate_batch
from murre.training.module import MurreTrainingModule, latent_mask

__all__ = ["MurreLCMModule", "predicted_x0_eps", "student_pipeline", "distillation_report",
           "format_distillation_report"]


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
    """``lcm`` (:class:`murre.training.config.LcmOptions`): ``num_ddim_timesteps`` (N), ``target_decay``,
    ``huber_c``, ``teacher_output`` (``weight`` 0 = off; the teacher's output at the teacher checkpoint's default
    steps and members unless set: see the module docstring).  The other options are the base module's
    (:class:`murre.training.config.LcmModuleOptions`; the exported student's default: 1 step)."""

    options_class = LcmModuleOptions

    def __init__(self, components: Components, **options):
        teacher_pt = dict(components.scheduler_config).get("prediction_type")
        want = options.get("prediction_type", LcmModuleOptions.prediction_type)
        if teacher_pt is not None and teacher_pt != want:
            raise ConfigError(f"module.prediction_type must be the teacher's: it was trained with "
                              f"prediction_type={teacher_pt!r}; set module.prediction_type={teacher_pt} (got {want!r})")
        super().__init__(components, **options)
        from diffusers import LCMScheduler

        cfg = asdict(self.options.lcm)
        # the teacher's output: at the teacher checkpoint's own defaults unless set (the release's: 10 x 5)
        teacher = InferenceDefaults(**self.components_info.get("inference", {}))
        to = cfg["teacher_output"]
        to["num_inference_steps"] = to["num_inference_steps"] or teacher.num_inference_steps
        to["ensemble_size"] = to["ensemble_size"] or teacher.ensemble_size
        self.lcm_cfg = cfg
        self._pool: dict[str, torch.Tensor] | None = None
        self._last_extra: dict = {}
        self._pool_seconds = 0.0
        T = int(self.noise_scheduler.config.num_train_timesteps)
        N = int(cfg["num_ddim_timesteps"])
        if not 1 <= N <= T:
            raise ConfigError(f"module.lcm.num_ddim_timesteps must be in [1, {T}], got {N}")
        self.skip = T // N
        self.register_buffer("lcm_timesteps", torch.arange(1, N + 1, dtype=torch.long) * self.skip - 1, persistent=False)
        self.lcm_scheduler = LCMScheduler.from_config({**self.scheduler_config, "original_inference_steps": N})
        self.teacher_unet = copy.deepcopy(self.unet).requires_grad_(False).eval()
        self.target_unet = copy.deepcopy(self.unet).requires_grad_(False).eval()

    def on_fit_start(self) -> None:
        super().on_fit_start()
        if float(self.lcm_cfg["teacher_output"]["weight"]) > 0 and self._pool is None:
            self.build_teacher_output_pool(log=logging.getLogger(__name__).info)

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
            if self.options.channels_last:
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
        extra = {"mask_fraction": mask.mean().detach()}
        w = float(self.lcm_cfg["teacher_output"]["weight"])
        if w > 0:
            lo = self._teacher_output_loss(B, g, emb, run)
            extra["cd_loss"], extra["teacher_output_loss"] = loss.detach(), lo.detach()
            loss = loss + w * lo
        self._last_extra = extra
        return loss, extra

    def _teacher_output_loss(self, B: int, g: torch.Generator, emb: torch.Tensor, run) -> torch.Tensor:
        """pseudo-Huber between the student's 1-step output from pure noise and the teacher's output (pool)."""
        if self._pool is None:
            self.build_teacher_output_pool()
        pool = self._pool
        idx = torch.randint(0, pool["cond"].shape[0], (B,), generator=g, device=self.device)
        cond, target = pool["cond"][idx.cpu()].to(self.device), pool["target"][idx.cpu()].to(self.device)
        x = torch.randn(target.shape, generator=g, device=self.device, dtype=torch.float32)
        T = self.lcm_timesteps[-1:].to(self.device).expand(B)
        a_T = self.noise_scheduler.alphas_cumprod.to(self.device)[T].view(-1, 1, 1, 1)
        inp = torch.cat([cond, x], dim=1)
        if self.options.channels_last:
            inp = inp.contiguous(memory_format=torch.channels_last)
        out = self.unet(inp, T, encoder_hidden_states=emb[:B]).sample.float()
        x0, _ = predicted_x0_eps(out, x, a_T, self.noise_scheduler.config.prediction_type)
        cs, co = self._scalings(T)
        c = float(self.lcm_cfg["huber_c"])
        return (torch.sqrt((cs * x + co * x0 - target) ** 2 + c * c) - c).mean()

    @torch.no_grad()
    def pool_error(self, unet: torch.nn.Module, seed: int = 0) -> float:
        """Mean |1-step output from pure noise - teacher-output target| over the pool (fixed noise): how well
        ``unet`` (e.g. ``teacher_unet`` or ``target_unet``) fits the targets the teacher-output term distils."""
        if self._pool is None:
            raise RuntimeError("no teacher-output pool (lcm.teacher_output.weight is 0 or training has not started)")
        cond, target = self._pool["cond"].to(self.device), self._pool["target"].to(self.device)
        g = torch.Generator(device=self.device).manual_seed(int(seed))
        x = torch.randn(target.shape, generator=g, device=self.device, dtype=torch.float32)
        T = self.lcm_timesteps[-1:].to(self.device).expand(x.shape[0])
        a_T = self.noise_scheduler.alphas_cumprod.to(self.device)[T].view(-1, 1, 1, 1)
        emb = self.empty_text_embedding.expand(x.shape[0], -1, -1)
        out = unet(torch.cat([cond, x], dim=1), T, encoder_hidden_states=emb).sample.float()
        x0, _ = predicted_x0_eps(out, x, a_T, self.noise_scheduler.config.prediction_type)
        cs, co = self._scalings(T)
        return float((cs * x + co * x0 - target).abs().mean())

    @torch.no_grad()
    def build_teacher_output_pool(self, datasets=None, log=None) -> dict:
        """The teacher's output (DDIM, ``steps`` x ``members``, pixel-wise median of the decoded members, as
        :class:`MurrePipeline` computes it) on a fixed pool of training samples, as condition latents and the
        VAE latent of the median depth.  ``datasets``: default the trainer's training sets."""
        from diffusers import DDIMScheduler
        from torch.utils.data import default_collate

        from murre.depth.pipeline import ensemble_median  # lazy: diffusers, tqdm

        to = self.lcm_cfg["teacher_output"]
        S, E, seed, bs = int(to["num_inference_steps"]), int(to["ensemble_size"]), int(to["seed"]), max(1, int(to["batch_size"]))
        if datasets is None:
            datasets = self.trainer.datamodule.train_sets
        keys = [(d, i) for d, ds in enumerate(datasets) for i in range(len(ds))]
        if to.get("views") is not None:
            keys = keys[: int(to["views"])]
        if not keys:
            raise ValueError("lcm.teacher_output: no training samples for the teacher-output pool")
        t0 = time.perf_counter()
        sched = DDIMScheduler.from_config(self.scheduler_config)  # the teacher's inference sampler
        sched.set_timesteps(S, device=self.device)
        per_batch = max(1, bs // E)
        conds, targets = [], []
        for s in range(0, len(keys), per_batch):
            chunk = keys[s:s + per_batch]
            batch = default_collate([datasets[d][(i, seed + 7919 * d + i)] for d, i in chunk])
            batch = {k: (v.to(self.device) if torch.is_tensor(v) else v) for k, v in batch.items()}
            cond, _ = self.encode_batch(batch)
            n = cond.shape[0]
            g = torch.Generator(device=self.device).manual_seed(seed * 1_000_003 + s)
            L = int(self.teacher_unet.config.in_channels) - cond.shape[1]
            lat = torch.randn((n * E, L, *cond.shape[-2:]), generator=g, device=self.device) * sched.init_noise_sigma
            c = cond.repeat_interleave(E, dim=0)
            emb = self.empty_text_embedding.expand(n * E, -1, -1)
            for t in sched.timesteps:
                inp = torch.cat([c, sched.scale_model_input(lat, t)], dim=1)
                pred = self.teacher_unet(inp, t, encoder_hidden_states=emb).sample.float()
                lat = sched.step(pred, t, lat).prev_sample
            dec = decode_depth(self.vae, lat)[:, 0]
            depth = dec.view(n, E, *dec.shape[-2:])
            med = torch.stack([ensemble_median(depth[j])[0] for j in range(n)]).clamp(0.0, 1.0)
            conds.append(cond.cpu())
            targets.append(encode_depth(self.vae, med[:, None]).float().cpu())
        self._pool = {"cond": torch.cat(conds), "target": torch.cat(targets)}
        self._pool_seconds = time.perf_counter() - t0
        msg = (f"teacher-output pool: {len(keys)} training samples, teacher DDIM {S} steps x {E} members, "
               f"{self._pool_seconds:.1f} s")
        (log or print)(msg)
        return self._pool

    def training_step(self, batch: dict, batch_idx: int):
        loss = super().training_step(batch, batch_idx)
        for k in ("cd_loss", "teacher_output_loss"):
            if k in self._last_extra:
                self.log(f"train/{k}", self._last_extra[k], on_step=True, on_epoch=False, batch_size=batch["image"].shape[0])
        return loss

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



# ---------------------------------------------------------------------------------------------------------------
# The learning proof's comparison (experiment=tiny_lcm, docs/training.md): is the 1-step student any good?
def student_pipeline(module: MurreLCMModule):
    """The distilled model as it is exported: the target UNet with the LCM scheduler (float32, CPU copy)."""
    from diffusers import LCMScheduler

    from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, tqdm

    cfg = {k: v for k, v in dict(module.pipeline.config).items() if not k.startswith("_")
           and k not in ("unet", "vae", "scheduler", "text_encoder", "tokenizer")}
    return MurrePipeline(unet=copy.deepcopy(module.target_unet).float().cpu().eval(),
                         vae=copy.deepcopy(module.vae).float().cpu().eval(),
                         scheduler=LCMScheduler.from_config(module.lcm_scheduler.config),
                         empty_text_embedding=module.empty_text_embedding.detach().cpu(), **cfg)


def _score(pipe, datasets, steps: int, ensemble: int, seed: int, batch_size: int, max_depth=None,
           max_views: int | None = None) -> list[dict]:
    from torch.utils.data import default_collate

    results: list[dict] = []
    for ds in datasets:
        n = len(ds) if max_views is None else min(len(ds), int(max_views))
        for s in range(0, n, batch_size):
            batch = default_collate([ds[(i, seed + i)] for i in range(s, min(n, s + batch_size))])
            results += evaluate_batch(pipe, batch, steps, ensemble, "ransac", seed + len(results),
                                      max_depth=max_depth, keep_outputs=True)
    return results


def _mean(results: list[dict], who: str, key: str) -> float:
    vals = [r[who][key] for r in results if np.isfinite(r[who][key])]
    return float(np.mean(vals)) if vals else float("nan")


def distillation_report(module: MurreLCMModule, datasets, teacher, seed: int = 0, batch_size: int = 8,
                        student_steps: int = 1, max_views: int | None = None, max_depth: float | None = None,
                        log=print) -> dict:
    """Score, on the same views with the same initial noise per view, after RANSAC alignment:

    * ``student``: the distilled model in ``student_steps`` LCM step(s), 1 member;
    * ``teacher_1``: the teacher in 1 DDIM step, 1 member;
    * ``teacher_default``: the teacher at its own default steps and ensemble size;
    * ``teacher_many_1``: the teacher at its default steps with 1 member: the output the student imitates;
    * ``knn``: the KNN-densified conditioning, de-normalised and aligned the same way.

    ``closeness``: mean |normalised depth - teacher_many_1's| (same noise) of the student and of
    ``teacher_1``; distillation works when the student is the closer.  ``teacher``: a pipeline (DDIM).
    """
    student = student_pipeline(module)
    d = teacher.inference_defaults()
    S, E = int(d.num_inference_steps), int(d.ensemble_size)
    runs = {"student": (student, student_steps, 1), "teacher_1": (teacher, 1, 1),
            "teacher_default": (teacher, S, E), "teacher_many_1": (teacher, S, 1)}
    res, seconds = {}, {}
    for name, (pipe, steps, ens) in runs.items():
        t0 = time.perf_counter()
        res[name] = _score(pipe, datasets, steps, ens, seed, batch_size, max_depth, max_views)
        seconds[name] = time.perf_counter() - t0
    def closeness(name, to="teacher_many_1"):
        ref = [r["output"].depth_normalized for r in res[to]]
        return float(np.mean([np.abs(r["output"].depth_normalized - t).mean() for r, t in zip(res[name], ref)]))

    rows = {name: {"steps": runs[name][1], "ensemble": runs[name][2], "seconds": round(seconds[name], 2),
                   **{k: _mean(res[name], "model", k) for k in ("abs_rel", "delta1", "rmse")}} for name in runs}
    rows["knn"] = {k: _mean(res["student"], "knn", k) for k in ("abs_rel", "delta1", "rmse")}
    report = {"num_views": len(res["student"]), "rows": rows,
              "closeness_to_teacher_many_1": {"student": closeness("student"), "teacher_1": closeness("teacher_1")},
              "closeness_to_teacher_default": {k: closeness(k, "teacher_default")
                                               for k in ("student", "teacher_1", "teacher_many_1")},
              "lcm": {k: v for k, v in module.lcm_cfg.items()}}
    if module._pool is not None:  # training-set fit of the teacher-output term (latents, same noise)
        report["teacher_output_pool_error"] = {"num_samples": int(module._pool["target"].shape[0]),
                                               "build_seconds": round(float(getattr(module, "_pool_seconds", 0.0)), 1),
                                               "teacher_1": module.pool_error(module.teacher_unet),
                                               "student": module.pool_error(module.target_unet)}
    st, t1, knn = rows["student"], rows["teacher_1"], rows["knn"]
    report["student_beats_teacher_1"] = bool(st["abs_rel"] < t1["abs_rel"] and st["delta1"] >= t1["delta1"])
    report["student_beats_knn"] = bool(st["abs_rel"] < knn["abs_rel"] and st["delta1"] >= knn["delta1"])
    report["student_closer_than_teacher_1"] = bool(report["closeness_to_teacher_many_1"]["student"]
                                                   < report["closeness_to_teacher_many_1"]["teacher_1"])
    report["student_closer_to_default_than_teacher_1"] = bool(report["closeness_to_teacher_default"]["student"]
                                                              < report["closeness_to_teacher_default"]["teacher_1"])
    log(format_distillation_report(report))
    return report


def format_distillation_report(report: dict) -> str:
    names = {"student": "student (LCM)", "teacher_1": "teacher (DDIM)", "teacher_default": "teacher (DDIM)",
             "teacher_many_1": "teacher (DDIM)", "knn": "KNN conditioning (input)"}
    close = report["closeness_to_teacher_many_1"]
    close_d = report.get("closeness_to_teacher_default", {})
    lines = [f"held-out views ({report['num_views']}), after RANSAC alignment to the sparse depth; last columns: "
             f"mean abs. diff. (normalised depth) to the teacher's many-step 1-member output / to its default output:",
             "| model | steps | members | AbsRel | delta1 | RMSE | to many-step x 1 | to default |",
             "|---|---|---|---|---|---|---|---|"]
    for key, r in report["rows"].items():
        steps = r.get("steps", "")
        ens = r.get("ensemble", "")
        c = f"{close[key]:.4f}" if key in close else ("0" if key == "teacher_many_1" else "")
        d = f"{close_d[key]:.4f}" if key in close_d else ("0" if key == "teacher_default" else "")
        lines.append(f"| {names[key]} | {steps} | {ens} | {r['abs_rel']:.4f} | {r['delta1']:.4f} | {r['rmse']:.3f} "
                     f"| {c} | {d} |")
    yes = lambda b: "yes" if b else "NO"  # noqa: E731
    lines.append(f"student beats the teacher in 1 step: {yes(report['student_beats_teacher_1'])}; beats the KNN "
                 f"conditioning: {yes(report['student_beats_knn'])}; closer to the teacher's many-step output "
                 f"than the teacher's own 1 step: {yes(report['student_closer_than_teacher_1'])} (1 member), "
                 f"{yes(report.get('student_closer_to_default_than_teacher_1', False))} (its default output)")
    return "\n".join(lines)
