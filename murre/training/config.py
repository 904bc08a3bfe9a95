"""The training configuration: its schema (the dataclasses below, registered in Hydra's ConfigStore), the
resolvers configs/train.yaml uses and a DDP strategy factory.

The schema (every default written once, here; configs/train.yaml and configs/experiment/ only select and
override, tests/test_config_schema.py walks them)::

    TrainOptions                the top level of configs/train.yaml (registered as ``train_schema``)
      module: ModuleOptions     group ``module``: ``default`` (MurreTrainingModule), ``lcm`` (LcmModuleOptions,
        optimizer, lr_scheduler, ema, validation, inference (murre.depth.options.InferenceDefaults), conditioning
      conditioning              group ``conditioning``: ``default`` = murre.depth.conditioning.RELEASE
      vae_fit, teacher, distillation_report   optional stages, groups: ``null`` (off) | ``default`` (on)

The other groups (``paths``, ``train_model`` -> ``model``, ``data``, ``trainer``, ``callbacks``, ``logger``)
are Hydra ``_target_`` configs of the classes they build; their keys are the classes' arguments.

Resolvers (registered by :func:`register_resolvers`, which ``scripts/train.py`` and the tests call):

* ``${murre_root:}`` -- the repository root (``$MURRE_ROOT`` if set);
* ``${murre_accum:EFFECTIVE,PER_DEVICE,DEVICES,NODES}`` -- gradient-accumulation steps so that
  ``PER_DEVICE x accumulation x DEVICES x NODES == EFFECTIVE`` (``EFFECTIVE`` null: 1); a non-integer
  ratio is an error, so the paper's 128 is reproduced exactly or not at all.
"""
from __future__ import annotations

import datetime
import os
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from murre.core.errors import CheckpointError, ConfigError, UsageError
from murre.core.schema import build_options, schema_node, to_plain
from murre.depth.conditioning import RELEASE, ConditioningConfig
from murre.depth.options import InferenceDefaults

__all__ = ["register_resolvers", "register_configs", "accumulation_steps", "ddp_strategy", "repo_root", "CONFIG_DIR",
           "TrainOptions", "ModuleOptions", "LcmModuleOptions", "OptimizerOptions", "LrSchedulerOptions",
           "EmaOptions", "ValidationOptions", "LcmOptions", "TeacherOutputOptions", "VaeFitOptions", "TeacherOptions",
           "DistillationReportOptions", "MODULE_SCHEMAS", "STAGE_SCHEMAS", "train_options", "module_options", "PATH_KEYS",
           "LR_SCHEDULES", "PREDICTION_TYPES", "check_training_checkpoint", "usage_error_in", "resolved"]

PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")
LR_SCHEDULES = ("constant", "linear", "cosine")  # diffusers.optimization.get_scheduler's, with warm-up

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
    """Gradient-accumulation steps; a batch size that is not a positive integer, or an effective batch that is
    not a multiple of the per-step batch, is a :class:`ConfigError` naming the key."""
    if isinstance(per_device, bool) or not isinstance(per_device, int) or per_device < 1:
        raise ConfigError(f"data.batch_size must be an integer >= 1, got {per_device!r}")
    if effective in (None, "null", "None"):
        return 1
    if isinstance(effective, bool) or not isinstance(effective, int) or effective < 1:
        raise ConfigError(f"effective_batch_size must be an integer >= 1 or null, got {effective!r}")
    world = _devices(devices) * int(nodes or 1)
    per_step = int(per_device) * world
    if effective % per_step:
        raise ConfigError(f"effective_batch_size={effective} is not a multiple of data.batch_size={per_device} x "
                          f"{world} device(s); change data.batch_size, trainer.devices or effective_batch_size")
    return effective // per_step


