"""The run: every stage in order (SfM, depth, fusion, evaluation, report), its state in ``WORK/run.json``
(per-stage fingerprints, outputs, timings), fusion of a work folder and the end-of-run summary."""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

import murre
from murre.core.atomic import OUTPUT_ERRNOS, OutputError, ensure_dir, file_record, is_writable_dir, os_error_message, record_matches
from murre.core.fingerprint import fingerprint as _hash
from murre.depth.distributed import view_group
from murre.depth.predict import check_checkpoint, depth_files
from murre.depth.sparse import load_view_points, sparse_path
from murre.depth.stage import follow_depth_job
from murre.evaluation.scene import evaluate_reconstruction, find_ground_truth, similarity_to_gt, write_metrics
from murre.fusion.points import fuse_points, neighbors_by_distance, neighbors_from_point_ids
from murre.fusion.tsdf import fuse_tsdf, resolve_geometry
from murre.fusion.views import fusion_views, scene_bounds, sfm_points
from murre.reconstruct.config import ConfigError, FusionOptions, RunOptions, _resolve_source, load_config, options_from_config
from murre.reconstruct.depth import _depth_stage
from murre.reconstruct.report import write_report
from murre.reconstruct.workdir import _atomic_json, _cleanup_leftovers, _Lock, _read_json
from murre.scene import SceneError, load_scene, views_from_reconstruction
from murre.sfm import run_sfm

STATE_VERSION = 2  # 2: stage records carry their outputs' size/mtime/hash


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
    def __init__(self, scene_dir: Path, opts: RunOptions, log: Callable[[str], None]):
        self.scene_dir = scene_dir
        self.opts = opts
        self.work = Path(opts.work_dir) if opts.work_dir else scene_dir / "murre"
        self._log = log
        self.state_path = self.work / "run.json"
        prev = _read_json(self.state_path) or {}
        self.prev_stages = prev.get("stages", {}) if prev.get("version") == STATE_VERSION else {}
        self.stages: dict[str, dict] = {}
        self.invalid = False
        self.log_file = None
        self.group = None  # murre.depth.distributed.ViewGroup of a launched run (rank 0 here)
        self.readonly = False  # the work folder cannot be written: only finished stages can be reused

    def log(self, msg: str) -> None:
        self._log(msg)
        if self.log_file is not None:
            try:
                self.log_file.write(msg + "\n")
                self.log_file.flush()
            except OSError as e:
                f, self.log_file = self.log_file, None
                raise OutputError(os_error_message(e, Path(f.name))) from None

    def _rel(self, path: Path) -> str:
        try:
            return Path(path).relative_to(self.work).as_posix()
        except ValueError:
            return str(path)

    def fresh(self, stage: str, fp: str, *outputs: Path) -> bool:
        """Whether ``stage`` can be reused: same fingerprint, finished, and every output still the file the
        stage recorded (size, then hash when the mtime moved): a replaced, truncated or emptied output,
        or one another run left half-way, makes the stage run again."""
        p = self.prev_stages.get(stage, {})
        ok = stage not in self.opts.force and p.get("fingerprint") == fp and bool(p.get("finished"))
        if ok:
            recs = p.get("outputs") or {}
            for o in outputs:
                if not record_matches(o, recs.get(self._rel(o))):
                    self.log(f"[{stage}] {o} is not the file this stage wrote "
                             f"({'missing' if not Path(o).exists() else 'replaced, truncated or emptied since'}): "
                             f"running the stage again")
                    ok = False
                    break
        if not ok:
            self.require_writable(stage)
        return ok

    def require_writable(self, stage: str) -> None:
        if self.readonly:
            raise OutputError(f"{self.work}: the work folder is read-only but the {stage} stage has to run "
                              f"(not finished, options or inputs changed); use a writable work_dir=PATH")

    def done(self, stage: str, fp: str, seconds: float, cached: bool, outputs: Sequence[Path] = (), **extra) -> None:
        prev = self.prev_stages.get(stage, {})
        rec = {"fingerprint": fp, "seconds": prev.get("seconds", seconds) if cached else seconds, "cached": cached,
               "finished": True, **({k: v for k, v in prev.items() if k not in ("fingerprint", "seconds", "cached",
                                                                                  "finished")} if cached else {}),
               **extra}
        if not cached:
            rec["outputs"] = {self._rel(o): file_record(o) for o in outputs if Path(o).is_file()}
        if cached:
            rec["wall_seconds"] = seconds
        self.stages[stage] = rec
        self.save()

    def save(self, **extra) -> None:
        if self.readonly:
            return

        versions = {"murre": murre.__version__, "python": sys.version.split()[0]}
        for mod in ("numpy", "open3d", "pycolmap", "torch"):
            m = sys.modules.get(mod)
            if m is not None:
                versions[mod] = getattr(m, "__version__", "?")
        stages = {**self.prev_stages, **self.stages}
        doc = {"version": STATE_VERSION, "scene": str(self.scene_dir), "work_dir": str(self.work),
               "config": {**asdict(self.opts)}, "versions": versions, "stages": stages, **extra}
        _atomic_json(self.state_path, doc)
        self.prev_stages = stages


