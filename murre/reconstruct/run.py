"""The run: every stage in order (SfM, depth, fusion, evaluation, report), its state in ``WORK/run.json``
(per-stage fingerprints, outputs, timings), fusion of a work folder and the end-of-run summary."""
from __future__ import annotations

import contextlib
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import murre
from murre.core.atomic import OUTPUT_ERRNOS, OutputError, ensure_dir, is_writable_dir, os_error_message, read_json
from murre.core.errors import ConfigError, SceneError
from murre.core.fingerprint import fingerprint as _hash
from murre.core.lock import work_lock
from murre.core.stages import StageRecords, remove_leftovers
from murre.depth.distributed import view_group
from murre.depth.options import resolve_source
from murre.depth.predict import check_checkpoint, depth_files
from murre.depth.stage import follow_depth_job
from murre.evaluation.scene import EvaluationOptions, evaluate_reconstruction, find_ground_truth, similarity_to_gt, write_metrics
from murre.fusion.work import FusionOptions, fuse_work_dir
from murre.reconstruct.config import RunOptions, load_config, options_from_config
from murre.reconstruct.depth import depth_stage
from murre.reconstruct.report import ReportOptions, write_report
from murre.scene import load_scene, views_from_reconstruction
from murre.sfm import SfmOptions, run_sfm

STATE_VERSION = 2  # 2: stage records carry their outputs' size/mtime/hash (murre.core.stages)


@dataclass
class ReconstructionResult:
    scene_dir: Path
    work_dir: Path
    mesh_path: Path | None
    points_path: Path | None
    report_path: Path | None
    metrics: dict | None
    depth_source: str
    stages: dict
    summary: dict

    @property
    def is_baseline(self) -> bool:
        return self.depth_source == "baseline"



# ------------------------------------------------------------------------------------------ the run
class _Run:
    """A run's infrastructure: the work folder, the log (and ``reconstruct.log``), the stage records
    (``WORK/run.json``, :class:`murre.core.stages.StageRecords`), the launched group.  The options do not
    live here: :func:`_reconstruct` hands each stage its own."""

    def __init__(self, scene_dir: Path, work: Path, force: Sequence[str], log: Callable[[str], None],
                 group=None, readonly: bool = False):
        self.scene_dir, self.work, self.group, self.readonly = scene_dir, work, group, readonly
        self._log = log
        self.log_file = None
        self.records = StageRecords(work / "run.json", work, log=self.log, version=STATE_VERSION, force=force,
                                    readonly=readonly)

    def log(self, msg: str) -> None:
        self._log(msg)
        if self.log_file is not None:
            try:
                self.log_file.write(msg + "\n")
                self.log_file.flush()
            except OSError as e:
                f, self.log_file = self.log_file, None
                raise OutputError(os_error_message(e, Path(f.name))) from None

    def header(self, opts: RunOptions) -> dict:
        versions = {"murre": murre.__version__, "python": sys.version.split()[0]}
        for mod in ("numpy", "open3d", "pycolmap", "torch"):
            m = sys.modules.get(mod)
            if m is not None:
                versions[mod] = getattr(m, "__version__", "?")
        return {"scene": str(self.scene_dir), "work_dir": str(self.work), "config": asdict(opts),
                "versions": versions}


BASELINE_NOTE = ("BASELINE DEPTH: no model.checkpoint given, so this is the KNN-densified SfM depth "
                 "(no learned model). Pass model.checkpoint=PATH to run Murre.")


def reconstruct(scene_dir: Path | str | None = None, cfg=None, *, overrides: Sequence[str] = (),
                log: Callable[[str], None] = print) -> ReconstructionResult:
    """Reconstruct ``scene_dir`` (or ``cfg.scene``) with config ``cfg`` (DictConfig / mapping /
    :class:`RunOptions`; default: ``configs/reconstruct.yaml`` composed with ``overrides``).

    Raises :class:`murre.core.errors.UsageError` (one-line message naming the file or option) on bad input.
    """
    if cfg is None:
        cfg = load_config(overrides)
    elif overrides:
        raise ValueError("pass either cfg or overrides, not both")
    opts = options_from_config(cfg)
    if scene_dir is not None:
        opts.scene = str(scene_dir)
    if not opts.scene:
        raise ConfigError("no scene folder given (scene=PATH)")
    scene = Path(opts.scene)
    if not scene.is_dir():
        raise SceneError(f"{scene}: scene folder does not exist")

    # launched: the ranks meet twice (rank 0's depth job after SfM, all views written); the other ranks take
    # their share of the depth job rank 0 sends; an error on any rank reaches the others there
    group = view_group(opts.depth.barrier_timeout_s, steps=2)
    if group is not None and not group.is_main:
        return follow_depth_job(group, log)  # type: ignore[return-value]
    with group.guard() if group is not None else contextlib.nullcontext():
        return _reconstruct_main(scene, opts, group, log)


