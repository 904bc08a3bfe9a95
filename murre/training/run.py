"""A training run from a composed config (what ``scripts/train.py`` calls).

Steps: seed -> data module -> (optional) fit the stand-in VAE on the training data -> components ->
:class:`MurreTrainingModule` -> callbacks, logger, trainer -> (optional) validate the untrained model
-> fit (resuming from ``ckpt_path``) -> (optional) validate again -> write ``report_file``.
"""
from __future__ import annotations

import json
import logging
import os
import time
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

__all__ = ["run", "build", "NonFiniteLossError"]

from murre.core.errors import ConfigError, UsageError
from murre.datasets.base import DataError
from murre.training.components import vae_architecture
from murre.training.config import DistillationReportOptions, train_options, usage_error_in
from murre.training.lcm import MurreLCMModule, distillation_report
from murre.training.module import MurreTrainingModule, NonFiniteLossError, describe
from murre.training.teacher import ensure_teacher
from murre.training.vae_fit import fit_vae

log = logging.getLogger(__name__)


def _say(msg: str) -> None:
    import pytorch_lightning as pl

    if pl.utilities.rank_zero_only.rank == 0:
        print(msg, flush=True)


def _instantiate(node, key: str, **kwargs):
    """``hydra.utils.instantiate`` of a ``_target_`` group; a bad key or value there is one line naming the group
    (a :class:`UsageError` raised inside, e.g. a data folder that is missing, comes out as itself)."""
    from hydra.utils import instantiate

    try:
        return instantiate(node, **kwargs)
    except Exception as e:  # noqa: BLE001 - Hydra wraps what the constructor raised
        found = usage_error_in(e, (UsageError, DataError))
        if found is not None:
            raise found from None
        if isinstance(e, (TypeError, ValueError)) or type(e).__name__ == "InstantiationException":
            msg = str(e).splitlines()[0].split(", set env var HYDRA_FULL_ERROR")[0] if str(e) else type(e).__name__
            raise ConfigError(f"{key}: {msg}") from None
        raise


def build(cfg) -> dict[str, Any]:
    """Check the config against the schema (:func:`murre.training.config.train_options`: a wrong key or value is
    a one-line :class:`ConfigError`), then instantiate data module, module, callbacks, logger and trainer
    (nothing is run)."""
    import pytorch_lightning as pl
    import torch
    from hydra.utils import get_class

    opts = train_options(cfg)
    if opts.threads:
        torch.set_num_threads(int(opts.threads))
    # the frozen VAE is in eval mode on purpose
    warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode")
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\)")
    pl.seed_everything(int(opts.seed), workers=True, verbose=False)
    datamodule = _instantiate(cfg.data, "data", _recursive_=True)
    model_kw: dict[str, Any] = {}
    if opts.vae_fit is not None:
        vf = asdict(opts.vae_fit)
        datamodule.prepare_data()
        datamodule.setup("fit")
        arch = vae_architecture(vf.pop("architecture"), vf.pop("base"))
        out_dir = vf.pop("cache_dir")
        model_kw["vae_path"] = str(fit_vae(datamodule.train_sets, out_dir, arch, log=_say, **vf))
    if opts.teacher is not None and opts.model.get("path") is None:  # experiment=tiny_lcm: find or train it
        model_kw["path"] = str(ensure_teacher(asdict(opts.teacher), datamodule, data_dir=str(cfg.paths.data_dir),
                                              log=_say))
    components = _instantiate(cfg.model, "model (train_model)", **model_kw)
    module_cls = get_class(opts.module._target_)
    if not (isinstance(module_cls, type) and issubclass(module_cls, MurreTrainingModule)):
        raise ConfigError(f"module._target_ must be a MurreTrainingModule class, got {opts.module._target_}")
    module = module_cls(components, **asdict(opts.module))

    d = describe(module)
    _say(f"model: {d['source']}, UNet {d['unet_trainable_params'] / 1e6:.2f} M trainable parameters, frozen VAE "
         f"{d['vae_frozen_params'] / 1e6:.2f} M, prediction type {d['prediction_type']}")
    callbacks = [_instantiate(c, f"callbacks.{k}") for k, c in (cfg.get("callbacks") or {}).items()
                 if c and "_target_" in c]
    logger_cfg = cfg.get("logger")
    logger = _instantiate(logger_cfg, "logger") if logger_cfg and "_target_" in logger_cfg else False
    if logger is False:  # these callbacks only write to a logger
        from pytorch_lightning.callbacks import LearningRateMonitor

        callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
    trainer = _instantiate(cfg.trainer, "trainer", callbacks=callbacks, logger=logger)
    return {"datamodule": datamodule, "module": module, "trainer": trainer, "components": components,
            "options": opts}


