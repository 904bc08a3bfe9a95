"""Scene folders and views.

A scene folder is ``images/`` plus, optionally, a COLMAP model of known cameras in ``sparse/0`` or
``sparse/`` (binary or text, any COLMAP camera model), read with pycolmap.

Conventions used throughout murre
---------------------------------
* Poses are ``cam_from_world`` (world-to-camera) 3x4 matrices, OpenCV axes (x right, y down, z forward).
* Pixel coordinates follow COLMAP: the *corner* of the top-left pixel is (0, 0), so the centre of pixel
  (col i, row j) is (i + 0.5, j + 0.5).  Most source formats (OpenCV, Open3D, IDR/MonoSDF, 7-Scenes,
  Middlebury) put pixel centres at integers; importers convert with :func:`opencv_to_colmap_K`.
  With this convention a continuous coordinate scales exactly with an image resize: ``u' = u * W'/W``.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from murre.core.atomic import OutputError, atomic_dir
from murre.core.errors import SceneError
from murre.scene.colmap import check_model_files

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")


def opencv_to_colmap_K(K: np.ndarray) -> np.ndarray:
    """Shift a K whose pixel centres are at integers to COLMAP's half-pixel convention."""
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def colmap_to_opencv_K(K: np.ndarray) -> np.ndarray:
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def to_3x4(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape == (4, 4):
        return T[:3, :4].copy()
    if T.shape == (3, 4):
        return T.copy()
    raise ValueError(f"expected a 3x4 or 4x4 pose, got shape {T.shape}")


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Invert a rigid 3x4/4x4 transform; returns 3x4."""
    T = to_3x4(T)
    R, t = T[:, :3], T[:, 3]
    return np.concatenate([R.T, (-R.T @ t)[:, None]], axis=1)


@dataclass
class KnownView:
    """One image with a known camera, as importers and the synthetic generator produce them.

    ``K`` is in COLMAP's pixel convention (see module docstring).  ``camera_model``/``camera_params``
    default to PINHOLE from K; pass them for distorted models (params in COLMAP order).
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    cam_from_world: np.ndarray
    camera_model: str = "PINHOLE"
    camera_params: np.ndarray | None = None

    def params(self) -> np.ndarray:
        if self.camera_params is not None:
            return np.asarray(self.camera_params, dtype=np.float64)
        K = np.asarray(self.K, dtype=np.float64)
        if self.camera_model == "PINHOLE":
            return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        if self.camera_model == "SIMPLE_PINHOLE":
            return np.array([K[0, 0], K[0, 2], K[1, 2]])
        raise ValueError(f"camera_params required for camera model {self.camera_model}")


def reconstruction_from_views(views: Sequence[KnownView]):
    """Build a pycolmap Reconstruction (rigs/frames with poses, no points) from known views.

    Views with identical model, size and parameters share one camera; nothing assumes one camera.
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    cam_ids: dict[tuple, int] = {}
    for image_id, v in enumerate(views, start=1):
        params = v.params()
        key = (v.camera_model, int(v.width), int(v.height), tuple(np.round(params, 9)))
        if key not in cam_ids:
            cid = len(cam_ids) + 1
            cam = pycolmap.Camera(model=v.camera_model, width=int(v.width), height=int(v.height),
                                  params=params.tolist(), camera_id=cid)
            rec.add_camera_with_trivial_rig(cam)
            cam_ids[key] = cid
        T = to_3x4(v.cam_from_world)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(T[:, :3]), T[:, 3].copy())
        img = pycolmap.Image(name=v.name, camera_id=cam_ids[key], image_id=image_id)
        rec.add_image_with_trivial_frame(img, pose)
    return rec


def write_model(rec, model_dir: Path | str, text: bool = False) -> Path:
    """Write a reconstruction atomically (to a temporary sibling, then rename)."""
    model_dir = Path(model_dir)
    with atomic_dir(model_dir) as tmp:
        try:
            (rec.write_text if text else rec.write_binary)(str(tmp))
        except (RuntimeError, ValueError) as e:  # pycolmap reports I/O failures as generic errors
            raise OutputError(f"{model_dir}: cannot write the COLMAP model "
                              f"({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    return model_dir


def write_known_model(scene_dir: Path | str, views: Sequence[KnownView], text: bool = False) -> Path:
    """Write ``views`` as the scene's known-camera model at ``scene_dir/sparse/0``."""
    return write_model(reconstruction_from_views(views), Path(scene_dir) / "sparse" / "0", text=text)


def _is_model_dir(p: Path) -> bool:
    return any((p / f"cameras.{ext}").is_file() for ext in ("bin", "txt"))


def find_model_dir(scene_dir: Path | str) -> Path | None:
    """``sparse/0`` if it holds a model, else ``sparse/``, else None."""
    scene_dir = Path(scene_dir)
    for cand in (scene_dir / "sparse" / "0", scene_dir / "sparse"):
        if cand.is_dir() and _is_model_dir(cand):
            return cand
    return None


def validate_known_model(rec, model_dir: Path | str) -> None:
    """Known cameras must make sense before SfM uses them: positive sizes and focal lengths, finite
    parameters and poses, a principal point near the image; each problem names the camera or image."""
    model_dir = Path(model_dir)
    users: dict[int, list[str]] = {}
    for img in rec.images.values():
        users.setdefault(int(img.camera_id), []).append(img.name)
    for cid, cam in rec.cameras.items():
        names = sorted(users.get(int(cid), []))
        used = (f", used by {names[0]!r}" + (f" and {len(names) - 1} more" if len(names) > 1 else "")) if names else ""
        where = f"{model_dir}: camera {cid} ({cam.model.name} {cam.width}x{cam.height}{used})"
        if cam.width <= 0 or cam.height <= 0:
            raise SceneError(f"{where}: image size must be positive")
        params = np.asarray(cam.params, np.float64)
        if not np.isfinite(params).all():
            raise SceneError(f"{where}: parameters are not finite ({params.tolist()})")
        focal = [params[i] for i in cam.focal_length_idxs()]
        if any(f <= 0 for f in focal):
            raise SceneError(f"{where}: focal length must be positive, got {', '.join(f'{f:g}' for f in focal)}")
        pp = [params[i] for i in cam.principal_point_idxs()]
        if len(pp) == 2 and not (-cam.width <= pp[0] <= 2 * cam.width and -cam.height <= pp[1] <= 2 * cam.height):
            raise SceneError(f"{where}: principal point ({pp[0]:g}, {pp[1]:g}) is far outside the image")
    names: dict[str, int] = {}
    for iid, img in rec.images.items():
        if img.camera_id not in rec.cameras:
            raise SceneError(f"{model_dir}: image {img.name!r} (id {iid}) uses camera {img.camera_id}, which the "
                             f"model does not define")
        if img.name in names:
            raise SceneError(f"{model_dir}: image {img.name!r} appears twice (ids {names[img.name]} and {iid})")
        names[img.name] = iid
        if img.has_pose and not np.isfinite(np.asarray(img.cam_from_world().matrix())).all():
            raise SceneError(f"{model_dir}: image {img.name!r} (id {iid}) has a non-finite pose")


def read_model(model_dir: Path | str):
    import pycolmap

    model_dir = Path(model_dir)
    if not _is_model_dir(model_dir):
        raise SceneError(f"{model_dir}: no COLMAP model (cameras.bin or cameras.txt) found")
    check_model_files(model_dir)
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises generic errors on corrupt files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if "inserted" in msg:
            msg = f"duplicate camera, image or point id ({msg})"
        raise SceneError(f"{model_dir}: cannot read COLMAP model ({msg})") from None


class SkippedFilesWarning(UserWarning):
    """Entries of an image folder that were not used (symlink loops, dangling links); one per kind."""


def scan_images(image_dir: Path | str) -> tuple[list[str], dict[str, list[str]]]:
    """(relative image names, posix and sorted; what was skipped) under ``image_dir``, recursively.

    Symlinked folders are followed, except a link to a folder that holds the link (``ln -s .. images/loop``:
    the walk would go round, listing the scene again at every turn) and a second path to a folder already
    walked (its images would come twice under two names).  A symlink whose target does not exist is not
    an image.  ``skipped`` maps each of those kinds to the entries (relative paths, ``link -> target``).
    """
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise SceneError(f"{image_dir}: image folder does not exist")

    def unreadable(e: OSError) -> None:  # os.walk would skip an unreadable sub-folder silently
        raise SceneError(f"{e.filename}: cannot read folder ({e.strerror or type(e).__name__})")

    def rel(p: str) -> str:
        return Path(p).relative_to(image_dir).as_posix()

    def link(p: str) -> str:
        return f"{rel(p)} -> {os.readlink(p)}"

    names: list[str] = []
    skipped: dict[str, list[str]] = {}
    visited = {os.path.realpath(image_dir)}
    for root, dirs, files in os.walk(image_dir, onerror=unreadable, followlinks=True):
        here = os.path.realpath(root)
        keep = []
        for d in sorted(dirs, key=lambda d: (os.path.islink(os.path.join(root, d)), d)):  # real folders first
            full = os.path.join(root, d)
            real = os.path.realpath(full)
            if os.path.islink(full) and (here == real or here.startswith(real.rstrip(os.sep) + os.sep)):
                skipped.setdefault("symlink loop", []).append(link(full))
            elif real in visited:
                skipped.setdefault("repeated folder", []).append(link(full) if os.path.islink(full) else rel(full))
            else:
                visited.add(real)
                keep.append(d)
        dirs[:] = keep
        for f in files:
            p = os.path.join(root, f)
            if Path(f).suffix.lower() not in IMAGE_EXTENSIONS or f.startswith("."):
                continue
            if os.path.isfile(p):
                names.append(rel(p))
            elif os.path.islink(p) and not os.path.exists(p):
                skipped.setdefault("dangling symlink", []).append(link(p))
    return sorted(names), {k: sorted(v) for k, v in skipped.items()}


_SKIPPED_WHY = {"symlink loop": "a link to a folder that holds it",
                "repeated folder": "a second path to a folder already listed",
                "dangling symlink": "its target does not exist"}


def skipped_lines(image_dir: Path | str, skipped: dict[str, list[str]]) -> list[str]:
    """One warning line per kind of skipped entry: the count, why, and the first one."""
    return [f"warning: {image_dir}: skipped {len(v)} {kind}(s) ({_SKIPPED_WHY[kind]}), e.g. {v[0]}"
            for kind, v in skipped.items()]


def list_images(image_dir: Path | str, log: Callable[[str], None] | None = None) -> list[str]:
    """Relative image names (posix, sorted) under ``image_dir``, recursively (:func:`scan_images`); what
    was skipped is said in one line per kind through ``log`` (default: a :class:`SkippedFilesWarning`)."""
    names, skipped = scan_images(image_dir)
    for line in skipped_lines(image_dir, skipped):
        if log is None:
            warnings.warn(line.removeprefix("warning: "), SkippedFilesWarning, stacklevel=2)
        else:
            log(line)
    return names


@dataclass
class View:
    """A posed pinhole view of a reconstruction (what the later stages consume)."""

    name: str
    image_id: int
    camera_id: int
    width: int
    height: int
    K: np.ndarray  # 3x3, COLMAP pixel convention
    cam_from_world: np.ndarray  # 3x4
    camera_model: str = "PINHOLE"

    @property
    def center(self) -> np.ndarray:
        return invert_pose(self.cam_from_world)[:, 3]


def views_from_reconstruction(rec) -> list[View]:
    """Registered images of a reconstruction as :class:`View` s, sorted by name."""
    out = []
    for image_id, img in rec.images.items():
        if not img.has_pose:
            continue
        cam = rec.cameras[img.camera_id]
        out.append(View(
            name=img.name, image_id=int(image_id), camera_id=int(img.camera_id),
            width=int(cam.width), height=int(cam.height), K=np.asarray(cam.calibration_matrix()),
            cam_from_world=np.asarray(img.cam_from_world().matrix()), camera_model=cam.model.name,
        ))
    return sorted(out, key=lambda v: v.name)


@dataclass(frozen=True)
class PointTable:
    """A reconstruction's 3D points as arrays, sorted by point id, with their tracks flattened point by point
    (a track element of point ``ids[obs_point[t]]`` is seen in image ``obs_image[t]``): one pass over pycolmap's
    points instead of a few Python-level pycolmap calls per point and view."""

    ids: np.ndarray  # (P,) int64, ascending
    xyz: np.ndarray  # (P, 3) float64
    error: np.ndarray  # (P,) float64, COLMAP's mean reprojection error
    track_length: np.ndarray  # (P,) int64
    obs_point: np.ndarray  # (T,) int64: the row of ids each track element belongs to (non-decreasing)
    obs_image: np.ndarray  # (T,) int64: its image id

    def rows_seen_in(self, image_id: int) -> np.ndarray:
        """The rows of the points observed in image ``image_id``, ascending (each once)."""
        return np.unique(self.obs_point[self.obs_image == int(image_id)])


def point_table(rec) -> PointTable:
    """The :class:`PointTable` of a pycolmap reconstruction."""
    ids, xyz, err, n, img = [], [], [], [], []
    for pid, p in rec.points3D.items():
        ids.append(pid)
        xyz.append(p.xyz)
        err.append(p.error)
        els = p.track.elements
        n.append(len(els))
        img.extend(e.image_id for e in els)
    ids_a = np.asarray(ids, np.int64)
    n_a = np.asarray(n, np.int64)
    order = np.argsort(ids_a, kind="stable")
    starts = np.cumsum(n_a) - n_a
    length = n_a[order]
    # element t of the sorted layout comes from position starts[order[row]] + (t - first element of row)
    first = np.cumsum(length) - length
    take = np.repeat(starts[order] - first, length) + np.arange(int(length.sum()))
    return PointTable(ids_a[order], np.asarray(xyz, np.float64).reshape(-1, 3)[order],
                      np.asarray(err, np.float64)[order], length,
                      np.repeat(np.arange(len(ids_a)), length), np.asarray(img, np.int64)[take])


@dataclass
class Scene:
    root: Path
    image_names: list[str]
    known_model_dir: Path | None = None
    work_dir: Path = field(default=None)  # type: ignore[assignment]

    @property
    def image_dir(self) -> Path:
        return self.root / "images"

    @property
    def has_known_poses(self) -> bool:
        return self.known_model_dir is not None

    def known_reconstruction(self):
        if not self.known_model_dir:
            return None
        rec = read_model(self.known_model_dir)
        validate_known_model(rec, self.known_model_dir)
        return rec


def load_scene(scene_dir: Path | str, work_dir: Path | str | None = None,
               log: Callable[[str], None] | None = None) -> Scene:
    """Open a scene folder. ``work_dir`` defaults to ``scene_dir/murre``; ``log`` gets the line per kind of
    entry of ``images/`` that was skipped (:func:`list_images`)."""
    root = Path(scene_dir)
    if not root.is_dir():
        raise SceneError(f"{root}: scene folder does not exist")
    names = list_images(root / "images", log)
    if not names:
        raise SceneError(f"{root / 'images'}: no images found (extensions: {', '.join(IMAGE_EXTENSIONS)})")
    model_dir = find_model_dir(root)
    return Scene(root=root, image_names=names, known_model_dir=model_dir,
                 work_dir=Path(work_dir) if work_dir is not None else root / "murre")


def project_points(K: np.ndarray, cam_from_world: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of world points (N,3): returns (uv (N,2), z (N,))."""
    T = to_3x4(cam_from_world)
    Xc = np.asarray(X, dtype=np.float64) @ T[:, :3].T + T[:, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc[:, :2] / z[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    if K[0, 1] != 0:
        uv[:, 0] += K[0, 1] * Xc[:, 1] / z
    return uv, z


def iter_chunks(seq: Sequence, n: int) -> Iterable[Sequence]:
    for i in range(0, len(seq), n):
        yield seq[i:i + n]