def _reconstruct_main(scene: Path, opts: RunOptions, group, log) -> ReconstructionResult:
    """Rank 0 of a launched run, or the only process: lock, log, every stage."""
    work = Path(opts.work_dir) if opts.work_dir else scene / "murre"
    try:
        if work.is_dir() and not is_writable_dir(work):  # a finished run still gives its summary
            run = _Run(scene, work, opts.force, log, group, readonly=True)
            run.log(f"[reconstruct] {work} is read-only: finished stages are reused and nothing is written "
                    f"(no lock, log or run.json)")
            return _reconstruct(run, opts)
        ensure_dir(work)
        with work_lock(work):
            run = _Run(scene, work, opts.force, log, group)
            try:
                run.log_file = open(work / "reconstruct.log", "a", encoding="utf-8")
            except OSError as e:
                raise OutputError(os_error_message(e, work / "reconstruct.log")) from None
            try:
                run.log(f"==== murre reconstruct {time.strftime('%Y-%m-%d %H:%M:%S')}: {scene} -> {work}")
                n = remove_leftovers([work, work / "sfm", work / "sparse", work / "report_files"],
                                     recursive=[work / "depth"])
                if n:
                    run.log(f"[reconstruct] removed {n} temporary file(s) left by an interrupted run")
                return _reconstruct(run, opts)
            finally:
                with contextlib.suppress(OSError):
                    run.log_file.close()
    except OSError as e:  # disk full, read-only, permissions: one line naming the path and the cause
        if e.errno in OUTPUT_ERRNOS and not isinstance(e, FileNotFoundError):
            raise OutputError(os_error_message(e, e.filename or work)) from None
        raise


def _reconstruct(run: _Run, opts: RunOptions) -> ReconstructionResult:
    """The stages in order, each given its own options."""
    log = run.log
    run.records.header = run.header(opts)
    source = resolve_source(opts.depth, opts.model.checkpoint)
    if source == "baseline":
        bar = "=" * 100
        log(bar)
        log("WARNING: " + BASELINE_NOTE)
        log(bar)
    else:  # before any stage: a missing or broken checkpoint must not surface after minutes of SfM
        check_checkpoint(opts.model.checkpoint)
    if opts.deterministic:
        if opts.sfm.num_threads != 1:
            log(f"[reconstruct] deterministic=true: sfm.num_threads={opts.sfm.num_threads} -> 1 and deterministic "
                f"torch algorithms")
        opts.sfm.num_threads = 1
    t_total = time.perf_counter()

    scene, sfm, views, unregistered = _sfm_stage(run, opts.sfm)
    depth_fp, empty = depth_stage(run, source, views, sfm.image_dir, sfm.fingerprint, opts.depth, opts.model,
                                  opts.conditioning, progress=bool(opts.progress),
                                  deterministic=bool(opts.deterministic))
    fus_fp, (mesh_path, points_path), fusion_stats = _fusion_stage(run, opts.fusion, depth_fp, views,
                                                                   bool(opts.progress))
    gt, eval_fp, metrics = _evaluation_stage(run, opts.evaluation, fus_fp, mesh_path, points_path)
    report_path = _report_stage(run, opts.report, eval_fp, source, opts.model.checkpoint, sfm, views, gt,
                                metrics, fusion_stats, opts.evaluation.gt_depth_scale, bool(opts.progress))

    summary = {"scene": str(run.scene_dir), "work_dir": str(run.work), "depth_source": source,
               "registered": len(views), "images": len(scene.image_names), "unregistered": unregistered,
               "empty_views": empty, "sfm": sfm.summary.get("reconstruction", {}), "sfm_mode": sfm.summary.get("mode"),
               "fusion": fusion_stats, "total_seconds": time.perf_counter() - t_total}
    run.records.header = run.header(opts)
    run.records.save(summary=summary)
    result = ReconstructionResult(run.scene_dir, run.work, mesh_path if mesh_path and mesh_path.exists() else None,
                                  points_path if points_path and points_path.exists() else None, report_path,
                                  metrics, source, dict(run.records.current), summary)
    for line in format_run_summary(result).splitlines():
        log(line)
    return result


def _sfm_stage(run: _Run, options: SfmOptions):
    """SfM and the per-view sparse points (:func:`murre.sfm.run_sfm`, its own stage records in
    ``WORK/sfm/state.json``); this run's record of it.  Returns (scene, SfmResult, registered views, the names
    of the images SfM did not register)."""
    t0 = time.perf_counter()
    scene = load_scene(run.scene_dir, run.work, log=run.log)
    sfm = run_sfm(scene, options, work_dir=run.work, force="sfm" in run.records.force, log=run.log)
    views = views_from_reconstruction(sfm.reconstruction)
    if not views:
        raise SceneError(f"{run.scene_dir}: SfM registered no view")
    cached = all(v.get("cached") for v in sfm.summary.get("stages", {}).values())
    run.records.done("sfm", sfm.fingerprint, time.perf_counter() - t0, cached=cached, registered=len(views),
                     total=len(scene.image_names))
    unregistered = sorted(set(scene.image_names) - {v.name for v in views})
    if unregistered:
        run.log(f"warning: {len(unregistered)} image(s) not registered by SfM (no depth, not fused), e.g. "
                f"{unregistered[0]!r}")
    return scene, sfm, views, unregistered


