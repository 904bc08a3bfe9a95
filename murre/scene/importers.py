"""Importers for datasets that ship known cameras, producing :class:`murre.scene.KnownView` lists.

Supported source formats (all put pixel centres at integer coordinates; every importer converts K to
COLMAP's half-pixel convention with :func:`murre.scene.opencv_to_colmap_K`):

* ``monosdf`` / ``idr`` -- ``cameras.npz`` with ``world_mat_i`` (K[R|t], world-to-pixel) and optional
  ``scale_mat_i`` (world = scale_mat @ normalised), images ``NNNNNN_rgb.png`` beside the npz.
* ``neus`` -- ``cameras_sphere.npz`` (same keys), images in ``image/`` beside the npz.
* ``log`` -- Open3D/Redwood ``.log`` trajectory (camera-to-world) plus a 3x3 K text file.
* ``7scenes`` -- Microsoft 7-Scenes sequence folder: ``frame-XXXXXX.pose.txt`` (camera-to-world) and
  ``frame-XXXXXX.color.png|jpg``, plus a 3x3 K text file.
* ``middlebury`` -- Middlebury multi-view ``*_par.txt`` (name, K, R, t per line; x ~ K[R|t]X).

Image names in the returned views are relative to the image folder the importer used
(:func:`default_image_dir` unless given); :func:`import_scene` links or copies them into a scene's
``images/`` folder under the same names and writes ``sparse/0``.

Every problem with the input raises :class:`murre.scene.SceneError` with a one-line message that names
the file and the problem.
"""
from __future__ import annotations

import filecmp
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from murre.scene import (
    IMAGE_EXTENSIONS,
    KnownView,
    SceneError,
    colmap_to_opencv_K,
    invert_pose,
    opencv_to_colmap_K,
    write_known_model,
)

__all__ = [
    "FORMATS",
    "ImportSummary",
    "decompose_projection",
    "default_image_dir",
    "import_7scenes",
    "import_cameras",
    "import_log",
    "import_middlebury",
    "import_monosdf",
    "import_neus",
    "import_scene",
    "populate_scene_images",
    "read_intrinsics",
    "read_log_trajectory",
]

FORMATS = ("monosdf", "idr", "neus", "log", "7scenes", "middlebury")

#: Largest rotation non-orthonormality accepted (max |R^T R - I|); text formats print 6+ digits.
ROTATION_TOL = 1e-3
#: K skew is dropped (COLMAP has no skew) when it moves no pixel of the image by more than this.
SKEW_TOL_PX = 0.1


# ----------------------------------------------------------------------------------------------------
# validation helpers


def _finite(M: np.ndarray, src, what: str) -> np.ndarray:
    M = np.asarray(M, dtype=np.float64)
    if not np.all(np.isfinite(M)):
        raise SceneError(f"{src}: {what} has non-finite values")
    return M


def _check_shape(M, shape: tuple, src, what: str) -> np.ndarray:
    M = np.asarray(M)
    if M.shape != shape:
        raise SceneError(f"{src}: {what} has shape {M.shape}, expected {shape}")
    return M