BASELINE_NOTE = ("BASELINE DEPTH: no model.checkpoint given, so this is the KNN-densified SfM depth "
                 "(no learned model). Pass model.checkpoint=PATH to run Murre.")


def reconstruct(scene_dir: Path | str | None = None, cfg=None, *, overrides: Sequence[str] = (),
                log: Callable[[str], None] = print) -> ReconstructionResult:
    """Reconstruct ``scene_dir`` (or ``cfg.scene``) with config ``cfg`` (DictConfig / mapping /
    :class:`RunOptions`; default: ``configs/reconstruct.yaml`` composed with ``overrides``).

    Raises :class:`murre.scene.SceneError` (one-line message naming the file) on bad input.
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

    # launched: the ranks meet twice (rank 0's depth job after SfM, all views written); an error on any rank
    # reaches the others there (murre.depth.distributed.ViewGroup.guard)
    group = view_group(opts.depth.barrier_timeout_s, steps=2)
    if group is not None and not group.is_main:
        return follow_depth_job(group, log)  # type: ignore[return-value]
    if group is not None:
        with group.guard():
            return _reconstruct_main(scene, opts, group, log)
    return _reconstruct_main(scene, opts, None, log)


def _reconstruct_main(scene: Path, opts: RunOptions, group, log) -> ReconstructionResult:
    """Rank 0 of a launched run, or the only process: lock, log, every stage."""
    run = _Run(scene, opts, log)
    run.group = group
    try:
        if run.work.is_dir() and not is_writable_dir(run.work):
            run.readonly = True  # a finished run still gives its summary
            run.log(f"[reconstruct] {run.work} is read-only: finished stages are reused and nothing is written "
                    f"(no lock, log or run.json)")
            return _reconstruct(run)
        ensure_dir(run.work)
        lock = _Lock(run.work)
        lock.acquire()
        try:
            try:
                run.log_file = open(run.work / "reconstruct.log", "a", encoding="utf-8")
            except OSError as e:
                raise OutputError(os_error_message(e, run.work / "reconstruct.log")) from None
            run.log(f"==== murre reconstruct {time.strftime('%Y-%m-%d %H:%M:%S')}: {scene} -> {run.work}")
            n = _cleanup_leftovers(run.work)
            if n:
                run.log(f"[reconstruct] removed {n} temporary file(s) left by an interrupted run")
            return _reconstruct(run)
        finally:
            if run.log_file is not None:
                try:
                    run.log_file.close()
                except OSError:
                    pass
            lock.release()
    except OSError as e:  # disk full, read-only, permissions: one line naming the path and the cause
        if e.errno in OUTPUT_ERRNOS and not isinstance(e, FileNotFoundError):
            raise OutputError(os_error_message(e)) from None
        raise


def _reconstruct(run: _Run) -> ReconstructionResult:
    opts, work, log = run.opts, run.work, run.log
    source = _resolve_source(opts)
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

    # 1-2. SfM + sparse depth
    t0 = time.perf_counter()
    scene = load_scene(run.scene_dir, work, log=log)
    if run.readonly and not (work / "sfm" / "summary.json").is_file():
        run.require_writable("sfm")
    sfm = run_sfm(scene, opts.sfm, work_dir=work, force="sfm" in opts.force, log=log)
    rec = sfm.reconstruction
    views = views_from_reconstruction(rec)
    if not views:
        raise SceneError(f"{run.scene_dir}: SfM registered no view")
    model_files = sorted((work / "sfm" / "model").glob("*"))
    sfm_fp = _hash([json.loads((work / "sfm" / "state.json").read_text()).get("stages"),
                    [(p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in model_files]])
    sfm_cached = all(v.get("cached") for v in sfm.summary.get("stages", {}).values())
    run.done("sfm", sfm_fp, time.perf_counter() - t0, sfm_cached,
             registered=len(views), total=len(scene.image_names))
    unregistered = sorted(set(scene.image_names) - {v.name for v in views})
    if unregistered:
        log(f"warning: {len(unregistered)} image(s) not registered by SfM (no depth, not fused), e.g. {unregistered[0]!r}")

    # 3-4. depth (+ alignment)
    depth_fp, empty = _depth_stage(run, source, views, sfm.image_dir, sfm_fp)

    # 5. fusion
    t0 = time.perf_counter()
    depth_stats = [(v.name, depth_files(work, v.name).depth.stat().st_mtime_ns, depth_files(work, v.name).depth.stat().st_size)
                   for v in views]
    fus_fp = _hash([depth_fp, depth_stats, asdict(opts.fusion)])
    mesh_path, points_path = work / "mesh.ply", work / "points.ply"
    want = [p for p, on in ((mesh_path, opts.fusion.method in ("both", "tsdf")),
                            (points_path, opts.fusion.method in ("both", "points"))) if on]
    fusion_stats = run.prev_stages.get("fusion", {}).get("stats", {})
    if run.fresh("fusion", fus_fp, *want):
        run.done("fusion", fus_fp, time.perf_counter() - t0, True)
    else:
        fusion_stats = fuse_work_dir(work, opts.fusion, log, bool(opts.progress))
        for p in (mesh_path, points_path):
            if p not in want and p.exists():
                p.unlink()
        run.done("fusion", fus_fp, time.perf_counter() - t0, False, outputs=want, stats=fusion_stats)

    # 6. evaluation
    t0 = time.perf_counter()
    gt = find_ground_truth(run.scene_dir, opts.evaluation)
    metrics = None

    def where(p):  # relative to the scene when inside it: a moved scene folder keeps its cache
        try:
            return Path(p).resolve().relative_to(run.scene_dir.resolve()).as_posix()
        except ValueError:
            return str(p)

    def stats(p: Path) -> list:  # a GT file, or every file of a GT folder: an edited one is evaluated again
        files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
        return [(where(q), q.stat().st_size, q.stat().st_mtime_ns) for q in files]

    gt_stats = [stats(p) for p in (gt.mesh, gt.cameras, gt.depth_dir) if p is not None]
    eval_fp = _hash([fus_fp, asdict(opts.evaluation), gt_stats])
    metrics_path = work / "metrics.json"
    if not (opts.evaluation.enabled and gt.any):
        if metrics_path.exists() and not run.readonly:
            metrics_path.unlink()
        run.done("evaluation", eval_fp, time.perf_counter() - t0, False, skipped="no ground truth" if not gt.any else "disabled")
    elif run.fresh("evaluation", eval_fp, metrics_path):
        metrics = _read_json(metrics_path)
        run.done("evaluation", eval_fp, time.perf_counter() - t0, True)
    else:
        log("[evaluation] comparing with the scene's ground truth")
        metrics = evaluate_reconstruction(run.scene_dir, work, opts.evaluation,
                                          mesh_path if mesh_path in want else None,
                                          points_path if points_path in want else None, log=log)
        if metrics is not None:
            write_metrics(metrics_path, metrics)
        run.done("evaluation", eval_fp, time.perf_counter() - t0, False, outputs=[metrics_path])

    # 7. report
    report_path = work / "report.html" if opts.report.enabled else None
    t0 = time.perf_counter()
    if opts.report.enabled:
        rep_fp = _hash([eval_fp, asdict(opts.report), {k: v.get("fingerprint") for k, v in run.stages.items()}])
        if run.fresh("report", rep_fp, report_path):
            run.done("report", rep_fp, time.perf_counter() - t0, True)
        else:

            stage_times = {k: v for k, v in run.stages.items()}
            sim = similarity_to_gt(views, str(sfm.summary.get("mode", "")).startswith("triangulation"), gt) if gt.any else None
            write_report(report_path, work_dir=work, scene_dir=run.scene_dir,
                         title=f"murre reconstruction: {run.scene_dir.name}",
                         source_note=BASELINE_NOTE if source == "baseline" else
                         f"Depth: Murre ({opts.model.checkpoint})", is_baseline=source == "baseline",
                         sfm_summary=sfm.summary, stages=stage_times, metrics=metrics,
                         fusion_stats=fusion_stats, views=views, gt=gt if gt.any else None,
                         gt_scale=sim.scale if sim is not None else None,
                         gt_depth_scale=opts.evaluation.gt_depth_scale, options=opts.report, log=log,
                         progress=bool(opts.progress))
            run.done("report", rep_fp, time.perf_counter() - t0, False, outputs=[report_path])

    summary = {"scene": str(run.scene_dir), "work_dir": str(work), "depth_source": source,
               "registered": len(views), "images": len(scene.image_names), "unregistered": unregistered,
               "empty_views": empty, "sfm": sfm.summary.get("reconstruction", {}), "sfm_mode": sfm.summary.get("mode"),
               "fusion": fusion_stats, "total_seconds": time.perf_counter() - t_total}
    run.save(summary=summary)
    result = ReconstructionResult(run.scene_dir, work, mesh_path if mesh_path.exists() else None,
                                  points_path if points_path.exists() else None, report_path, metrics, source,
                                  dict(run.stages), summary)
    for line in format_run_summary(result).splitlines():
        log(line)
    return result


def fuse_work_dir(work_dir: Path | str, options: FusionOptions | None = None, log: Callable[[str], None] = print,
                  progress: bool = True) -> dict:
    """Fuse the depth maps of a work folder into ``mesh.ply`` / ``points.ply`` there; returns the stats.

    The views are the SfM model's registered views with a finished depth map, in the SfM frame.  Depth
    maps larger than ``options.max_resolution`` are read downscaled; the fused points are voxel-downsampled
    to the TSDF voxel unless ``points.keep_all``."""

    work = Path(work_dir)
    fo = options or FusionOptions()
    try:
        fo.validate()
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None
    fviews = fusion_views(work, log=log, max_resolution=fo.max_resolution)
    big = [v for v in fviews if v.capped_size() is not None]
    if big:
        v = big[0]
        log(f"[fusion] {len(big)} depth map(s) larger than fusion.max_resolution={fo.max_resolution} px are read "
            f"downscaled, e.g. {v.name!r} {v.depth_size[0]}x{v.depth_size[1]} -> "
            f"{'x'.join(map(str, v.capped_size()))} (fusion.max_resolution=0 keeps the full size)")
    bounds = scene_bounds(sfm_points(work))
    stats = {}
    if fo.method in ("both", "tsdf"):
        mesh = fuse_tsdf(fviews, bounds, fo.tsdf, log=log, progress=progress)
        mesh.write(work / "mesh.ply")
        stats["tsdf"] = mesh.stats
    if fo.method in ("both", "points"):
        k = fo.points.num_neighbors
        nb = neighbors_by_distance(fviews, k)
        if fo.neighbors == "shared_points":
            ids = {}
            for v in fviews:
                p = sparse_path(work, v.name)
                vp = load_view_points(p) if p.is_file() else None
                ids[v.name] = vp.point3D_id if vp is not None and vp.point3D_id is not None else np.zeros(0, np.int64)
            shared = neighbors_from_point_ids(ids, k)
            nb = {n: (shared.get(n) or nb[n]) for n in nb}
        voxel = None
        if not fo.points.keep_all:
            voxel = fo.points.voxel_size or resolve_geometry(fviews, bounds, fo.tsdf).voxel_size
        res = fuse_points(fviews, work / "points.ply", fo.points, neighbors=nb, scene_diagonal=bounds.diagonal,
                          log=log, progress=progress, voxel_size=voxel)
        stats["points"] = res.stats
    return stats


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