def _fusion_stage(run: _Run, options: FusionOptions, depth_fp: str, views, progress: bool):
    """TSDF mesh and / or point cloud from the depth maps.  Returns (fingerprint, (mesh, points) paths or
    None for those the method does not make, stats)."""
    t0 = time.perf_counter()
    work = run.work
    depth_stats = [(v.name, depth_files(work, v.name).depth.stat().st_mtime_ns,
                    depth_files(work, v.name).depth.stat().st_size) for v in views]
    fp = _hash([depth_fp, depth_stats, asdict(options)])
    mesh_path = work / "mesh.ply" if options.method in ("both", "tsdf") else None
    points_path = work / "points.ply" if options.method in ("both", "points") else None
    want = [p for p in (mesh_path, points_path) if p is not None]
    stats = (run.records.records.get("fusion") or {}).get("stats", {})
    if run.records.fresh("fusion", fp, want):
        run.records.done("fusion", fp, time.perf_counter() - t0, cached=True)
        return fp, (mesh_path, points_path), stats
    with run.records.running("fusion", want):
        stats = fuse_work_dir(work, options, run.log, progress)
        for p in (work / "mesh.ply", work / "points.ply"):
            if p not in want and p.exists():
                p.unlink()
    run.records.done("fusion", fp, time.perf_counter() - t0, outputs=want, stats=stats)
    return fp, (mesh_path, points_path), stats


def _evaluation_stage(run: _Run, options: EvaluationOptions, fus_fp: str, mesh_path: Path | None,
                      points_path: Path | None):
    """Metrics against the scene's ground truth, when it has some.  Returns (ground truth, fingerprint,
    metrics or None)."""
    t0 = time.perf_counter()
    work, scene_dir = run.work, run.scene_dir
    gt = find_ground_truth(scene_dir, options)

    def where(p):  # relative to the scene when inside it: a moved scene folder keeps its cache
        try:
            return Path(p).resolve().relative_to(scene_dir.resolve()).as_posix()
        except ValueError:
            return str(p)

    def stats(p: Path) -> list:  # a GT file, or every file of a GT folder: an edited one is evaluated again
        files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
        return [(where(q), q.stat().st_size, q.stat().st_mtime_ns) for q in files]

    gt_stats = [stats(p) for p in (gt.mesh, gt.cameras, gt.depth_dir) if p is not None]
    fp = _hash([fus_fp, asdict(options), gt_stats])
    metrics_path = work / "metrics.json"
    if not (options.enabled and gt.any):
        _retire(run, "evaluation")
        run.records.done("evaluation", fp, time.perf_counter() - t0, skipped="no ground truth" if not gt.any
                         else "disabled")
        return gt, fp, None
    if run.records.fresh("evaluation", fp, [metrics_path]):
        run.records.done("evaluation", fp, time.perf_counter() - t0, cached=True)
        return gt, fp, read_json(metrics_path)
    run.log("[evaluation] comparing with the scene's ground truth")
    with run.records.running("evaluation", [metrics_path]):
        metrics = evaluate_reconstruction(scene_dir, work, options, mesh_path, points_path, log=run.log)
        if metrics is not None:
            write_metrics(metrics_path, metrics)
    run.records.done("evaluation", fp, time.perf_counter() - t0, outputs=[metrics_path])
    return gt, fp, metrics


def _report_stage(run: _Run, options: ReportOptions, eval_fp: str, source: str, checkpoint, sfm, views, gt,
                  metrics: dict | None, fusion_stats: dict, gt_depth_scale: float, progress: bool) -> Path | None:
    """``report.html`` (+ ``report_files/``).  Disabled, the report an earlier run wrote is removed, so no
    page describes an older mesh.  Returns its path, or None."""
    if not options.enabled:
        _retire(run, "report")
        return None
    t0 = time.perf_counter()
    work = run.work
    report_path = work / "report.html"
    outputs = [report_path, work / "report_files"]
    fp = _hash([eval_fp, asdict(options), {k: v.get("fingerprint") for k, v in run.records.current.items()}])
    if run.records.fresh("report", fp, outputs):
        run.records.done("report", fp, time.perf_counter() - t0, cached=True)
        return report_path
    sim = similarity_to_gt(views, str(sfm.summary.get("mode", "")).startswith("triangulation"), gt) if gt.any else None
    with run.records.running("report", outputs):
        write_report(report_path, work_dir=work, scene_dir=run.scene_dir,
                     title=f"murre reconstruction: {run.scene_dir.name}",
                     source_note=BASELINE_NOTE if source == "baseline" else f"Depth: Murre ({checkpoint})",
                     is_baseline=source == "baseline", sfm_summary=sfm.summary, stages=dict(run.records.current),
                     metrics=metrics, fusion_stats=fusion_stats, views=views, gt=gt if gt.any else None,
                     gt_scale=sim.scale if sim is not None else None, gt_depth_scale=gt_depth_scale,
                     options=options, log=run.log, progress=progress)
    run.records.done("report", fp, time.perf_counter() - t0, outputs=outputs)
    return report_path