def _rotation(R: np.ndarray, src, what: str) -> np.ndarray:
    """Validate a near-rotation and return the nearest exact rotation (SVD projection)."""
    R = _finite(R, src, what)
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ROTATION_TOL:
        raise SceneError(f"{src}: {what} is not a rotation (max |R^T R - I| = {err:.3g})")
    if np.linalg.det(R) <= 0:
        raise SceneError(f"{src}: {what} is a reflection (det < 0), not a rotation")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _rigid_4x4(T: np.ndarray, src, what: str) -> np.ndarray:
    """Validate a rigid 4x4 transform; returns it with an exactly orthonormal rotation."""
    T = _finite(_check_shape(T, (4, 4), src, what), src, what)
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-6:
        raise SceneError(f"{src}: {what} last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    out = np.eye(4)
    out[:3, :3] = _rotation(T[:3, :3], src, f"{what} rotation")
    out[:3, 3] = T[:3, 3]
    return out


def _pinhole_K(K: np.ndarray, width: int, height: int, src, what: str = "K", hint: str = "") -> np.ndarray:
    """Validate an integer-centre 3x3 K for an image of the given size; return it in COLMAP convention.

    Zero-row entries and K[2,2]=1 are required (K is normalised by K[2,2] first); fx, fy must be positive;
    skew is dropped if it displaces no pixel by more than :data:`SKEW_TOL_PX`, else rejected.
    """
    K = _finite(_check_shape(K, (3, 3), src, what), src, what).copy()
    if K[2, 2] == 0:
        raise SceneError(f"{src}: {what}[2,2] is 0")
    K = K / K[2, 2]
    if abs(K[1, 0]) > 1e-9 * max(1.0, abs(K[1, 1])) or np.abs(K[2, :2]).max() > 1e-9:
        raise SceneError(f"{src}: {what} is not upper triangular with last row [0, 0, 1]")
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise SceneError(f"{src}: {what} focal lengths must be positive (fx={fx:g}, fy={fy:g})")
    if s != 0:
        shift = abs(s) * max(abs(cy), abs(height - cy)) / fy
        if shift > SKEW_TOL_PX:
            raise SceneError(f"{src}: {what} has skew {s:g} (up to {shift:.3g} px), COLMAP cameras have none")
    Kc = opencv_to_colmap_K(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]))
    if not (0 <= Kc[0, 2] <= width and 0 <= Kc[1, 2] <= height):
        raise SceneError(f"{src}: {what} principal point ({cx:g}, {cy:g}) lies outside the "
                         f"{width}x{height} image ({hint or 'calibrated for another resolution?'})")
    return Kc


def read_matrix_text(path: Path | str, shape: tuple[int, int], what: str = "matrix") -> np.ndarray:
    """Read a whitespace-separated text matrix with exactly ``rows*cols`` numbers (lines may be split)."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: {what} file does not exist")
    try:
        vals = [float(tok) for tok in path.read_text().replace(",", " ").split()]
    except (ValueError, UnicodeDecodeError) as e:
        raise SceneError(f"{path}: cannot parse {what} ({str(e).splitlines()[0]})") from None
    n = shape[0] * shape[1]
    if len(vals) != n:
        raise SceneError(f"{path}: {what} has {len(vals)} numbers, expected {n} ({shape[0]}x{shape[1]})")
    return _finite(np.array(vals).reshape(shape), path, what)


def read_intrinsics(path: Path | str) -> np.ndarray:
    """Read a 3x3 K text file (OpenCV convention, pixel centres at integers); returned unchanged."""
    K = read_matrix_text(path, (3, 3), "intrinsics")
    if abs(K[2, 2]) < 1e-12 or np.abs(K[2, :2]).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
        raise SceneError(f"{path}: intrinsics is not a camera matrix (expected last row [0, 0, 1])")
    return K / K[2, 2]


def _image_size(path: Path) -> tuple[int, int]:
    if not path.is_file():
        raise SceneError(f"{path}: image does not exist")
    try:
        from PIL import Image

        with Image.open(path) as im:
            w, h = im.size
    except Exception:
        import cv2

        im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if im is None:
            raise SceneError(f"{path}: cannot read image") from None
        h, w = im.shape[:2]
    return int(w), int(h)


def _sizes(image_dir: Path | None, names: Sequence[str], image_size) -> list[tuple[int, int]]:
    if image_size is not None:
        w, h = (int(x) for x in image_size)
        if w <= 0 or h <= 0:
            raise SceneError(f"image size must be positive, got {w}x{h}")
        return [(w, h)] * len(names)
    if image_dir is None:
        raise SceneError("need an image folder or an explicit image size to know the image sizes")
    return [_image_size(Path(image_dir) / n) for n in names]


def _names_from_dir(image_dir: Path, prefer_pattern: str | None = None) -> list[str]:
    """Sorted image file names directly in ``image_dir`` (not recursive: the formats are flat, and a scene
    written inside the dataset folder must not add its ``images/``)."""
    if not image_dir.is_dir():
        raise SceneError(f"{image_dir}: image folder does not exist")
    names = sorted(p.name for p in image_dir.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith("."))
    if prefer_pattern:
        rx = re.compile(prefer_pattern)
        preferred = [n for n in names if rx.search(Path(n).name)]
        if preferred:
            names = preferred
    if not names:
        raise SceneError(f"{image_dir}: no images found (extensions: {', '.join(IMAGE_EXTENSIONS)})")
    return names


def _pair_names(src, n_poses: int, image_dir: Path | None, image_names, prefer_pattern=None) -> list[str]:
    """Names for poses that carry none: the caller's list, else the folder's sorted images, by index."""
    if image_names is not None:
        names = [str(n) for n in image_names]
    elif image_dir is not None:
        names = _names_from_dir(Path(image_dir), prefer_pattern)
    else:
        raise SceneError(f"{src}: need image names or an image folder to pair with the poses")
    if len(names) != n_poses:
        where = f" in {image_dir}" if image_names is None else ""
        raise SceneError(f"{src}: {n_poses} cameras but {len(names)} images{where} (paired by sorted order)")
    return names


# ----------------------------------------------------------------------------------------------------
# MonoSDF / IDR / NeuS cameras.npz


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a 3x4 projection ``P ~ K [R | t]`` into K (K[2,2]=1, positive fx, fy), R (det +1) and t.

    The projective scale of P (including its sign) is arbitrary; the result satisfies
    ``P = c * K @ [R | t]`` for some c != 0.
    """
    import scipy.linalg

    P = np.asarray(P, dtype=np.float64)
    M = P[:, :3]
    if np.linalg.det(M) < 0:
        P = -P
        M = -M
    K, R = scipy.linalg.rq(M)
    D = np.diag(np.where(np.diag(K) < 0, -1.0, 1.0))
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    return K, R, t


