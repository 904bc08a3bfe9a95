"""reconstruct's configuration: :class:`RunOptions` (the one schema, registered in Hydra's ConfigStore; each
group's dataclass lives in its stage's package), the checks run before any stage, and composing
``configs/reconstruct.yaml``."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from murre.core.cli import quote_override
from murre.core.errors import ConfigError
from murre.core.memory import check_fits
from murre.core.schema import build_options, schema_node, to_plain, verbatim_overrides
from murre.depth.conditioning import ConditioningConfig
from murre.depth.options import DepthOptions, ModelOptions
from murre.evaluation.scene import EvaluationOptions
from murre.fusion.work import FusionOptions
from murre.reconstruct.report import ReportOptions
from murre.sfm import SfmOptions

STAGES = ("sfm", "depth", "fusion", "evaluation", "report")
CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


# ------------------------------------------------------------------------------------------ options
@dataclass
class RunOptions:
    scene: str | None = None
    work_dir: str | None = None
    force: Any = field(default_factory=list)  # stages to recompute (a list, or [all]; one stage name works too)
    progress: bool = True
    deterministic: bool = False  # byte-identical reruns: one SfM thread, deterministic torch algorithms
    sfm: SfmOptions = field(default_factory=SfmOptions)
    depth: DepthOptions = field(default_factory=DepthOptions)
    fusion: FusionOptions = field(default_factory=FusionOptions)
    evaluation: EvaluationOptions = field(default_factory=EvaluationOptions)
    report: ReportOptions = field(default_factory=ReportOptions)
    # the depth's conditioning, Murre's and the baseline's: None = the model's own (the checkpoint's; the
    # baseline's: the release's), murre.depth.conditioning.ConditioningConfig
    conditioning: ConditioningConfig = field(default_factory=ConditioningConfig)
    model: ModelOptions = field(default_factory=ModelOptions)  # the model group (configs/model/)


#: the keys whose values are paths: from the command line they are data, never interpolated
#: (:func:`murre.core.schema.verbatim_overrides`)
PATH_KEYS = ("scene", "work_dir", "model.checkpoint", "evaluation.gt_mesh", "evaluation.gt_depth_dir",
             "evaluation.gt_cameras")

#: bytes per mesh surface sample of the evaluation (float64 xyz, its KD-tree, nearest distances and indices,
#: for the GT's and the reconstruction's samples): what ``evaluation.num_samples`` costs
EVALUATION_BYTES_PER_SAMPLE = 2 * (3 * 8 + 3 * 8 + 2 * 8 + 8)


def options_from_config(cfg) -> RunOptions:
    """Strictly typed options from a composed config (DictConfig, dict or RunOptions); ranges, choices and
    what must fit in memory are checked here, before any stage runs (ConfigError naming the key)."""
    if isinstance(cfg, RunOptions):
        opts = cfg
    else:
        d = to_plain(cfg)
        d.pop("hydra", None)
        opts = build_options(RunOptions, d, "")
    force = opts.force
    if isinstance(force, str):
        force = [force]
    force = list(force or [])
    if "all" in force:
        force = list(STAGES)
    bad = sorted(set(force) - set(STAGES))
    if bad:
        raise ConfigError(f"force: unknown stage(s) {', '.join(bad)} (stages: {', '.join(STAGES)}, all)")
    opts.force = force
    try:
        for part in (opts.sfm, opts.depth, opts.fusion, opts.evaluation, opts.report, opts.model,
                     opts.conditioning):
            part.validate()
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if opts.evaluation.enabled:
        check_fits(opts.evaluation.num_samples * EVALUATION_BYTES_PER_SAMPLE,
                   f"evaluation.num_samples={opts.evaluation.num_samples}",
                   "sampling the GT and reconstructed surfaces")
    return opts


# The schema of each config group: its ``default`` option is the dataclass's defaults, registered in Hydra's
# ConfigStore, so the group's YAML files under configs/ hold only what differs from the defaults
# (tests/test_config_schema.py walks them).  The nodes carry the dataclass's keys and default values but
# not its annotations: types are checked by :func:`murre.core.schema.build_options`, which names the key in a one-line message
# (OmegaConf's own validation would stop ``hydra.main`` with a multi-line error before any murre code runs).
GROUP_SCHEMAS = {"sfm": SfmOptions, "depth": DepthOptions, "fusion": FusionOptions, "evaluation": EvaluationOptions,
                 "report": ReportOptions, "model": ModelOptions}


def register_configs() -> None:
    """Register every group's schema as ``<group>/default`` in Hydra's ConfigStore (idempotent); call it
    before Hydra composes ``configs/reconstruct.yaml`` (:func:`load_config` and scripts/reconstruct.py do)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    top = {k: v for k, v in asdict(RunOptions()).items() if k not in GROUP_SCHEMAS}
    cs.store(name="reconstruct_schema", node=top)  # the top level (the first entry of reconstruct.yaml's defaults)
    for group, cls in GROUP_SCHEMAS.items():
        cs.store(group=group, name="default", node=schema_node(cls))


def options_from_argv(argv: Sequence[str], usage: str) -> tuple[Path, RunOptions]:
    """``(scene_dir, RunOptions)`` from a script's ``SCENE_DIR [key=value ...]``: reconstruct's config composed
    with the overrides, so scripts/fuse.py and scripts/run_sfm.py take reconstruct's keys and defaults (the one
    schema).  Raises :class:`ConfigError` (one line), ``usage`` naming the script's form."""
    argv = list(argv)
    scene = [a for a in argv if "=" not in a or Path(a).exists()]  # (a folder may have '=' in its name)
    if len(scene) != 1 or scene[0].startswith("-"):
        raise ConfigError(f"expected one scene folder and key=value overrides, got {' '.join(argv) or 'nothing'} "
                          f"({usage})")
    try:
        cfg = load_config(command_line_overrides([a for a in argv if a not in scene]
                                                 + [f"scene={quote_override(scene[0])}"]))
    except Exception as e:  # Hydra's override / composition errors
        raise ConfigError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    return Path(scene[0]), options_from_config(cfg)


def command_line_overrides(argv: Sequence[str]) -> list[str]:
    """Overrides typed on a command line, with the values of :data:`PATH_KEYS` kept verbatim (a scene folder
    named ``sc${x}`` is that folder, not an interpolation)."""
    return verbatim_overrides(argv, PATH_KEYS)


def load_config(overrides: Sequence[str] = (), config_dir: Path | str | None = None, config_name: str = "reconstruct"):
    """Compose ``configs/reconstruct.yaml`` with Hydra overrides (``["fusion=coarse", "depth.num_processes=2"]``)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    config_dir = str(Path(config_dir or CONFIG_DIR).resolve())
    gh = GlobalHydra.instance()
    was = gh.is_initialized()
    if was:  # composing inside a running Hydra app (or a test that initialised one): do it aside
        saved = gh.hydra
        gh.clear()
    try:
        with initialize_config_dir(config_dir=config_dir, version_base=None):
            return compose(config_name=config_name, overrides=list(overrides))
    finally:
        if was:
            gh.clear()
            gh.initialize(saved)  # type: ignore[arg-type]
