"""End-to-end reconstruction of a scene folder, stage by stage, cached and resumable.

    images -> SfM -> sparse depth -> depth (+ alignment) -> fusion -> evaluation -> report

``reconstruct(scene, cfg)`` runs (or reuses) every stage in the work folder ``WORK`` (default
``SCENE/murre``)::

    WORK/sfm/, WORK/sparse/       SfM and per-view points (murre.sfm, its own per-stage cache)
    WORK/depth/<name>.npy ...     per-view depth in SfM units (+ .json sidecar: settings, fingerprint)
    WORK/mesh.ply, points.ply     fused geometry in the scene's (SfM) coordinates
    WORK/metrics.json             metrics against the scene's ground truth, when it has some
    WORK/report.html              the report (+ report_files/)
    WORK/run.json                 config, versions, per-stage fingerprints and timings
    WORK/reconstruct.log          the log of every run

Caching (:mod:`murre.core.stages`, the engine SfM's stages use too): each stage has a fingerprint of its
inputs and options (chained: a change re-runs what depends on it); a stage whose fingerprint and recorded
outputs are unchanged is reused, otherwise one log line says why it runs again.  The depth stage is
resumable per view: a view is finished when its JSON sidecar (written last) carries the current
fingerprint.  Every file is written to a temporary sibling and renamed into place, so nothing
half-written is ever read back; leftovers of a run that died are removed at the next start.

Depth sources: ``model.checkpoint=PATH`` runs the Murre pipeline (``murre.depth.predict.pipeline_from_config``);
without a checkpoint the KNN-densified SfM depth baseline (:mod:`murre.depth.baseline`) runs, and the log,
the summary and the report say so.  Under ``accelerate launch`` / ``torchrun`` the depth stage runs on every
rank (views split with accelerate's state, :mod:`murre.depth.distributed`); rank 0 runs SfM before and fusion
after the ranks' two meeting points, where an error on any rank stops every rank with one line naming it
(``depth.barrier_timeout_s`` bounds the wait for a lost process).  ``depth.num_processes > 1`` without a launcher spawns that many local processes that
run the same code (one GPU each when there are enough GPUs).

Configuration: ``configs/reconstruct.yaml`` (Hydra) or any mapping with the same keys;
:func:`load_config` composes it with overrides.

The package, one module per job::

    config.py    RunOptions (the one schema, registered in Hydra's ConfigStore; each group's dataclass lives
                 in its stage: murre.depth.options.DepthOptions, murre.fusion.work.FusionOptions, ...),
                 load_config / options_from_config / options_from_argv
    depth.py     the depth stage of a run: fingerprint, views to compute, record (the views themselves run in
                 murre.depth.stage: one process, spawned processes or launched ranks)
    report.py    report.html: one self-contained page per run
    run.py       reconstruct(): the options, each stage given its own, run.json, the summary

The work folder's infrastructure lives in murre.core, shared with SfM and the scripts: the stage engine
(murre.core.stages: fingerprints, records, outputs, why a stage runs again), the lock (murre.core.lock) and
the atomic writes (murre.core.atomic).
"""
from murre.core.errors import ConfigError
from murre.depth.conditioning import ConditioningConfig
from murre.depth.options import DepthOptions, ModelOptions
from murre.depth.stage import DepthStageError, shard
from murre.fusion.work import FusionOptions, fuse_work_dir
from murre.reconstruct.config import (
                                      CONFIG_DIR,
                                      GROUP_SCHEMAS,
                                      PATH_KEYS,
                                      STAGES,
                                      RunOptions,
                                      command_line_overrides,
                                      load_config,
                                      options_from_argv,
                                      options_from_config,
                                      register_configs,
)
from murre.reconstruct.run import BASELINE_NOTE, ReconstructionResult, format_run_summary, reconstruct

__all__ = ["reconstruct", "load_config", "options_from_config", "options_from_argv", "RunOptions", "DepthOptions",
           "FusionOptions", "ConditioningConfig", "ModelOptions", "ReconstructionResult", "ConfigError", "DepthStageError",
           "format_run_summary", "STAGES", "shard", "CONFIG_DIR", "fuse_work_dir", "BASELINE_NOTE", "GROUP_SCHEMAS",
           "register_configs", "PATH_KEYS", "command_line_overrides"]