def run(cfg) -> dict[str, Any]:
    """Run the configured stages; returns the built objects plus ``metrics`` (untrained / trained)."""
    t0 = time.perf_counter()
    parts = build(cfg)
    trainer, module, dm, opts = parts["trainer"], parts["module"], parts["datamodule"], parts["options"]
    metrics: dict[str, Any] = {}
    if opts.validate_before_training:
        trainer.validate(module, datamodule=dm, verbose=False)
        metrics["untrained"] = dict(getattr(module, "last_validation", {}))
        _say(_format("untrained model", metrics["untrained"]))
    if opts.train:
        trainer.fit(module, datamodule=dm, ckpt_path=opts.ckpt_path)
        metrics["global_step"] = int(trainer.global_step)
        metrics["train_seconds"] = round(time.perf_counter() - t0, 1)
    if opts.validate_after_training:
        trainer.validate(module, datamodule=dm, verbose=False)
        metrics["trained"] = dict(getattr(module, "last_validation", {}))
        _say(_format("trained model", metrics["trained"]))
    if "untrained" in metrics and "trained" in metrics:
        _say(learning_proof_table(metrics))
    if opts.distillation_report is not None:
        metrics["distillation"] = _distillation_report(opts.distillation_report, module, dm, parts["components"])
    report = opts.report_file
    if report and trainer.global_rank == 0:
        path = Path(report)
        path.parent.mkdir(parents=True, exist_ok=True)
        metrics["total_seconds"] = round(time.perf_counter() - t0, 1)
        path.write_text(json.dumps(metrics, indent=2, default=float) + "\n")
    parts["metrics"] = metrics
    return parts


def _distillation_report(spec: DistillationReportOptions, module, dm, components) -> dict:
    """experiment=tiny_lcm: the student in 1 step against the teacher (1 step, default) and the KNN input."""
    from murre.depth.pipeline import MurrePipeline  # lazy: diffusers, tqdm

    if not isinstance(module, MurreLCMModule):
        raise ConfigError("distillation_report needs the LCM module (module=lcm)")
    dm.setup("validate")
    path = components.info.get("path")
    if path is None:
        raise ConfigError("distillation_report needs a teacher folder (train_model=murre)")
    teacher = MurrePipeline.from_pretrained(path, device="cpu", dtype="fp32")
    t0 = time.perf_counter()
    rep = distillation_report(module, dm.val_sets, teacher, seed=spec.seed, batch_size=spec.batch_size,
                              student_steps=spec.student_steps, max_views=spec.max_views,
                              max_depth=module.conditioning["max_depth"], log=_say)
    rep["seconds"] = round(time.perf_counter() - t0, 1)
    return rep


def _format(title: str, m: dict) -> str:
    if not m:
        return f"{title}: no validation metrics"
    return (f"{title}: AbsRel {m.get('val/abs_rel', float('nan')):.4f}  delta1 {m.get('val/delta1', float('nan')):.4f}"
            f"   | KNN-densified conditioning: AbsRel {m.get('val/knn_abs_rel', float('nan')):.4f}"
            f"  delta1 {m.get('val/knn_delta1', float('nan')):.4f}")


def learning_proof_table(metrics: dict) -> str:
    u, t = metrics["untrained"], metrics["trained"]
    rows = [("untrained model", u.get("val/abs_rel"), u.get("val/delta1")),
            ("trained model", t.get("val/abs_rel"), t.get("val/delta1")),
            ("KNN conditioning (input)", t.get("val/knn_abs_rel"), t.get("val/knn_delta1"))]
    lines = ["", "held-out scenes, after RANSAC alignment to the sparse depth:",
             f"  {'':28s} {'AbsRel':>8s} {'delta1':>8s}"]
    lines += [f"  {n:28s} {a:8.4f} {d:8.4f}" for n, a, d in rows]
    verdict = "beats" if t.get("val/abs_rel", 1e9) < t.get("val/knn_abs_rel", -1) else "does NOT beat"
    lines.append(f"  -> the trained model {verdict} its own KNN-densified input")
    return "\n".join(lines)


os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