def _crop_resize_K(K: np.ndarray, src_size, dst_size) -> np.ndarray:
    """Map a COLMAP-convention K from ``src_size`` to ``dst_size`` by a centred crop to the destination's
    aspect ratio, then a resize (the MonoSDF DTU preprocessing: 1600x1200 -> crop 1200x1200 -> 384x384)."""
    (ws, hs), (wd, hd) = (float(v) for v in src_size), (float(v) for v in dst_size)
    if ws / hs > wd / hd:
        cw, ch = hs * wd / hd, hs
    else:
        cw, ch = ws, ws * hd / wd
    ox, oy = (ws - cw) / 2.0, (hs - ch) / 2.0
    s = wd / cw
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, 2] -= ox
    K[1, 2] -= oy
    K[:2] *= s
    return K


def _npz_index(keys, prefix: str) -> list[int]:
    rx = re.compile(rf"^{prefix}_(\d+)$")
    return sorted(int(m.group(1)) for k in keys if (m := rx.match(k)))


def _import_npz(npz_path, image_dir, image_names, image_size, normalize, source_size,
                prefer_pattern, fmt) -> list[KnownView]:
    npz_path = Path(npz_path)
    if npz_path.is_dir():
        npz_path = npz_path / ("cameras_sphere.npz" if fmt == "neus" else "cameras.npz")
    if not npz_path.is_file():
        raise SceneError(f"{npz_path}: camera file does not exist")
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:
        raise SceneError(f"{npz_path}: cannot read npz ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    idx = _npz_index(data, "world_mat")
    if not idx:
        raise SceneError(f"{npz_path}: no world_mat_<i> arrays")
    if idx != list(range(len(idx))):
        missing = sorted(set(range(max(idx) + 1)) - set(idx))
        raise SceneError(f"{npz_path}: world_mat indices are not 0..{len(idx) - 1} (missing {missing[:5]})")
    sidx = _npz_index(data, "scale_mat")
    use_scale = normalize and bool(sidx)
    if use_scale and sidx[:len(idx)] != idx:
        raise SceneError(f"{npz_path}: scale_mat_<i> present for some cameras but not all")

    if image_dir is None and image_names is None:
        image_dir = default_image_dir(fmt, npz_path)
    names = _pair_names(npz_path, len(idx), Path(image_dir) if image_dir is not None else None,
                        image_names, prefer_pattern)
    sizes = _sizes(image_dir, names, image_size)

    views = []
    for i, name, (w, h) in zip(idx, names, sizes):
        W = np.asarray(data[f"world_mat_{i}"])
        if W.shape not in ((4, 4), (3, 4)):
            raise SceneError(f"{npz_path}: world_mat_{i} has shape {W.shape}, expected (4, 4)")
        P = _finite(W, npz_path, f"world_mat_{i}")[:3, :4]
        if use_scale:
            S = _finite(_check_shape(data[f"scale_mat_{i}"], (4, 4), npz_path, f"scale_mat_{i}"),
                        npz_path, f"scale_mat_{i}")
            A = S[:3, :3]
            sc = np.cbrt(np.linalg.det(A))
            if (np.abs(S[3] - [0, 0, 0, 1]).max() > 1e-9 or sc <= 0
                    or np.abs(A.T @ A / sc**2 - np.eye(3)).max() > 1e-5):
                raise SceneError(f"{npz_path}: scale_mat_{i} is not a similarity transform")
            P = P @ S
        if np.linalg.matrix_rank(P[:, :3], tol=1e-9 * np.abs(P[:, :3]).max()) < 3:
            raise SceneError(f"{npz_path}: world_mat_{i} is singular")
        K, R, t = decompose_projection(P)
        R = _rotation(R, npz_path, f"world_mat_{i} rotation")
        if source_size is not None and tuple(int(v) for v in source_size) != (w, h):
            K = colmap_to_opencv_K(_crop_resize_K(opencv_to_colmap_K(K), source_size, (w, h)))
        hint = "" if source_size is not None else (
            "calibrated for another resolution? pass source_size / --source-size W H, "
            "e.g. 1600 1200 for DTU in the MonoSDF layout")
        Kc = _pinhole_K(K, w, h, npz_path, f"world_mat_{i} intrinsics", hint)
        views.append(KnownView(name=name, width=w, height=h, K=Kc,
                               cam_from_world=np.concatenate([R, t[:, None]], axis=1)))
    return views


def import_monosdf(npz_path: Path | str, image_dir: Path | str | None = None,
                   image_names: Sequence[str] | None = None, image_size: tuple[int, int] | None = None,
                   normalize: bool = True, source_size: tuple[int, int] | None = None) -> list[KnownView]:
    """Import a MonoSDF/IDR ``cameras.npz`` (``npz_path`` may be the folder holding it).

    Camera i is ``P = world_mat_i @ scale_mat_i`` (``normalize=True``, the default, when ``scale_mat_i``
    exist: the model is in the normalised, unit-sphere frame) or ``world_mat_i`` (``normalize=False``:
    the original world frame), decomposed into K, R, t.

    Camera i pairs with the i-th name of ``image_names`` or, by default, the i-th of the sorted images in
    ``image_dir`` (default: the npz's folder); when that folder holds ``*_rgb.*`` files (MonoSDF) only those
    count.  Image sizes are read from the images unless ``image_size`` (W, H) is given.

    ``source_size`` (W, H) is the resolution the world_mats were calibrated for, when the images differ:
    K is then mapped by a centred crop to the images' aspect ratio and a resize.  MonoSDF's DTU scans need
    ``source_size=(1600, 1200)`` for their 384x384 images.  The mapping is done in COLMAP's convention
    (exact for cv2/PIL resizing); MonoSDF's own loader scales the integer-centre K, 0.34 px different.
    """
    return _import_npz(npz_path, image_dir, image_names, image_size, normalize, source_size,
                       r"_rgb\.[A-Za-z]+$", "monosdf")


def import_neus(npz_path: Path | str, image_dir: Path | str | None = None,
                image_names: Sequence[str] | None = None, image_size: tuple[int, int] | None = None,
                normalize: bool = True, source_size: tuple[int, int] | None = None) -> list[KnownView]:
    """Import a NeuS/IDR ``cameras_sphere.npz`` (same keys as :func:`import_monosdf`).

    The default image folder is ``image/`` beside the npz (IDR/NeuS layout: ``image/NNN.png``), else the
    npz's folder; cameras pair with the sorted images by index.
    """
    return _import_npz(npz_path, image_dir, image_names, image_size, normalize, source_size, None, "neus")


# ----------------------------------------------------------------------------------------------------
# Open3D / Redwood .log


def read_log_trajectory(path: Path | str) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """Parse an Open3D/Redwood ``.log`` file: blocks of a metadata line of integers and a 4x4 matrix.

    Returns ``[(metadata, camera_to_world 4x4), ...]`` in file order; the matrices are validated as rigid.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: trajectory file does not exist")
    lines = [(no, ln.split()) for no, ln in enumerate(path.read_text().splitlines(), start=1) if ln.strip()]
    if not lines:
        raise SceneError(f"{path}: trajectory is empty")
    if len(lines) % 5:
        raise SceneError(f"{path}: {len(lines)} non-empty lines, expected blocks of 5 (ids line + 4x4 matrix)")
    out = []
    for b in range(0, len(lines), 5):
        no, meta = lines[b]
        try:
            ids = tuple(int(tok) for tok in meta)
        except ValueError:
            raise SceneError(f"{path}: line {no}: expected a line of integer ids, got {' '.join(meta)!r}") from None
        rows = []
        for no_r, toks in lines[b + 1:b + 5]:
            try:
                row = [float(tok) for tok in toks]
            except ValueError:
                raise SceneError(f"{path}: line {no_r}: cannot parse matrix row {' '.join(toks)!r}") from None
            if len(row) != 4:
                raise SceneError(f"{path}: line {no_r}: matrix row has {len(row)} values, expected 4")
            rows.append(row)
        out.append((ids, _rigid_4x4(np.array(rows), path, f"pose at line {no + 1}")))
    return out


def import_log(log_path: Path | str, intrinsics: Path | str | np.ndarray | None = None,
               image_dir: Path | str | None = None, image_names: Sequence[str] | None = None,
               image_size: tuple[int, int] | None = None) -> list[KnownView]:
    """Import an Open3D/Redwood ``.log`` trajectory (4x4 camera-to-world, OpenCV axes) with one K.

    ``intrinsics``: 3x3 K text file or array (integer pixel centres); default ``intrinsics.txt`` beside the
    log.  The log carries no image names: the k-th block pairs with the k-th of ``image_names`` or of the
    sorted images in ``image_dir`` (default: ``image/`` beside the log if present, else the log's folder);
    the block ids are not used.  Sizes are read from the images unless ``image_size`` is given.
    """
    log_path = Path(log_path)
    traj = read_log_trajectory(log_path)
    K, ksrc = _load_K(intrinsics, log_path.parent / "intrinsics.txt", log_path)
    if image_dir is None and image_names is None:
        image_dir = default_image_dir("log", log_path)
    names = _pair_names(log_path, len(traj), Path(image_dir) if image_dir is not None else None, image_names)
    sizes = _sizes(image_dir, names, image_size)
    return [KnownView(name=n, width=w, height=h, K=_pinhole_K(K, w, h, ksrc, "intrinsics"),
                      cam_from_world=invert_pose(T))
            for (_, T), n, (w, h) in zip(traj, names, sizes)]


def _load_K(intrinsics, default_path: Path, src) -> tuple[np.ndarray, object]:
    if intrinsics is None:
        if not default_path.is_file():
            raise SceneError(f"{src}: no intrinsics given and no default {default_path} found")
        intrinsics = default_path
    if isinstance(intrinsics, (str, os.PathLike)):
        return read_intrinsics(intrinsics), Path(intrinsics)
    K = _finite(_check_shape(np.asarray(intrinsics, dtype=np.float64), (3, 3), "intrinsics", "K"),
                "intrinsics", "K")
    return K, "intrinsics"


# ----------------------------------------------------------------------------------------------------
# 7-Scenes


def import_7scenes(seq_dir: Path | str, intrinsics: Path | str | np.ndarray | None = None,
                   image_dir: Path | str | None = None, image_size: tuple[int, int] | None = None,
                   color_ext: str | None = None) -> list[KnownView]:
    """Import a 7-Scenes sequence folder: ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world, metres).

    Each pose pairs by name with ``frame-XXXXXX.color.png`` (or ``.jpg``; ``color_ext`` forces one) in
    ``image_dir`` (default: the sequence folder).  ``intrinsics``: 3x3 K text file or array for the
    *color* images; default ``color-intrinsics.txt`` in the folder.  7-Scenes itself ships no K; the usual
    values are fx=fy=585, cx=320, cy=240 (depth camera) or 525 for color.
    """
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        raise SceneError(f"{seq_dir}: sequence folder does not exist")
    image_dir = Path(image_dir) if image_dir is not None else seq_dir
    poses = sorted(seq_dir.glob("frame-*.pose.txt"))
    if not poses:
        raise SceneError(f"{seq_dir}: no frame-*.pose.txt files")
    K, ksrc = _load_K(intrinsics, seq_dir / "color-intrinsics.txt", seq_dir)
    exts = [color_ext if color_ext.startswith(".") else "." + color_ext] if color_ext else [".png", ".jpg", ".jpeg"]
    views = []
    for p in poses:
        stem = p.name[:-len(".pose.txt")]
        cands = [f"{stem}.color{e}" for e in exts]
        name = next((c for c in cands if (image_dir / c).is_file()), None)
        if name is None:
            if color_ext and image_size is not None:
                name = cands[0]
            else:
                raise SceneError(f"{image_dir / cands[0]}: color image for {p.name} does not exist")
        T = _rigid_4x4(read_matrix_text(p, (4, 4), "pose"), p, "pose")
        (w, h), = _sizes(image_dir, [name], image_size)
        views.append(KnownView(name=name, width=w, height=h, K=_pinhole_K(K, w, h, ksrc, "intrinsics"),
                               cam_from_world=invert_pose(T)))
    return views


# ----------------------------------------------------------------------------------------------------
# Middlebury multi-view


def import_middlebury(par_path: Path | str, image_dir: Path | str | None = None,
                      image_size: tuple[int, int] | None = None) -> list[KnownView]:
    """Import a Middlebury multi-view ``*_par.txt``: a count line, then per image
    ``name k11..k33 r11..r33 t1 t2 t3`` with x ~ K [R | t] X (world-to-camera, integer pixel centres).

    Image names come from the file (relative to ``image_dir``, default the par file's folder).
    """
    par_path = Path(par_path)
    if not par_path.is_file():
        raise SceneError(f"{par_path}: camera file does not exist")
    lines = [(no, ln.split()) for no, ln in enumerate(par_path.read_text().splitlines(), start=1) if ln.strip()]
    if not lines:
        raise SceneError(f"{par_path}: file is empty")
    try:
        count = int(lines[0][1][0]) if len(lines[0][1]) == 1 else None
    except ValueError:
        count = None
    if count is None:
        raise SceneError(f"{par_path}: line {lines[0][0]}: expected the number of images")
    rows = lines[1:]
    if len(rows) != count:
        raise SceneError(f"{par_path}: header says {count} images but {len(rows)} camera lines follow")
    image_dir = Path(image_dir) if image_dir is not None else par_path.parent
    views = []
    for no, toks in rows:
        if len(toks) != 22:
            raise SceneError(f"{par_path}: line {no}: {len(toks)} fields, expected 22 (name + 21 numbers)")
        try:
            vals = np.array([float(v) for v in toks[1:]])
        except ValueError:
            raise SceneError(f"{par_path}: line {no}: cannot parse numbers") from None
        what = f"line {no} ({toks[0]})"
        vals = _finite(vals, par_path, what)
        K, R, t = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:]
        R = _rotation(R, par_path, f"{what} rotation")
        (w, h), = _sizes(image_dir, [toks[0]], image_size)
        views.append(KnownView(name=toks[0], width=w, height=h, K=_pinhole_K(K, w, h, par_path, f"{what} K"),
                               cam_from_world=np.concatenate([R, t[:, None]], axis=1)))
    return views


# ----------------------------------------------------------------------------------------------------
# dispatch and scene writing


def default_image_dir(fmt: str, input_path: Path | str) -> Path:
    """Where a format's images are by default, given the importer's input path."""
    p = Path(input_path)
    base = p if p.is_dir() else p.parent
    if fmt in ("neus", "log"):
        for sub in ("image", "images"):
            if (base / sub).is_dir():
                return base / sub
    return base


def import_cameras(fmt: str, input_path: Path | str, *, intrinsics=None, image_dir=None, image_names=None,
                   image_size=None, normalize: bool = True, source_size=None) -> list[KnownView]:
    """Import known cameras of format ``fmt`` (one of :data:`FORMATS`) from ``input_path``.

    Options a format does not use must be left at their defaults.
    """
    fmt = fmt.lower()
    unused = []
    if fmt in ("monosdf", "idr", "neus"):
        unused = [("intrinsics", intrinsics is not None)]
        fn = import_neus if fmt == "neus" else import_monosdf
        call = lambda: fn(input_path, image_dir=image_dir, image_names=image_names, image_size=image_size,  # noqa: E731
                          normalize=normalize, source_size=source_size)
    elif fmt == "log":
        unused = [("source_size", source_size is not None), ("normalize=False", not normalize)]
        call = lambda: import_log(input_path, intrinsics=intrinsics, image_dir=image_dir,  # noqa: E731
                                  image_names=image_names, image_size=image_size)
    elif fmt == "7scenes":
        unused = [("source_size", source_size is not None), ("normalize=False", not normalize),
                  ("image_names", image_names is not None)]
        call = lambda: import_7scenes(input_path, intrinsics=intrinsics, image_dir=image_dir,  # noqa: E731
                                      image_size=image_size)
    elif fmt == "middlebury":
        unused = [("intrinsics", intrinsics is not None), ("source_size", source_size is not None),
                  ("normalize=False", not normalize), ("image_names", image_names is not None)]
        call = lambda: import_middlebury(input_path, image_dir=image_dir, image_size=image_size)  # noqa: E731
    else:
        raise SceneError(f"{input_path}: unknown camera format {fmt!r} (known: {', '.join(FORMATS)})")
    bad = [name for name, given in unused if given]
    if bad:
        raise SceneError(f"{input_path}: format {fmt} does not take {', '.join(bad)}")
    return call()


def populate_scene_images(scene_dir: Path | str, views: Sequence[KnownView], image_dir: Path | str,
                          mode: str = "link") -> int:
    """Put the views' images into ``scene_dir/images`` as symlinks (``mode="link"``) or copies.

    Nothing is done when ``image_dir`` already is that folder.  Existing destination files are kept when
    they are the same file or identical content; stale symlinks are replaced; other differing files raise.
    Returns the number of images linked or copied.
    """
    if mode not in ("link", "copy"):
        raise ValueError(f"mode must be 'link' or 'copy', got {mode!r}")
    dst_root = Path(scene_dir) / "images"
    src_root = Path(image_dir)
    if dst_root.exists() and src_root.exists() and src_root.resolve() == dst_root.resolve():
        return 0
    for v in views:  # check everything before touching the scene
        if not (src_root / v.name).is_file():
            raise SceneError(f"{src_root / v.name}: image does not exist")
    n = 0
    for v in views:
        src, dst = (src_root / v.name).resolve(), dst_root / v.name
        if dst.is_symlink() or dst.exists():
            if dst.exists() and os.path.samefile(src, dst):
                continue
            if dst.is_symlink():
                dst.unlink()
            elif dst.is_file() and filecmp.cmp(src, dst, shallow=False):
                continue
            else:
                raise SceneError(f"{dst}: already exists and differs from {src}")
        try:
            dst.parent.mkdir(parents=True, exist_ok=True)
            if mode == "link":
                os.symlink(src, dst)
            else:
                shutil.copy2(src, dst)
        except OSError as e:
            raise SceneError(f"{dst}: cannot {mode} image ({e.strerror or e})") from None
        n += 1
    return n


@dataclass
class ImportSummary:
    fmt: str
    views: list[KnownView]
    model_dir: Path
    image_dir: Path
    images_placed: int
    images_mode: str

    @property
    def num_cameras(self) -> int:
        return len({(v.width, v.height, tuple(np.round(v.params(), 9))) for v in self.views})

    def line(self) -> str:
        how = {"link": "linked", "copy": "copied"}[self.images_mode]
        return (f"{self.fmt}: {len(self.views)} images, {self.num_cameras} camera(s) -> {self.model_dir}; "
                f"{self.images_placed} images {how} from {self.image_dir}")


def import_scene(fmt: str, input_path: Path | str, scene_dir: Path | str, *, image_dir=None,
                 images_mode: str = "link", text: bool = False, **kwargs) -> ImportSummary:
    """Import cameras (see :func:`import_cameras`; extra keyword arguments go there), place the images in
    ``scene_dir/images`` and write the known-camera model ``scene_dir/sparse/0``."""
    if image_dir is None:
        image_dir = default_image_dir(fmt.lower(), input_path)
    views = import_cameras(fmt, input_path, image_dir=image_dir, **kwargs)
    if not views:
        raise SceneError(f"{input_path}: no cameras")
    placed = populate_scene_images(scene_dir, views, image_dir, images_mode)
    model_dir = write_known_model(scene_dir, views, text=text)
    return ImportSummary(fmt=fmt, views=views, model_dir=model_dir, image_dir=Path(image_dir),
                         images_placed=placed, images_mode=images_mode)