# ------------------------------------------------------------------------------------------ the schema
@dataclass
class OptimizerOptions:
    """A Hydra ``_target_`` built partially over the UNet's parameters (the paper: Adam, lr 3e-5)."""

    _target_: str = "torch.optim.Adam"
    lr: float = 3.0e-5
    betas: list = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1.0e-8
    weight_decay: float = 0.0
    fused: bool | None = None  # None: fused on CUDA


@dataclass
class LrSchedulerOptions:
    """``diffusers.optimization.get_scheduler``: ``constant`` (with warm-up), ``linear`` or ``cosine`` decay to 0
    at ``total_steps``; the warm-up ramps the LR as ``step / warmup_steps`` (step 0 at LR 0)."""

    name: str = "constant"
    warmup_steps: int = 0
    total_steps: int | None = None  # linear / cosine: where the LR reaches 0; None: the trainer's number of steps

    def validate(self, where: str = "module.lr_scheduler") -> None:
        if self.name not in LR_SCHEDULES:
            raise ConfigError(f"{where}.name must be one of {', '.join(LR_SCHEDULES)}, got {self.name!r}")
        if self.warmup_steps < 0:
            raise ConfigError(f"{where}.warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.total_steps is not None and self.total_steps <= self.warmup_steps:
            raise ConfigError(f"{where}.total_steps must be > warmup_steps ({self.warmup_steps}) or null, got "
                              f"{self.total_steps}")


@dataclass
class EmaOptions:
    """An EMA of the UNet weights (float32 shadow), used for validation and export (:class:`murre.training.ema.EMA`)."""

    enabled: bool = False  # the paper does not use (or mention) one
    decay: float = 0.9999
    start_step: int = 0
    update_every: int = 1
    warmup: bool = True  # decay min(decay, (1 + n) / (10 + n))

    def validate(self, where: str = "module.ema") -> None:
        if not 0.0 <= self.decay < 1.0:
            raise ConfigError(f"{where}.decay must be in [0, 1), got {self.decay}")
        if self.start_step < 0 or self.update_every < 1:
            raise ConfigError(f"{where}: start_step must be >= 0 and update_every >= 1, got {self.start_step}, "
                              f"{self.update_every}")


@dataclass
class ValidationOptions:
    """Validation through the inference pipeline (:func:`murre.training.evaluate.evaluate_batch`)."""

    num_inference_steps: int | None = None  # None: the model's own (module.inference.num_inference_steps)
    ensemble_size: int = 1  # one member: validation is cheap (the exported default is module.inference's)
    alignment: str | None = None  # None: module.inference.alignment
    seed: int = 0
    num_images: int = 4  # visual rows logged
    use_ema: bool = True  # validate the EMA weights when there are some


@dataclass
class ModuleOptions:
    """The ``module`` group's ``default``: :class:`murre.training.module.MurreTrainingModule`'s arguments."""

    _target_: str = "murre.training.module.MurreTrainingModule"
    prediction_type: str = "epsilon"  # epsilon (paper) | v_prediction | sample; the target follows it
    optimizer: OptimizerOptions = field(default_factory=OptimizerOptions)
    lr_scheduler: LrSchedulerOptions = field(default_factory=LrSchedulerOptions)
    ema: EmaOptions = field(default_factory=EmaOptions)
    gradient_checkpointing: bool = False
    channels_last: bool = False
    frozen_dtype: str | None = None  # cast the frozen VAE: None (keep) | bf16 | fp16
    loss_mask_threshold: float = 0.5  # a latent cell counts when >= this fraction of its pixels has valid GT
    conditioning: ConditioningConfig = field(default_factory=ConditioningConfig)  # None entries: the release's
    validation: ValidationOptions = field(default_factory=ValidationOptions)
    inference: InferenceDefaults = field(default_factory=InferenceDefaults)  # what the exported checkpoint stores
    seed: int = 0
    check_finite: bool = True
    nonfinite_checkpoint_dir: str | None = None  # None: <trainer.default_root_dir>/checkpoints

    def validate(self, where: str = "module") -> None:
        if self.prediction_type not in PREDICTION_TYPES:
            raise ConfigError(f"{where}.prediction_type must be one of {', '.join(PREDICTION_TYPES)}, got "
                              f"{self.prediction_type!r}")
        if self.frozen_dtype not in (None, "bf16", "fp16"):
            raise ConfigError(f"{where}.frozen_dtype must be null, bf16 or fp16, got {self.frozen_dtype!r}")
        if not 0.0 <= self.loss_mask_threshold <= 1.0:
            raise ConfigError(f"{where}.loss_mask_threshold must be in [0, 1], got {self.loss_mask_threshold}")
        if not self.optimizer._target_:
            raise ConfigError(f"{where}.optimizer._target_ is not set (an optimizer class, e.g. torch.optim.Adam)")
        if not self.optimizer.lr > 0:
            raise ConfigError(f"{where}.optimizer.lr must be > 0, got {self.optimizer.lr}")
        self.lr_scheduler.validate(f"{where}.lr_scheduler")
        self.ema.validate(f"{where}.ema")
        self.conditioning.validate(f"{where}.conditioning")
        self.inference.validate(f"{where}.inference")
        v = self.validation
        if v.num_inference_steps is not None and v.num_inference_steps < 1 or v.ensemble_size < 1:
            raise ConfigError(f"{where}.validation: num_inference_steps (or null) and ensemble_size must be >= 1, got "
                              f"{v.num_inference_steps}, {v.ensemble_size}")


@dataclass
class TeacherOutputOptions:
    """LCM's optional teacher-output term (:mod:`murre.training.lcm`); weight 0: off (the paper's LCM)."""

    weight: float = 0.0
    num_inference_steps: int | None = None  # the teacher's output: None = the teacher checkpoint's default steps
    ensemble_size: int | None = None  # ... and members
    views: int | None = None  # training frames in the pool; None: all
    seed: int = 0
    batch_size: int = 40  # (view, member) items per teacher call while building the pool


@dataclass
class LcmOptions:
    num_ddim_timesteps: int = 50  # N: the teacher's DDIM grid t_i = i T / N - 1
    target_decay: float = 0.95  # the target UNet's EMA decay
    huber_c: float = 0.001  # pseudo-Huber constant
    teacher_output: TeacherOutputOptions = field(default_factory=TeacherOutputOptions)

    def validate(self, where: str = "module.lcm") -> None:
        to = self.teacher_output
        if to.weight < 0 or any(v is not None and v < 1 for v in (to.num_inference_steps, to.ensemble_size, to.views)) \
                or to.batch_size < 1:
            raise ConfigError(f"{where}.teacher_output: weight must be >= 0, num_inference_steps, ensemble_size, views "
                              f"(or null) and batch_size >= 1, got {asdict(to)}")
        if not 0.0 <= self.target_decay < 1.0:
            raise ConfigError(f"{where}.target_decay must be in [0, 1), got {self.target_decay}")
        if not self.huber_c > 0:
            raise ConfigError(f"{where}.huber_c must be > 0, got {self.huber_c}")


def _lcm_inference() -> InferenceDefaults:
    return InferenceDefaults(num_inference_steps=1)


@dataclass
class LcmModuleOptions(ModuleOptions):
    """The ``module`` group's ``lcm``: latent consistency distillation (:class:`murre.training.lcm.MurreLCMModule`);
    the exported student runs 1 LCM step by default."""

    _target_: str = "murre.training.lcm.MurreLCMModule"
    inference: InferenceDefaults = field(default_factory=_lcm_inference)
    lcm: LcmOptions = field(default_factory=LcmOptions)

    def validate(self, where: str = "module") -> None:
        super().validate(where)
        self.lcm.validate(f"{where}.lcm")


MODULE_SCHEMAS = {"default": ModuleOptions, "lcm": LcmModuleOptions}


@dataclass
class VaeFitOptions:
    """Fit a stand-in VAE on the training data first (:func:`murre.training.vae_fit.fit_vae`; its defaults)."""

    cache_dir: str | None = None  # required
    base: str = "tiny"  # the architecture the overrides apply to
    architecture: dict | None = None  # overrides of the base VAE config
    steps: int = 1500
    batch_size: int = 16
    lr: float = 1.0e-3
    kl_weight: float = 1.0e-6
    num_samples: int = 512
    seed: int = 0
    depth_fraction: float = 0.5  # share of depth maps in a batch (the rest: images)
    loss: str = "mse"  # mse | l1
    log_every: int = 100
    max_seconds: float | None = None


@dataclass
class TeacherOptions:
    """Find or train the distillation teacher first (:func:`murre.training.teacher.ensure_teacher`)."""

    checkpoint: str | None = None  # an existing run's .ckpt or an exported folder; None: train one (cached)
    experiment: str = "tiny_synthetic"
    overrides: list = field(default_factory=list)
    cache_dir: str | None = None  # required


@dataclass
class DistillationReportOptions:
    """After training, score the student against its teacher (:func:`murre.training.lcm.distillation_report`)."""

    student_steps: int = 1
    seed: int = 0
    batch_size: int = 8
    max_views: int | None = None


@dataclass
class TrainOptions:
    """The top level of configs/train.yaml (the groups' own nodes are typed where they have a schema)."""

    task_name: str = "train"
    seed: int = 0
    train: bool = True  # run trainer.fit
    validate_before_training: bool = False  # score the untrained model first (the learning proof prints it)
    validate_after_training: bool = False
    ckpt_path: str | None = None  # resume: a Lightning checkpoint (optimizer, schedulers, step, RNG, data position)
    threads: int | None = None  # torch.set_num_threads (None: torch's default)
    effective_batch_size: int | None = None  # None: no accumulation; else batch_size x accumulation x devices x nodes
    report_file: str | None = None  # the metrics (JSON)
    # the optional stages (groups vae_fit, teacher, distillation_report: null = off, default = on)
    vae_fit: VaeFitOptions | None = None
    teacher: TeacherOptions | None = None
    distillation_report: DistillationReportOptions | None = None
    module: Any = None  # ModuleOptions / LcmModuleOptions (the module group, by its _target_)
    conditioning: ConditioningConfig = field(default_factory=ConditioningConfig)
    # the _target_ groups (the classes' own arguments)
    paths: dict = field(default_factory=dict)
    model: dict = field(default_factory=dict)
    data: dict = field(default_factory=dict)
    trainer: dict = field(default_factory=dict)
    callbacks: dict | None = None
    logger: dict | None = None


#: the optional stages of a run, each a config group: ``null`` (off) or ``default`` (its schema, then the
#: experiment's values), so every key of an enabled stage can be overridden (teacher.checkpoint=...)
STAGE_SCHEMAS = {"vae_fit": VaeFitOptions, "teacher": TeacherOptions, "distillation_report": DistillationReportOptions}
#: the nodes of configs/train.yaml that are config groups (not in train_schema)
GROUPS = ("module", "conditioning", "paths", "model", "data", "trainer", "callbacks", "logger", *STAGE_SCHEMAS)

#: the keys whose values are paths: from the command line they are data, never interpolated
PATH_KEYS = ("ckpt_path", "paths.", "model.path", "model.vae_path", "teacher.checkpoint", "teacher.cache_dir",
             "vae_fit.cache_dir", "report_file")


def usage_error_in(e: BaseException | None, kinds: tuple = (UsageError,)) -> BaseException | None:
    """The one-line error (of ``kinds``) behind ``e``: OmegaConf and Hydra wrap what a resolver or a constructor
    raises."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, kinds):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def resolved(cfg) -> dict:
    """The config as plain values, every interpolation resolved; a resolver's :class:`UsageError` (the effective
    batch, ...) comes out as itself, other resolution errors as a one-line :class:`ConfigError`."""
    try:
        return to_plain(cfg)
    except Exception as e:  # noqa: BLE001 - OmegaConf's errors: the one we raised inside, or one line
        found = usage_error_in(e)
        if found is not None:
            raise found from None
        raise ConfigError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None


def module_options(values, where: str = "module"):
    """:class:`ModuleOptions` (or the LCM's, by ``_target_``) from a mapping, checked (ConfigError naming the key)."""
    d = dict(values or {})
    target = d.get("_target_") or ModuleOptions._target_
    cls = next((c for c in MODULE_SCHEMAS.values() if c._target_ == target), ModuleOptions)
    opts = build_options(cls, d, where)
    opts.validate(where)
    return opts


def train_options(cfg) -> TrainOptions:
    """The composed training config checked against the schema: unknown keys, wrong types, bad ranges, the
    effective batch and ``ckpt_path`` are :class:`ConfigError` naming the key (nothing is built)."""
    d = resolved(cfg)
    d.pop("hydra", None)
    module = d.pop("module", None)
    opts = build_options(TrainOptions, d, "")
    opts.module = module_options(module)
    opts.conditioning.validate()
    if opts.threads is not None and opts.threads < 1:
        raise ConfigError(f"threads must be >= 1 or null, got {opts.threads}")
    for name, part in (("vae_fit", opts.vae_fit), ("teacher", opts.teacher)):
        if part is not None and not part.cache_dir:
            raise ConfigError(f"{name}.cache_dir is not set")
    trainer = opts.trainer or {}
    accumulation_steps(opts.effective_batch_size, (opts.data or {}).get("batch_size", 1), trainer.get("devices", 1),
                       trainer.get("num_nodes", 1))
    if opts.ckpt_path is not None:
        check_training_checkpoint(opts.ckpt_path, "ckpt_path")
    return opts


def check_training_checkpoint(path, key: str) -> Path:
    """A quick structural check of a Lightning checkpoint file (torch's zip format; nothing is loaded): it exists,
    is a file, and its zip directory is complete.  Raises :class:`~murre.core.errors.CheckpointError` naming
    ``key`` and the file."""
    p = Path(str(path)).expanduser()
    if str(path) == "":
        raise CheckpointError(f"{key} is empty: give a checkpoint file (e.g. .../checkpoints/last.ckpt) or null")
    if not p.exists():
        raise CheckpointError(f"{key}={p}: checkpoint not found")
    if not p.is_file():
        raise CheckpointError(f"{key}={p}: not a checkpoint file (a folder?)")
    if p.stat().st_size == 0:
        raise CheckpointError(f"{key}={p}: checkpoint file is empty")
    try:
        with zipfile.ZipFile(p) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError) as e:
        raise CheckpointError(f"{key}={p}: not a complete checkpoint (truncated or not written by torch.save: "
                              f"{str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if not any(n.endswith("data.pkl") for n in names):
        raise CheckpointError(f"{key}={p}: not a torch checkpoint (no data.pkl in it)")
    return p


def register_configs() -> None:
    """The schema nodes of configs/train.yaml in Hydra's ConfigStore (idempotent): ``train_schema`` (the top
    level), ``module/default`` and ``module/lcm``, ``conditioning/default`` (the release's conditioning)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    top = {k: v for k, v in schema_node(TrainOptions).items() if k not in GROUPS}
    cs.store(name="train_schema", node=top)
    for name, cls in MODULE_SCHEMAS.items():
        cs.store(group="module", name=name, node=schema_node(cls))
    cs.store(group="conditioning", name="default", node=asdict(RELEASE))
    for group, cls in STAGE_SCHEMAS.items():  # optional stages: null (off) or default (on, with these keys)
        cs.store(group=group, name="default", node=schema_node(cls))


def register_resolvers() -> None:
    """The resolvers configs/train.yaml uses, and its schema nodes (:func:`register_configs`).  Idempotent; call
    it before Hydra composes train.yaml."""
    from omegaconf import OmegaConf

    register_configs()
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