def _retire(run: _Run, stage: str) -> None:
    """A stage that is off in this run: remove the outputs its record says an earlier run wrote (only
    those: a file the project did not write is never deleted) and drop the record."""
    files = [p for p in run.records.recorded_outputs(stage) if p.is_file()]
    if run.readonly or not (files or stage in run.records.records):
        return
    for p in files:
        with contextlib.suppress(OSError):
            p.unlink()
    for d in sorted({p.parent for p in files}, key=lambda d: -len(d.parts)):
        if d != run.work and d.is_dir() and not any(d.iterdir()):
            with contextlib.suppress(OSError):
                d.rmdir()
    if files:
        run.log(f"[{stage}] off in this run: removed what an earlier run of it wrote "
                f"({', '.join(sorted(run.records.rel(p) for p in files)[:3])}{', ...' if len(files) > 3 else ''})")
    run.records.forget(stage)


def format_run_summary(r: ReconstructionResult) -> str:
    """The one-screen summary printed at the end of a run."""
    s = r.summary
    L = ["", "=" * 78, f"murre reconstruct: {s['scene']}", "-" * 78]
    if r.is_baseline:
        L.append("DEPTH SOURCE: BASELINE (KNN-densified SfM depth, no model; set model.checkpoint=PATH for Murre)")
    else:
        L.append("depth source: Murre")
    sf = s.get("sfm", {})
    L.append(f"SfM ({s.get('sfm_mode')}): {s['registered']}/{s['images']} images registered, {sf.get('points', 0)} "
             f"points, mean track {sf.get('mean_track_length', 0):.2f}, reproj. error "
             f"{sf.get('mean_reprojection_error', 0):.3f} px")
    d = r.stages.get("depth", {})
    al = d.get("alignment") or {}
    line = f"depth: {s['registered']} views ({d.get('computed', 0)} computed now)"
    if s.get("empty_views"):
        line += f", {len(s['empty_views'])} without depth (too few SfM points)"
    if al.get("mean_inlier_fraction") is not None and al.get("method") not in (None, "none"):
        line += f"; alignment {al['method']}: {100 * al['mean_inlier_fraction']:.0f} % inliers, {al['fallbacks']} fallbacks"
    L.append(line)
    fs = s.get("fusion") or {}
    if "tsdf" in fs:
        t = fs["tsdf"]
        L.append(f"mesh: {t['vertices']} vertices, {t['triangles']} triangles (voxel {t['voxel_size']:.4g}, "
                 f"{t['chunks']} chunk(s), {t['floater_vertices_removed']} floater vertices removed)")
    if "points" in fs:
        L.append(f"points: {fs['points']['points']} ({100 * fs['points']['kept_fraction']:.1f} % of pixels consistent)")
    m = r.metrics
    if m:
        if "depth" in m:
            dm = m["depth"]["mean"]
            L.append(f"depth vs GT: AbsRel {dm['abs_rel']:.4f}  RMSE {dm['rmse']:.4g}  delta1 {dm['delta1']:.4f}"
                     + ("  (median-scaled)" if m["depth"].get("median_scaled") else ""))
        for kind in ("mesh", "points"):
            for thr, mm in (m.get(kind) or {}).items():
                L.append(f"{kind} vs GT @ {thr}: acc {mm['accuracy']:.4g}  comp {mm['completeness']:.4g}  "
                         f"P {mm['precision']:.3f}  R {mm['recall']:.3f}  F {mm['fscore']:.3f}")
    else:
        L.append("evaluation: no ground truth in the scene")
    L.append("time: " + " | ".join(f"{k} {v.get('seconds', 0):.1f}s{' (cached)' if v.get('cached') else ''}"
                                   for k, v in r.stages.items()) + f" | total {s['total_seconds']:.1f}s")
    outs = [str(p) for p in (r.mesh_path, r.points_path, r.report_path) if p is not None]
    L.append("outputs: " + ", ".join(outs))
    L.append("=" * 78)
    return "\n".join(L)
