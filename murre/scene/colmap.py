"""COLMAP model files, checked before pycolmap reads them: exact lengths, parseable lines, consistent counts.

pycolmap trusts a model's files: a ``cameras.bin`` four bytes short is read with its last parameter made of
whatever the stream leaves (a wrong cy, and the run goes on), one cut to a few bytes gives a camera of focal
length 0, a text line with a number missing stops the reader with a bare ``stoul``.  :func:`check_model_files`
walks the files of a model folder in COLMAP's own layouts and raises :class:`SceneError` with one line naming
the file and what is wrong with it (truncated, bytes left over, an unparseable line, an id used twice, a
reference to a camera / image / rig the model does not define).

Binary layout, little endian, as COLMAP's readers ``Read{Rigs,Cameras,Frames,Images,Points3D}Binary`` read it
(``src/colmap/scene/reconstruction_io_binary.cc``; before COLMAP 3.12 these lived in
``src/colmap/scene/reconstruction_io.cc``, without rigs and frames)::

    rigs.bin      u64 n; per rig: u32 rig_id, u32 num_sensors, [i32 type, u32 id] (the reference sensor, when
                  num_sensors > 0), (num_sensors - 1) x (i32 type, u32 id, u8 has_pose, [7 f64] if has_pose)
    cameras.bin   u64 n; per camera: u32 camera_id, i32 model_id, u64 width, u64 height, num_params(model) x f64
    frames.bin    u64 n; per frame: u32 frame_id, u32 rig_id, 7 f64 rig_from_world, u32 num_data_ids,
                  num_data_ids x (i32 sensor type, u32 sensor id, u64 data id)
    images.bin    u64 n; per image: u32 image_id, 7 f64 cam_from_world, u32 camera_id, name, NUL,
                  u64 num_points2D, num_points2D x (f64 x, f64 y, u64 point3D_id)
    points3D.bin  u64 n; per point: u64 point3D_id, 3 f64 xyz, 3 u8 rgb, f64 error, u64 track_length,
                  track_length x (u32 image_id, u32 point2D_idx)

The text layout is ``src/colmap/scene/reconstruction_io_text.cc``: one line per rig / camera / frame / point,
two per image (the second, the image's POINTS2D, is read whatever it holds, even when empty); ``#`` starts a
comment line.  A model without rigs and frames (COLMAP before 3.12) gets one rig per camera and one frame
per image; a model with either needs every image in a frame.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from murre.core.errors import SceneError

__all__ = ["MODEL_FILES", "model_format", "check_model_files", "camera_model_num_params"]

#: The files of a model; pycolmap needs cameras, images and points3D of one format, rigs and frames are optional.
MODEL_FILES = ("rigs", "cameras", "frames", "images", "points3D")
_REQUIRED = ("cameras", "images", "points3D")
_SENSOR_CAMERA = 0  # COLMAP's SensorType::CAMERA (a frame's data id of an image)
_SENSOR_NAMES = {"CAMERA": 0, "IMU": 1, "INVALID": -1}
_TRACK_CHUNK = 1 << 18  # track elements gathered per numpy step (bounded memory)


def camera_model_num_params(model: int | str) -> int | None:
    """Parameters of a COLMAP camera model (id or name), as the pycolmap in use defines it; None if unknown."""
    import pycolmap

    try:
        if isinstance(model, str):
            cam = pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1)
        else:
            cam = pycolmap.Camera.create_from_model_id(0, pycolmap.CameraModelId(int(model)), 1.0, 1, 1)
    except (ValueError, TypeError, RuntimeError):
        return None
    n = len(cam.params)
    return n if n > 0 else None


def model_format(model_dir: Path | str) -> str | None:
    """``"bin"`` or ``"txt"``: the format pycolmap reads from ``model_dir`` (binary when its cameras, images
    and points3D files are all there, as COLMAP's ``Reconstruction::Read`` decides), or None."""
    d = Path(model_dir)
    for ext in ("bin", "txt"):
        if all((d / f"{name}.{ext}").is_file() for name in _REQUIRED):
            return ext
    return None


@dataclass
class _Model:
    """What the consistency checks need of a model: ids, references and counts."""

    rigs: set = field(default_factory=set)
    cameras: dict = field(default_factory=dict)  # camera id -> model name
    frame_rigs: dict = field(default_factory=dict)  # frame id -> rig id
    framed_images: set = field(default_factory=set)  # image ids some frame holds
    images: dict = field(default_factory=dict)  # image id -> (name, camera id, num points2D)
    has_rigs_or_frames: bool = False
    track_images: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    track_points2d: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    track_owner: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # point3D id per element


def check_model_files(model_dir: Path | str) -> str:
    """Check the model in ``model_dir`` (the format pycolmap will read); returns ``"bin"`` or ``"txt"``.

    Raises :class:`SceneError` naming the file: no complete model, a binary file shorter or longer than its
    counts make it, a text line that does not parse, an id twice, or a reference to something the model does
    not define (an image's camera, a frame's rig, a track's image or keypoint, an image in no frame).
    """
    d = Path(model_dir)
    fmt = model_format(d)
    if fmt is None:
        ext = "bin" if (d / "cameras.bin").is_file() or not (d / "cameras.txt").is_file() else "txt"
        missing = [f"{n}.{ext}" for n in _REQUIRED if not (d / f"{n}.{ext}").is_file()]
        raise SceneError(f"{d}: incomplete COLMAP model: {', '.join(missing)} missing (a model needs "
                         f"{', '.join(f'{n}.{ext}' for n in _REQUIRED)})")
    m = _Model()
    readers = _BINARY if fmt == "bin" else _TEXT
    for name in MODEL_FILES:
        p = d / f"{name}.{fmt}"
        if p.is_file():
            readers[name](p, m)
    _check_references(d, fmt, m)
    return fmt


def _check_references(d: Path, fmt: str, m: _Model) -> None:
    for iid, (name, cid, _) in m.images.items():
        if cid not in m.cameras:
            raise SceneError(f"{d / f'images.{fmt}'}: image {name!r} (id {iid}) uses camera {cid}, which "
                             f"cameras.{fmt} does not define")
    rigs = f"rigs.{fmt}" if (d / f"rigs.{fmt}").is_file() else f"rigs.{fmt} (missing)"
    for fid, rid in m.frame_rigs.items():
        if rid not in m.rigs:
            raise SceneError(f"{d / f'frames.{fmt}'}: frame {fid} belongs to rig {rid}, which {rigs} does not define")
    if m.has_rigs_or_frames:
        for iid, (name, _, _) in m.images.items():
            if iid not in m.framed_images:
                where = f"frames.{fmt}" if (d / f"frames.{fmt}").is_file() else f"frames.{fmt} (missing)"
                raise SceneError(f"{d / f'images.{fmt}'}: image {name!r} (id {iid}) is in no frame of {where}; "
                                 "a model with rigs or frames needs every image in a frame")
    if len(m.track_images):
        ids = np.fromiter(m.images.keys(), np.int64, len(m.images))
        npts = np.fromiter((v[2] for v in m.images.values()), np.int64, len(m.images))
        order = np.argsort(ids)
        ids, npts = ids[order], npts[order]
        pos = np.searchsorted(ids, m.track_images)
        pos_c = np.minimum(pos, max(len(ids) - 1, 0))
        known = (len(ids) > 0) & (ids[pos_c] == m.track_images) if len(ids) else np.zeros(len(pos), bool)
        bad = np.flatnonzero(~known)
        if len(bad):
            k = bad[0]
            raise SceneError(f"{d / f'points3D.{fmt}'}: point {m.track_owner[k]} is seen in image "
                             f"{m.track_images[k]}, which images.{fmt} does not define "
                             f"({len(bad)} track element(s) like it)")
        over = np.flatnonzero(m.track_points2d >= npts[pos_c])
        if len(over):
            k = over[0]
            iid = int(m.track_images[k])
            raise SceneError(f"{d / f'points3D.{fmt}'}: point {m.track_owner[k]} is seen as keypoint "
                             f"{m.track_points2d[k]} of image {m.images[iid][0]!r}, which has "
                             f"{m.images[iid][2]} keypoint(s) ({len(over)} track element(s) like it)")


# ------------------------------------------------------------------------------------------------ binary
class _Short(Exception):
    """A record runs past the end of the file (internal: turned into the file's one-line error)."""


class _Bytes:
    def __init__(self, path: Path):
        self.path = path
        try:
            self.buf = path.read_bytes()
        except OSError as e:
            raise SceneError(f"{path}: cannot read ({e.strerror or type(e).__name__})") from None
        self.pos = 0

    def take(self, fmt: str) -> tuple:
        n = struct.calcsize(fmt)
        if self.pos + n > len(self.buf):
            raise _Short
        v = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += n
        return v

    def skip(self, n: int) -> None:
        if self.pos + n > len(self.buf):
            raise _Short
        self.pos += n

    def count(self, what: str, min_record: int) -> int:
        """The u64 record count at the start, which must leave room for ``min_record`` bytes per record."""
        size = len(self.buf)
        if size < 8:
            raise SceneError(f"{self.path}: truncated COLMAP model file ({size} bytes; its {what} count alone "
                             f"takes 8)")
        (n,) = self.take("<Q")
        if n * min_record > size - 8:
            raise SceneError(f"{self.path}: declares {n} {what}(s), at least {n * min_record + 8} bytes, but "
                             f"has {size}: truncated or not a COLMAP {self.path.name}")
        return n

    def short(self, what: str) -> SceneError:
        return SceneError(f"{self.path}: truncated COLMAP model file ({len(self.buf)} bytes): {what} runs past "
                          f"the end of the file")

    def done(self, n: int, what: str) -> None:
        extra = len(self.buf) - self.pos
        if extra:
            raise SceneError(f"{self.path}: {extra} byte(s) after the last of its {n} {what}(s): corrupt, or "
                             f"its count is wrong")


def _duplicate(path: Path, what: str, i: int) -> SceneError:
    return SceneError(f"{path}: {what} id {i} appears twice")


def _read_rigs_bin(path: Path, m: _Model) -> None:
    f = _Bytes(path)
    n = f.count("rig", 8)
    m.has_rigs_or_frames |= n > 0
    for k in range(n):
        try:
            rid, ns = f.take("<II")
            if ns > 0:
                f.skip(8)
            for _ in range(max(ns - 1, 0)):
                (_, _, has_pose) = f.take("<iIB")
                if has_pose:
                    f.skip(56)
        except _Short:
            raise f.short(f"rig {k + 1} of {n}") from None
        if rid in m.rigs:
            raise _duplicate(path, "rig", rid)
        m.rigs.add(rid)
    f.done(n, "rig")


def _read_cameras_bin(path: Path, m: _Model) -> None:
    f = _Bytes(path)
    n = f.count("camera", 24)
    for k in range(n):
        try:
            cid, model, w, h = f.take("<IiQQ")
        except _Short:
            raise f.short(f"camera {k + 1} of {n}") from None
        npar = camera_model_num_params(model)
        if npar is None:
            raise SceneError(f"{path}: camera {cid} ({k + 1} of {n}) has an unknown camera model id {model}: "
                             "corrupt, or written by a newer COLMAP")
        try:
            f.skip(8 * npar)
        except _Short:
            raise f.short(f"camera {cid} ({k + 1} of {n}, {npar} parameters)") from None
        if cid in m.cameras:
            raise _duplicate(path, "camera", cid)
        m.cameras[cid] = model
    f.done(n, "camera")


def _read_frames_bin(path: Path, m: _Model) -> None:
    f = _Bytes(path)
    n = f.count("frame", 68)
    m.has_rigs_or_frames |= n > 0
    for k in range(n):
        try:
            fid, rid = f.take("<II")
            f.skip(56)
            (nd,) = f.take("<I")
            for _ in range(nd):
                stype, _, data = f.take("<iIQ")
                if stype == _SENSOR_CAMERA:
                    m.framed_images.add(data)
        except _Short:
            raise f.short(f"frame {k + 1} of {n}") from None
        if fid in m.frame_rigs:
            raise _duplicate(path, "frame", fid)
        m.frame_rigs[fid] = rid
    f.done(n, "frame")


def _read_images_bin(path: Path, m: _Model) -> None:
    f = _Bytes(path)
    n = f.count("image", 73)
    for k in range(n):
        try:
            iid, *_pose, cid = f.take("<I7dI")
            end = f.buf.find(b"\0", f.pos)
            if end < 0:
                raise _Short
            name = f.buf[f.pos:end].decode("utf-8", "replace")
            f.pos = end + 1
            (npts,) = f.take("<Q")
            f.skip(24 * npts)
        except _Short:
            raise f.short(f"image {k + 1} of {n}") from None
        if iid in m.images:
            raise _duplicate(path, "image", iid)
        m.images[iid] = (name, cid, npts)
    f.done(n, "image")


def _read_points_bin(path: Path, m: _Model) -> None:
    f = _Bytes(path)
    n = f.count("point", 51)
    buf, size, pos = f.buf, len(f.buf), f.pos
    pids = np.empty(n, np.int64)
    starts = np.empty(n, np.int64)
    lengths = np.empty(n, np.int64)
    unpack = struct.Struct("<Q").unpack_from
    for k in range(n):  # variable-length records: walked one by one (the track length is at byte 43)
        if pos + 51 > size:
            raise f.short(f"point {k + 1} of {n}")
        (pids[k],), (lengths[k],) = unpack(buf, pos), unpack(buf, pos + 43)
        starts[k] = pos + 51
        pos += 51 + 8 * int(lengths[k])
        if pos > size:
            raise f.short(f"the track of point {pids[k]} ({k + 1} of {n}, {lengths[k]} elements)")
    f.pos = pos
    f.done(n, "point")
    uniq, counts = np.unique(pids, return_counts=True)
    if (counts > 1).any():
        raise _duplicate(path, "point", int(uniq[np.argmax(counts > 1)]))
    u8 = np.frombuffer(buf, np.uint8)
    imgs, idxs, owners = [], [], []
    k0 = 0
    while k0 < n:  # about _TRACK_CHUNK track elements at a time
        k1 = k0 + max(1, int(np.searchsorted(np.cumsum(lengths[k0:]), _TRACK_CHUNK, side="right")))
        L = lengths[k0:k1]
        if L.sum():
            rep = np.repeat(np.arange(k0, k1), L)
            within = np.arange(int(L.sum())) - np.repeat(np.cumsum(L) - L, L)
            off = starts[rep] + 8 * within
            el = u8[off[:, None] + np.arange(8)].view("<u4").reshape(-1, 2).astype(np.int64)
            imgs.append(el[:, 0])
            idxs.append(el[:, 1])
            owners.append(pids[rep])
        k0 = k1
    if imgs:
        m.track_images, m.track_points2d = np.concatenate(imgs), np.concatenate(idxs)
        m.track_owner = np.concatenate(owners)


_BINARY = {"rigs": _read_rigs_bin, "cameras": _read_cameras_bin, "frames": _read_frames_bin,
           "images": _read_images_bin, "points3D": _read_points_bin}


# ------------------------------------------------------------------------------------------------ text
class _Bad(Exception):
    """A line that does not parse (internal: turned into the file's one-line error)."""


def _lines(path: Path) -> list[str]:
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise SceneError(f"{path}: cannot read ({e.strerror or type(e).__name__})") from None
    return text.splitlines()


def _int(tok: list[str], i: int, what: str) -> int:
    if i >= len(tok):
        raise _Bad(f"{what} missing")
    try:
        return int(tok[i])
    except ValueError:
        raise _Bad(f"{what} {tok[i]!r} is not an integer") from None


def _floats(tok: list[str], i: int, n: int, what: str) -> None:
    if i + n > len(tok):
        raise _Bad(f"{what}: {n} numbers expected, got {max(len(tok) - i, 0)}")
    try:
        [float(t) for t in tok[i:i + n]]
    except ValueError as e:
        raise _Bad(f"{what}: {str(e).split(': ', 1)[-1]} is not a number") from None


def _sensor(tok: list[str], i: int) -> int:
    if i >= len(tok):
        raise _Bad("sensor type missing")
    t = tok[i]
    if t in _SENSOR_NAMES:
        return _SENSOR_NAMES[t]
    try:
        return int(t)
    except ValueError:
        raise _Bad(f"unknown sensor type {t!r}") from None


def _data_lines(path: Path):
    """(line number, tokens) of every data line (blank lines and ``#`` comments skipped)."""
    for no, line in enumerate(_lines(path), 1):
        t = line.strip()
        if t and not t.startswith("#"):
            yield no, t.split()


def _bad_line(path: Path, no: int, e: _Bad) -> SceneError:
    return SceneError(f"{path}: line {no}: {e} (COLMAP text model)")


def _read_rigs_txt(path: Path, m: _Model) -> None:
    for no, tok in _data_lines(path):
        try:
            rid, ns = _int(tok, 0, "rig id"), _int(tok, 1, "number of sensors")
            i = 2
            if ns > 0:
                _sensor(tok, i)
                _int(tok, i + 1, "reference sensor id")
                i += 2
            for _ in range(max(ns - 1, 0)):
                _sensor(tok, i)
                _int(tok, i + 1, "sensor id")
                has_pose = _int(tok, i + 2, "has-pose flag")
                i += 3
                if has_pose == 1:
                    _floats(tok, i, 7, "sensor_from_rig")
                    i += 7
            if i != len(tok):
                raise _Bad(f"{len(tok) - i} token(s) after its {ns} sensor(s)")
        except _Bad as e:
            raise _bad_line(path, no, e) from None
        if rid in m.rigs:
            raise SceneError(f"{path}: line {no}: rig id {rid} appears twice")
        m.rigs.add(rid)
        m.has_rigs_or_frames = True


def _read_cameras_txt(path: Path, m: _Model) -> None:
    first: dict[int, int] = {}
    for no, tok in _data_lines(path):
        try:
            cid = _int(tok, 0, "camera id")
            if len(tok) < 2:
                raise _Bad("camera model missing")
            npar = camera_model_num_params(tok[1])
            if npar is None:
                raise _Bad(f"unknown camera model {tok[1]!r}")
            _int(tok, 2, "width")
            _int(tok, 3, "height")
            if len(tok) - 4 != npar:
                raise _Bad(f"camera model {tok[1]} takes {npar} parameters, the line has {len(tok) - 4}")
            _floats(tok, 4, npar, "parameters")
        except _Bad as e:
            raise _bad_line(path, no, e) from None
        if cid in first:
            raise SceneError(f"{path}: line {no}: camera id {cid} appears twice (first on line {first[cid]})")
        first[cid] = no
        m.cameras[cid] = tok[1]


def _read_frames_txt(path: Path, m: _Model) -> None:
    for no, tok in _data_lines(path):
        try:
            fid, rid = _int(tok, 0, "frame id"), _int(tok, 1, "rig id")
            _floats(tok, 2, 7, "rig_from_world")
            nd = _int(tok, 9, "number of data ids")
            if len(tok) != 10 + 3 * nd:
                raise _Bad(f"{nd} data id(s) take {3 * nd} tokens, the line has {len(tok) - 10}")
            for j in range(nd):
                stype = _sensor(tok, 10 + 3 * j)
                _int(tok, 11 + 3 * j, "sensor id")
                data = _int(tok, 12 + 3 * j, "data id")
                if stype == _SENSOR_CAMERA:
                    m.framed_images.add(data)
        except _Bad as e:
            raise _bad_line(path, no, e) from None
        if fid in m.frame_rigs:
            raise SceneError(f"{path}: line {no}: frame id {fid} appears twice")
        m.frame_rigs[fid] = rid
        m.has_rigs_or_frames = True


def _read_images_txt(path: Path, m: _Model) -> None:
    lines = _lines(path)
    names: dict[str, int] = {}
    first_line: dict[int, int] = {}
    k = 0
    while k < len(lines):
        t = lines[k].strip()
        no = k + 1
        k += 1
        if not t or t.startswith("#"):
            continue
        tok = t.split()
        try:
            iid = _int(tok, 0, "image id")
            _floats(tok, 1, 7, "cam_from_world (QW QX QY QZ TX TY TZ)")
            cid = _int(tok, 8, "camera id")
            if len(tok) < 10:
                raise _Bad("image name missing")
        except _Bad as e:
            raise _bad_line(path, no, e) from None
        name = " ".join(tok[9:])
        if k >= len(lines):  # COLMAP reads the next line as the POINTS2D and drops the image without one
            raise SceneError(f"{path}: line {no}: image {name!r} has no POINTS2D line after it (truncated? "
                             "COLMAP would drop the image; end the file with an empty line)")
        pts = lines[k].split()
        k += 1
        if len(pts) % 3:
            raise SceneError(f"{path}: line {k}: POINTS2D of image {name!r} must be X Y POINT3D_ID triples, "
                             f"got {len(pts)} numbers")
        try:
            _floats(pts, 0, len(pts), "POINTS2D")
            for j in range(2, len(pts), 3):
                _int(pts, j, "POINT3D_ID")
        except _Bad as e:
            raise _bad_line(path, k, e) from None
        if iid in m.images:
            raise SceneError(f"{path}: line {no}: image id {iid} appears twice (first on line {first_line[iid]})")
        if name in names:
            raise SceneError(f"{path}: line {no}: image {name!r} appears twice (first on line {names[name]})")
        names[name], first_line[iid] = no, no
        m.images[iid] = (name, cid, len(pts) // 3)


def _read_points_txt(path: Path, m: _Model) -> None:
    imgs, idxs, owners = [], [], []
    seen: dict[int, int] = {}
    for no, tok in _data_lines(path):
        try:
            pid = _int(tok, 0, "point id")
            _floats(tok, 1, 3, "XYZ")
            for j in range(4, 7):
                v = _int(tok, j, "colour")
                if not 0 <= v <= 255:
                    raise _Bad(f"colour {v} is not in 0..255")
            _floats(tok, 7, 1, "error")
            track = tok[8:]
            if len(track) % 2:
                raise _Bad(f"TRACK must be IMAGE_ID POINT2D_IDX pairs, got {len(track)} numbers")
            el = [_int(track, j, "track element") for j in range(len(track))]
        except _Bad as e:
            raise _bad_line(path, no, e) from None
        if pid in seen:
            raise SceneError(f"{path}: line {no}: point id {pid} appears twice (first on line {seen[pid]})")
        seen[pid] = no
        imgs += el[0::2]
        idxs += el[1::2]
        owners += [pid] * (len(el) // 2)
    m.track_images = np.asarray(imgs, np.int64)
    m.track_points2d = np.asarray(idxs, np.int64)
    m.track_owner = np.asarray(owners, np.int64)


_TEXT = {"rigs": _read_rigs_txt, "cameras": _read_cameras_txt, "frames": _read_frames_txt,
         "images": _read_images_txt, "points3D": _read_points_txt}
