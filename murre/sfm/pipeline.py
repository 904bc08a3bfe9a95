"""The SfM stage of a scene: features -> matching -> triangulation or mapping -> undistortion -> sparse depth.

Everything lives in ``WORK/sfm`` (``WORK`` defaults to ``SCENE/murre``):

``database.db``          COLMAP database (features, matches, two-view geometries)
``reconstruction/``      the triangulated (known poses) or mapped (largest) model, original camera models
``undistorted/``         pinhole images + model, only when a camera has distortion
``model/``               the final pinhole model every later stage reads
``state.json``           the stage records (:mod:`murre.core.stages`): a stage whose inputs, options and
                         recorded outputs are unchanged is reused, otherwise one line says why it runs
                         again, and so do the stages after it
``summary.json``         registered/total images, points, mean track length, mean reprojection error, timings

and the per-view sparse points in ``WORK/sparse/<name>.npz`` (see :mod:`murre.depth.sparse`), recorded like
every other output.  :func:`run_sfm` holds the work folder's lock (:mod:`murre.core.lock`) while it writes.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from murre.core.atomic import apply_default_mode, atomic_json, check_free_space, ensure_dir, is_writable_dir, read_json
from murre.core.errors import SfmError
from murre.core.fingerprint import fingerprint as _hash
from murre.core.lock import work_lock
from murre.core.stages import StageRecords
from murre.depth.sparse import all_view_points, save_view_points, sparse_path
from murre.scene import Scene, SceneError, load_scene, read_model, write_model
from murre.scene.images import verify_image
from murre.sfm.dense import FINE_GRID_CELLS, DenseOptions, auto_grid_rule, auto_grid_step
from murre.sfm.detector_free import match_detector_free
from murre.sfm.features import CAMERA_MODES, extract_features, resolve_sift_settings, seed_database_from_model
from murre.sfm.learned import LearnedMatcherError, LoftrOptions, check_loftr, find_weights
from murre.sfm.matching import DETECTOR_FREE_MATCHERS, MATCHERS, match_features, resolve_matcher
from murre.sfm.reconstruction import MAPPERS, auto_angle_rule, map_unknown, triangulate_known

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
CACHE_VERSION = 3  # bump when a stage changes what it computes, so old caches are not reused
STAGES = ("features", "matching", "reconstruction", "undistortion", "sparse")
VERIFICATIONS = ("auto", "ransac", "known_poses")


#: COLMAP's camera models (pycolmap.CameraModelId, tests/test_config_schema.py compares): sfm.camera_model
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL", "RADIAL_FISHEYE",
                 "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV", "FOV", "THIN_PRISM_FISHEYE", "RAD_TAN_THIN_PRISM_FISHEYE",
                 "SIMPLE_DIVISION", "DIVISION", "SIMPLE_FISHEYE", "FISHEYE", "EUCM", "EQUIRECTANGULAR")


@dataclass
class SfmOptions:
    # auto | exhaustive | sequential | spatial (SIFT) | dense | loftr (detector-free, known cameras only)
    matcher: str = "auto"
    mapper: str = "incremental"  # incremental | global (unknown poses only)
    camera_model: str = "SIMPLE_RADIAL"  # for images without known cameras
    camera_mode: str = "auto"  # auto | single | per_folder | per_image
    # SIFT settings; "auto" sizes them to the image count: known poses and <= 5 images get 32768 features,
    # affine shape + domain-size pooling and a ratio test of 0.9, everything else 8192, plain SIFT, 0.8
    max_num_features: int | str = "auto"
    affine_shape: bool | str = "auto"
    max_ratio: float | str = "auto"  # Lowe's ratio test
    max_image_size: int = 3200
    sequential_overlap: int = 10
    spatial_max_neighbors: int = 20  # spatial matcher: nearest cameras by position prior (known poses)
    min_num_matches: int = 15  # verified matches for a pair to count (COLMAP default 15)
    abs_pose_min_num_inliers: int = 15  # to register an image (COLMAP: 30; 15 registers weakly textured views)
    use_known_poses: bool = True  # triangulate from sparse/ when the scene has it
    # SIFT with RANSAC verification: re-match along the verified two-view geometry (COLMAP guided matching);
    # off: measured, it adds outliers along the epipolar lines (fountain p90 6.4 -> 8.1 %) at 7x the matching time
    guided_matching: bool = False
    max_epipolar_error: float = 4.0  # SIFT: two-view verification inlier threshold (px; COLMAP default 4)
    verification: str = "auto"  # SIFT: ransac | known_poses (epipolar check against the known cameras) | auto
    two_view_tracks: bool = True  # known poses: keep points seen by two images only (COLMAP drops them)
    # known poses: degrees, or auto: a fifth of the scene's median triangulation angle, clipped to [1.5, 5]
    # (murre.sfm.reconstruction.auto_min_angle; what fixed values cost per scene: docs/measurements/sfm.md)
    min_triangulation_angle: float | str = "auto"
    undistort: bool = True
    seed: int = 0
    num_threads: int = -1
    dense: DenseOptions = field(default_factory=DenseOptions)  # matcher=dense (pairs also for loftr)
    loftr: LoftrOptions = field(default_factory=LoftrOptions)  # matcher=loftr

    def validate(self) -> None:
        for name, lo in (("max_image_size", 16), ("sequential_overlap", 1),
                         ("spatial_max_neighbors", 1), ("min_num_matches", 1), ("abs_pose_min_num_inliers", 1),
                         ("seed", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"sfm.{name} must be an integer >= {lo}, got {v!r}")
        if isinstance(self.num_threads, bool) or not isinstance(self.num_threads, int) or not (
                self.num_threads == -1 or self.num_threads >= 1):
            raise ValueError(f"sfm.num_threads must be -1 (all cores) or an integer >= 1, got {self.num_threads!r}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"sfm.matcher must be one of {MATCHERS}, got {self.matcher!r}")
        if not (self.max_num_features == "auto" or (isinstance(self.max_num_features, int)
                                                    and not isinstance(self.max_num_features, bool)
                                                    and self.max_num_features > 0)):
            raise ValueError(f"sfm.max_num_features must be a positive integer or 'auto', got "
                             f"{self.max_num_features!r}")
        if self.verification not in VERIFICATIONS:
            raise ValueError(f"sfm.verification must be one of {VERIFICATIONS}, got {self.verification!r}")
        if not (self.affine_shape == "auto" or isinstance(self.affine_shape, bool)):
            raise ValueError(f"sfm.affine_shape must be true, false or 'auto', got {self.affine_shape!r}")
        if not (self.max_ratio == "auto" or (isinstance(self.max_ratio, (int, float))
                                             and not isinstance(self.max_ratio, bool) and 0 < self.max_ratio <= 1)):
            raise ValueError(f"sfm.max_ratio must be in (0, 1] or 'auto', got {self.max_ratio!r}")
        a = self.min_triangulation_angle
        if a != "auto" and (isinstance(a, bool) or not isinstance(a, (int, float)) or not 0 <= a < 90):
            raise ValueError(f"sfm.min_triangulation_angle must be in [0, 90) degrees or 'auto', got {a!r}")
        self.dense.validate()
        self.loftr.validate()
        if self.mapper not in MAPPERS:
            raise ValueError(f"sfm.mapper must be one of {MAPPERS}, got {self.mapper!r}")
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(f"sfm.camera_model must be a COLMAP camera model ({', '.join(CAMERA_MODELS)}), got "
                             f"{self.camera_model!r}")
        if self.camera_mode not in CAMERA_MODES:
            raise ValueError(f"sfm.camera_mode must be one of {CAMERA_MODES}, got {self.camera_mode!r}")


@dataclass
class SfmResult:
    work_dir: Path
    model_dir: Path  # final pinhole model
    image_dir: Path  # the images matching that model (undistorted when needed)
    summary: dict = field(default_factory=dict)
    fingerprint: str = ""  # what later stages key on (sfm_fingerprint)
    _rec: object = None

    @property
    def reconstruction(self):
        if self._rec is None:
            self._rec = read_model(self.model_dir)
        return self._rec


#: the COLMAP database's size and peak, measured on synthetic scenes (docs/measurements/sfm_disk.md): each
#: SIFT keypoint takes 159-170 B in the database (24 B keypoint, 128 B descriptor, SQLite's pages), SIFT
#: finds one keypoint per 38-40 pixels of textured image, and while COLMAP writes, the database and its
#: write-ahead log (``database.db-wal``) together reach 3.2x the final database
DB_BYTES_PER_FEATURE = 170
PIXELS_PER_FEATURE = 32  # (measured 38-40: the bound keeps a margin)
WAL_PEAK_FACTOR = 3.3


def sfm_space_needs(image_stats: dict[str, list], options: "SfmOptions", matcher: str, undistort: bool,
                    num_features: int | None) -> dict[str, int]:
    """Bytes each SfM stage may need on the work folder's disk, so that a full disk is a one-line error before
    COLMAP starts: COLMAP aborts the process when SQLite finds the disk full (a native stack dump) instead of
    raising.

    * features: every image's keypoints (SIFT: at most ``num_features``, the resolved ``max_num_features``,
      and one per :data:`PIXELS_PER_FEATURE` pixels of the image as SIFT sees it, at most ``max_image_size``
      on the long side; ``num_features=None`` for a detector-free matcher: its keypoint grid, the automatic
      one at its fine step) at
      :data:`DB_BYTES_PER_FEATURE`, times :data:`WAL_PEAK_FACTOR` for the write-ahead log;
    * matching: the matched pairs' matches and inlier matches (a quarter of the features, 8 bytes each,
      twice), times the same factor;
    * reconstruction and undistortion: the models (32 bytes per keypoint, written beside the old one), and
      when a camera may be distorted the undistorted images (written in the input format: 1.2 x the inputs);
    * sparse: the per-view points (40 bytes per keypoint at most)."""

    def grid(w: int, h: int) -> int:  # the automatic grid at its finest (where the probe refines it)
        step = auto_grid_step(w, h, options.dense.grid_step, FINE_GRID_CELLS)
        return (w // step + 1) * (h // step + 1)

    def sift(w: int, h: int) -> int:
        scale = min(1.0, options.max_image_size / max(w, h, 1))
        return min(int(num_features), max(64, int(w * h * scale * scale) // PIXELS_PER_FEATURE))

    feats = [sift(w, h) if num_features is not None else grid(w, h) for w, h, *_ in image_stats.values()]
    n, total = len(feats), sum(feats)
    pairs = {"exhaustive": n * (n - 1) // 2, "sequential": n * options.sequential_overlap,
             "spatial": n * options.spatial_max_neighbors}.get(matcher, n * (n - 1) // 2)
    per_pair = 2 * 8 * (min(feats) // 4 if feats else 0)
    model = 2 * 32 * total
    return {"features": int(WAL_PEAK_FACTOR * total * DB_BYTES_PER_FEATURE),
            "matching": int(WAL_PEAK_FACTOR * pairs * per_pair),
            "reconstruction": model,
            "undistortion": model + (int(1.2 * sum(st[3] for st in image_stats.values())) if undistort else 0),
            "sparse": 40 * total}


def check_images(image_dir: Path, names: list[str], known: dict | None = None) -> dict[str, tuple[int, int]]:
    """Decode every image once; returns name -> (width, height). Raises SceneError naming a bad file.

    ``known`` maps name -> [width, height, mtime_ns, bytes] from an earlier run: unchanged files are not
    decoded again.
    """
    import cv2

    sizes = {}
    for n in names:
        p = image_dir / n
        st = p.stat()
        prev = (known or {}).get(n)
        if prev is not None and prev[2:] == [st.st_mtime_ns, st.st_size]:
            sizes[n] = (int(prev[0]), int(prev[1]))
            continue
        if st.st_size == 0:
            raise SceneError(f"{p}: image file is empty (0 bytes)")
        try:
            verify_image(p)  # unreadable files, truncated JPEGs (which OpenCV decodes with a grey tail)
        except ValueError as e:
            raise SceneError(str(e)) from None
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        if img is None or img.size == 0:
            raise SceneError(f"{p}: cannot decode image (corrupt or unsupported format)")
        sizes[n] = (int(img.shape[1]), int(img.shape[0]))
    return sizes


def _known_model_fingerprint(rec) -> dict:
    cams = {int(k): [c.model.name, c.width, c.height, list(np.round(c.params, 8))] for k, c in rec.cameras.items()}
    poses = {im.name: np.round(im.cam_from_world().matrix(), 9).tolist() for im in rec.images.values()}
    return {"cameras": cams, "poses": _hash(poses)}


def _reconstruction_summary(rec, total_images: int) -> dict:
    return {
        "registered_images": int(rec.num_reg_images()),
        "total_images": int(total_images),
        "points": int(rec.num_points3D()),
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "mean_observations_per_image": float(rec.compute_mean_observations_per_reg_image()),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "cameras": int(rec.num_cameras()),
    }


def format_summary(summary: dict) -> str:
    r = summary["reconstruction"]
    lines = [
        f"SfM ({summary['mode']}): {r['registered_images']}/{r['total_images']} images registered, "
        f"{r['points']} points, mean track length {r['mean_track_length']:.2f}, "
        f"mean reprojection error {r['mean_reprojection_error']:.3f} px, "
        f"{r['mean_observations_per_image']:.0f} observations per image ({summary.get('matcher', '?')} matcher)",
        "  time per stage: " + ", ".join(
            f"{k} {v['seconds']:.1f}s{' (cached)' if v.get('cached') else ''}" for k, v in summary["stages"].items())
        + (f" ({summary['seconds_per_view']:.2f} s per view)" if "seconds_per_view" in summary else ""),
    ]
    if summary.get("undistorted"):
        lines.append("  cameras with distortion were undistorted to pinhole images")
    return "\n".join(lines)


def run_sfm(
    scene: Scene | Path | str,
    options: SfmOptions | None = None,
    work_dir: Path | str | None = None,
    force: bool = False,
    log: Callable[[str], None] = print,
) -> SfmResult:
    """Run (or reuse) the SfM stage of a scene and write the per-view sparse points.

    Holds the work folder's lock (:mod:`murre.core.lock`) while it runs, unless the folder is read-only (then
    only finished stages can be reused)."""

    options = options or SfmOptions()
    options.validate()
    if not isinstance(scene, Scene):
        scene = load_scene(scene, work_dir, log=log)
    elif work_dir is not None:
        scene.work_dir = Path(work_dir)
    work = Path(scene.work_dir)
    if work.is_dir() and not is_writable_dir(work):
        return _run_sfm(scene, options, work, force, log)
    with work_lock(work):
        return _run_sfm(scene, options, work, force, log)


def _run_sfm(scene: Scene, options: SfmOptions, work: Path, force: bool, log: Callable[[str], None]) -> SfmResult:
    sfm = ensure_dir(work / "sfm")
    image_dir = scene.image_dir
    names = scene.image_names

    known = scene.known_reconstruction() if (options.use_known_poses and scene.has_known_poses) else None
    if known is not None:
        model_names = {im.name for im in known.images.values()}
        missing = sorted(model_names - set(names))
        if missing:
            raise SceneError(f"{scene.known_model_dir}: image {missing[0]!r} of the model is not in {image_dir}")
        extra = sorted(set(names) - model_names)
        if extra:
            log(f"warning: {len(extra)} image(s) not in the known model are ignored (e.g. {extra[0]!r})")
        names = sorted(model_names)
    if len(names) < 2:
        raise SfmError(f"{image_dir}: SfM needs at least 2 images, found {len(names)}")
    detector_free = options.matcher in DETECTOR_FREE_MATCHERS
    if detector_free and known is None:
        why = "use_known_poses is off" if scene.has_known_poses else f"{scene.root} has no sparse/0 model"
        raise SfmError(f"{scene.root}: sfm.matcher={options.matcher} needs known cameras ({why}); use a SIFT "
                       f"matcher (auto, exhaustive, sequential) to estimate the poses")
    if options.matcher == "loftr":
        check_loftr(options.loftr)  # weights and kornia, before any work
    records = StageRecords(sfm / "state.json", work, log=log, force=STAGES if force else (), chained=True,
                           readonly=not is_writable_dir(sfm), prefix="sfm", legacy_outputs=True)
    prev_images = None if force else records.previous.get("images")
    sizes = check_images(image_dir, names, prev_images if isinstance(prev_images, dict) else None)
    image_stats = {n: [*sizes[n], (image_dir / n).stat().st_mtime_ns, (image_dir / n).stat().st_size] for n in names}
    records.header = {"images": image_stats}
    if known is not None:
        for im in known.images.values():
            cam = known.cameras[im.camera_id]
            if sizes[im.name] != (cam.width, cam.height):
                raise SceneError(f"{image_dir / im.name}: image is {sizes[im.name][0]}x{sizes[im.name][1]} but its "
                                 f"known camera is {cam.width}x{cam.height}")

    timings: dict[str, dict] = {}
    fp: dict[str, str] = {}
    o = asdict(options)
    num_features, affine, ratio = resolve_sift_settings(options.max_num_features, options.affine_shape,
                                                        options.max_ratio, len(names), known is not None)
    sift = None if detector_free else {
        **{k: o[k] for k in ("camera_model", "camera_mode", "max_image_size")},
        "max_num_features": num_features, "affine_shape": affine}
    fp["features"] = _hash({"v": CACHE_VERSION, "names": names, "images": image_stats,
                            "known": _known_model_fingerprint(known) if known is not None else None, "opts": sift})
    matcher = resolve_matcher(options.matcher, len(names))
    verification = options.verification
    if verification == "auto":
        verification = "known_poses" if known is not None else "ransac"
    if verification == "known_poses" and known is None:
        raise SfmError(f"{scene.root}: sfm.verification=known_poses needs known cameras (sparse/0)")
    if matcher == "dense":  # the automatic grid's rule is part of it (a changed rule matches again)
        match_opts = {**o["dense"], **({"auto_grid": auto_grid_rule()} if options.dense.grid_step == 0 else {})}
    elif matcher == "loftr":
        match_opts = {"dense": o["dense"], "loftr": {**o["loftr"], "weights": _weights_fingerprint(options.loftr)}}
    else:
        match_opts = [options.sequential_overlap, options.spatial_max_neighbors, options.guided_matching,
                      options.max_epipolar_error, ratio, verification]
    fp["matching"] = _hash([fp["features"], matcher, match_opts])
    fp["reconstruction"] = _hash([fp["matching"], options.mapper if known is None else "triangulate", options.seed,
                                  options.min_num_matches, options.abs_pose_min_num_inliers,
                                  [options.two_view_tracks, options.min_triangulation_angle,
                                   *(auto_angle_rule()  # the rule of "auto" is part of it
                                     if options.min_triangulation_angle == "auto" else [])]
                                  if known is not None else None])
    fp["undistortion"] = _hash([fp["reconstruction"], options.undistort])
    fp["sparse"] = _hash([fp["undistortion"], 1])

    may_undistort = options.undistort and (
        any(c.model.name not in PINHOLE_MODELS for c in known.cameras.values()) if known is not None
        else options.camera_model not in PINHOLE_MODELS)
    needs = sfm_space_needs(image_stats, options, matcher, may_undistort, None if detector_free else num_features)

    def fresh(stage: str, outputs: list[Path]) -> bool:
        if records.fresh(stage, fp[stage], outputs):
            rec = records.records[stage]
            timings[stage] = {"seconds": rec.get("seconds", 0.0), "cached": True,
                              **({"stats": rec["stats"]} if "stats" in rec else {})}
            return True
        if len(records.ran) == 1:  # the first stage to run: the space of every stage from here on
            later = STAGES[STAGES.index(stage):]
            check_free_space(work, sum(needs[s] for s in later),
                             f"SfM's {', '.join(later)} stage(s) (the COLMAP database with its write-ahead log, "
                             f"the models and the sparse points)")
        return False

    def running(stage: str, *outputs: Path):
        return records.running(stage, list(outputs), need_bytes=needs[stage])

    def done(stage: str, t0: float, outputs: list[Path], stats: dict | None = None) -> None:
        seconds = time.perf_counter() - t0
        records.done(stage, fp[stage], seconds, outputs=outputs, **({"stats": stats} if stats else {}))
        timings[stage] = {"seconds": seconds, **({"stats": stats} if stats else {})}

    db = sfm / "database.db"
    # 1. features
    if not fresh("features", [db]):
        t0 = time.perf_counter()
        with running("features", db):
            for p in (db, Path(str(db) + "-wal"), Path(str(db) + "-shm")):
                if p.exists():
                    p.unlink()
            if known is not None:
                seed_database_from_model(db, known)
            if detector_free:
                log(f"[sfm] {len(names)} known cameras in the database (the {matcher} matcher makes its own "
                    f"keypoints)")
            else:
                log(f"[sfm] extracting SIFT features from {len(names)} images ({num_features} per image"
                    f"{', affine shape' if affine else ''})")
                extract_features(db, image_dir, names, sizes, camera_model=options.camera_model,
                                 camera_mode=options.camera_mode, max_num_features=num_features,
                                 max_image_size=options.max_image_size, num_threads=options.num_threads,
                                 affine_shape=affine)
                _check_database(db, names, image_dir)
        done("features", t0, [db])

    # 2. matching
    probe = None  # the dense grid probe's triangulation of this database, when this run matched it
    if not fresh("matching", [db]):
        t0 = time.perf_counter()
        stats = None
        with running("matching", db):
            _clear_matches(db)
            if detector_free:
                stats, probe = match_detector_free(known, image_dir, db, matcher, options.dense, options.loftr,
                                                   num_threads=options.num_threads, log=log)
                if stats["verified_matches"] == 0:
                    raise SfmError(f"{image_dir}: sfm.matcher={matcher} found no correspondence consistent with "
                                   f"the known poses in {stats['pairs']} view pairs")
            else:
                log(f"[sfm] matching features ({matcher}, ratio {ratio:g}"
                    f"{', guided' if options.guided_matching else ''}, "
                    f"{'verified against the known poses' if verification == 'known_poses' else 'RANSAC verification'})")
                if matcher == "spatial" and known is None:
                    raise SfmError(f"{scene.root}: the spatial matcher needs known camera positions (sparse/0)")
                match_features(db, matcher, num_threads=options.num_threads,
                               sequential_overlap=options.sequential_overlap,
                               spatial_max_neighbors=options.spatial_max_neighbors, spatial_max_distance=1e12,
                               guided_matching=options.guided_matching, max_error=options.max_epipolar_error,
                               max_ratio=ratio, known_rec=known if verification == "known_poses" else None)
        done("matching", t0, [db], stats)

    # 3. triangulation / mapping
    raw_dir = sfm / "reconstruction"
    if fresh("reconstruction", [raw_dir]):
        rec = read_model(raw_dir)
    else:
        t0 = time.perf_counter()
        rec_stats: dict = {}
        with running("reconstruction", raw_dir), tempfile.TemporaryDirectory(dir=sfm, prefix=".tmp_rec_") as tmp:
            if known is not None:
                reuse = probe is not None and probe.serves(options.two_view_tracks, options.min_triangulation_angle)
                log("[sfm] triangulating points from the known poses"
                    + (": the dense grid probe's triangulation (the same database and settings)" if reuse else ""))
                rec = triangulate_known(known, db, image_dir, tmp, two_view_tracks=options.two_view_tracks,
                                        min_angle_deg=options.min_triangulation_angle, stats=rec_stats,
                                        first_pass=probe)
            else:
                log(f"[sfm] {options.mapper} mapping")
                rec = map_unknown(db, image_dir, Path(tmp) / "models", options.mapper, options.seed,
                                  options.num_threads, min_num_matches=options.min_num_matches,
                                  abs_pose_min_num_inliers=options.abs_pose_min_num_inliers)
            if rec is None or rec.num_reg_images() < 2:
                raise SfmError(f"{image_dir}: SfM registered no model (not enough matches between the images)")
            if rec.num_points3D() == 0:
                raise SfmError(f"{image_dir}: SfM triangulated no 3D point (no verified matches between the images)")
            write_model(rec, raw_dir)
        if options.min_triangulation_angle == "auto" and "min_triangulation_angle" in rec_stats:
            log(f"[sfm] min_triangulation_angle=auto: {rec_stats['min_triangulation_angle']:.2f} deg for this scene "
                f"(median triangulation angle {rec_stats['median_triangulation_angle']:.2f} deg)")
        done("reconstruction", t0, [raw_dir], rec_stats or None)

    # 4. undistortion to pinhole
    model_dir = sfm / "model"
    needs_undistort = options.undistort and any(c.model.name not in PINHOLE_MODELS for c in rec.cameras.values())
    und_dir = sfm / "undistorted"
    final_image_dir = und_dir / "images" if needs_undistort else image_dir
    und_outputs = [model_dir, und_dir] if needs_undistort else [model_dir]
    if not fresh("undistortion", und_outputs):
        t0 = time.perf_counter()
        with running("undistortion", model_dir):
            if needs_undistort:
                log("[sfm] undistorting images to pinhole cameras")
                _undistort(raw_dir, image_dir, und_dir)
                write_model(read_model(und_dir / "sparse"), model_dir)
            else:
                if und_dir.exists():
                    shutil.rmtree(und_dir)
                write_model(rec, model_dir)
        done("undistortion", t0, und_outputs)

    result = SfmResult(work, model_dir, final_image_dir)
    final = result.reconstruction

    # 5. per-view sparse points
    sparse_dir = work / "sparse"
    if not fresh("sparse", [sparse_dir]):
        t0 = time.perf_counter()
        with running("sparse", sparse_dir):
            if sparse_dir.exists():
                shutil.rmtree(sparse_dir)
            for vp in all_view_points(final):
                save_view_points(vp, sparse_path(work, vp.name))
        done("sparse", t0, [sparse_dir])

    summary = {
        "mode": "triangulation from known poses" if known is not None else f"{options.mapper} mapping",
        "matcher": matcher,
        "seconds_per_view": sum(t["seconds"] for t in timings.values()) / len(names),
        "image_dir": os.path.relpath(final_image_dir, work),
        "undistorted": bool(needs_undistort),
        "reconstruction": _reconstruction_summary(final, len(scene.image_names)),
        "stages": timings,
        "options": o,
    }
    prev_summary = read_json(sfm / "summary.json")
    if records.ran or not isinstance(prev_summary, dict) or {k: v for k, v in prev_summary.items() if k != "stages"} != \
            json.loads(json.dumps({k: v for k, v in summary.items() if k != "stages"})):
        if not records.readonly:
            atomic_json(sfm / "summary.json", summary)  # (not rewritten by a fully cached run)
    result.summary = summary
    result.fingerprint = sfm_fingerprint(records.records, model_dir)
    log(format_summary(summary))
    return result


def sfm_fingerprint(stage_records: dict, model_dir: Path) -> str:
    """The fingerprint later stages key their results on: the SfM stages' records (fingerprint, seconds,
    stats: a stage that ran again has a new record) and the final model's files.  It is the value earlier
    versions computed from ``state.json``, so their finished depth maps stay valid."""
    legacy = {k: {f: r[f] for f in ("fingerprint", "seconds", "stats") if f in r} for k, r in stage_records.items()}
    files = [(p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(Path(model_dir).glob("*"))]
    return _hash([legacy, files])


def _weights_fingerprint(opts: LoftrOptions):
    """The LoFTR weight file with its size and mtime (a replaced file re-runs the matching)."""

    if not opts.weights:
        return None
    try:
        p = find_weights(opts.weights)
    except LearnedMatcherError:
        return str(opts.weights)  # the matching stage reports the problem
    st = p.stat()
    return [str(p.resolve()), st.st_size, st.st_mtime_ns]


def _check_database(db: Path, names: list[str], image_dir: Path) -> None:
    import pycolmap

    d = pycolmap.Database.open(str(db))
    try:
        have = {im.name: im.image_id for im in d.read_all_images()}
        for n in names:
            if n not in have or not d.exists_keypoints(have[n]):
                raise SceneError(f"{image_dir / n}: COLMAP could not read this image")
    finally:
        d.close()


def _clear_matches(db: Path) -> None:
    import pycolmap

    d = pycolmap.Database.open(str(db))
    try:
        d.clear_matches()
        d.clear_two_view_geometries()
    finally:
        d.close()


def _undistort(model_dir: Path, image_dir: Path, out_dir: Path) -> None:
    import pycolmap

    tmp = Path(tempfile.mkdtemp(prefix=".tmp_und_", dir=out_dir.parent))
    apply_default_mode(tmp, directory=True)  # mkdtemp makes it 0700
    try:
        pycolmap.undistort_images(str(tmp), str(model_dir), str(image_dir))
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def load_sfm(work_dir: Path | str) -> SfmResult:
    """The SfM result of a finished run (raises SfmError when there is none, or when its model or sparse
    points are no longer the files SfM recorded: edited, truncated or removed since)."""
    work = Path(work_dir)
    sfm = work / "sfm"
    summary = read_json(sfm / "summary.json")
    if not isinstance(summary, dict) or not (sfm / "model").is_dir():
        raise SfmError(f"{work}: no finished SfM run here (run scripts/run_sfm.py first)")
    records = StageRecords(sfm / "state.json", work, log=lambda s: None, readonly=True, legacy_outputs=True)
    und = sfm / "undistorted"
    for stage, outputs in (("undistortion", [sfm / "model", *([und] if und.is_dir() else [])]),
                           ("sparse", [work / "sparse"])):
        rec = records.records.get(stage) or {}
        why = records.reason(stage, rec.get("fingerprint", ""), outputs) if rec else None
        if why:
            raise SfmError(f"{work}: the SfM results changed since SfM wrote them ({why}); rerun SfM "
                           f"(scripts/run_sfm.py, or reconstruct.py recomputes it)")
    image_dir = (work / summary["image_dir"]).resolve()
    return SfmResult(work, sfm / "model", image_dir, summary, sfm_fingerprint(records.records, sfm / "model"))
