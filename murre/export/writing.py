"""Writing an export folder: built in a temporary sibling and renamed into place, readable under the umask,
never replacing anything but an earlier export of murre's own, and the shared pieces (images, 16-bit depth
PNGs, camera records) the formats write.

Replacing.  Every export carries ``murre_export.json`` (its manifest: format, provenance and the list of
files it wrote).  An existing ``out`` folder is replaced only when it is empty or is such an export holding
nothing but the files its manifest lists; anything else is refused in one line, as is an ``out`` that is or
contains the work folder, the scene folder or the image folder, or lies inside one of the work folder's
stage folders.  Nothing outside the new export is deleted: an old export is moved aside and removed only
after the new one is in place.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

import murre
from murre.core.atomic import OutputError, default_mode, os_error_message, read_json
from murre.export.frames import MetricTransform
from murre.export.inputs import ExportView
from murre.export.options import ExportError, ExportOptions

__all__ = ["MANIFEST", "Staging", "check_out_dir", "place_image", "png16_global_scale", "write_png16",
           "write_depth_folder", "cameras_record", "provenance", "PNG16_MAX"]

MANIFEST = "murre_export.json"
PNG16_MAX = 65535
# what exports of murre before the manifest listed its files wrote at their top level (recognised as murre's own)
_LEGACY_ENTRIES = {"nerfstudio": {"transforms.json", "images", "depth", "points3D.ply"},
                   "colmap": {"sparse", "images", "depths", MANIFEST},
                   "depth": {"sfm", "metres", MANIFEST}}


def _write_error(e: OSError, out: Path) -> OutputError:
    return OutputError(f"{out}: cannot write ({e.strerror or e}); use a writable out=DIR")


def _os_error(e: OSError, out: Path, tmp: Path | None = None) -> OutputError:
    """One line for an OSError while exporting: an input it names, else the export folder."""
    f = e.filename
    if f is None or (tmp is not None and _inside(Path(os.path.abspath(f)), Path(os.path.abspath(tmp)))):
        return _write_error(e, out)
    return OutputError(os_error_message(e, f))


# ------------------------------------------------------------------------------------------ replacing
def _inside(p: Path, root: Path) -> bool:
    try:
        p.relative_to(root)
        return True
    except ValueError:
        return False


def _listing(folder: Path) -> list[str]:
    """Relative paths (posix) of every file and symlink under ``folder`` (symlinks not followed)."""
    out = []
    for dp, dns, fns in os.walk(folder, followlinks=False):
        rel = Path(dp).relative_to(folder)
        for n in fns + [d for d in dns if (Path(dp) / d).is_symlink()]:
            out.append((rel / n).as_posix())
    return sorted(out)


def _own_export_problem(out: Path) -> str | None:
    """None when ``out`` (an existing folder) may be replaced, else why not (the message's tail)."""
    entries = sorted(os.listdir(out))
    if not entries:
        return None
    man = read_json(out / MANIFEST)
    if isinstance(man, dict) and isinstance(man.get("files"), list):
        listed = set(man["files"])
        for rel in _listing(out):
            if rel not in listed:
                return f"{out / rel} was not written by the export that made this folder"
        return None
    legacy = None
    if isinstance(man, dict) and man.get("murre_version"):
        legacy = {"colmap", "depth"}
    elif "transforms.json" in entries:
        ns = read_json(out / "transforms.json")
        legacy = {"nerfstudio"} if isinstance(ns, dict) and isinstance(ns.get("murre"), dict) else None
    if legacy and any(set(entries) <= _LEGACY_ENTRIES[f] for f in legacy):
        return None
    return "it is not an export of murre's (no murre_export.json listing its files)"


def check_out_dir(out: Path, work: Path, inputs: Sequence[Path] = (), image_dirs: Sequence[Path] = ()) -> None:
    """Refuse (one line) an ``out`` whose replacement could delete anything but an earlier murre export:
    ``out`` must not be or contain the work folder or one of ``inputs`` (the scene folder), nor lie inside
    one of ``image_dirs`` or a stage folder of the work folder."""
    o = Path(os.path.abspath(out))
    w = Path(os.path.abspath(work))
    for p in [w, *(Path(os.path.abspath(q)) for q in (*inputs, *image_dirs))]:
        if o == p or _inside(p, o):
            raise ExportError(f"out={out}: is or contains the input folder {p}; an export never replaces its inputs "
                              f"(choose a new folder, e.g. the default {w / 'export'}/<format>)")
    for p in image_dirs:
        if _inside(o, Path(os.path.abspath(p))):
            raise ExportError(f"out={out}: lies inside the image folder {p}; choose a folder outside it")
    if _inside(o, w):
        top = w / o.relative_to(w).parts[0]
        if top.name != "export" and top.exists() and not (top == o and top.is_dir() and (top / MANIFEST).is_file()):
            raise ExportError(f"out={out}: lies inside the work folder's {top.name}/ (a stage's outputs); "
                              f"choose a folder under {w / 'export'} or outside the work folder")
    if o.is_symlink() or (o.exists() and not o.is_dir()):
        raise ExportError(f"out={out}: exists and is not a folder; choose a new folder")
    if o.is_dir():
        why = _own_export_problem(o)
        if why is not None:
            raise ExportError(f"out={out}: exists and {why}; an export replaces only an earlier export of its own "
                              f"(move the folder's contents away or choose a new folder)")


def _leftover(p: Path) -> bool:
    """A temporary folder an interrupted export left: it holds its manifest (being built or moved aside)."""
    return (p / MANIFEST).is_file() or (p / "x" / MANIFEST).is_file() or (p / "x" / "transforms.json").is_file()


class Staging:
    """An export folder built in a temporary sibling (``.tmp_<name>.*``, readable under the umask) and renamed
    into place by :meth:`commit`; the manifest lists every file it wrote.  OS errors are one line naming
    the folder; :meth:`abort` removes the temporary folder."""

    def __init__(self, out_dir: Path, fmt: str):
        self.out = Path(out_dir)
        self.fmt = fmt
        parent = self.out.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            for left in [*parent.glob(f".tmp_{self.out.name}.*"), *parent.glob(f".old_{self.out.name}.*")]:
                if left.is_dir() and not left.is_symlink() and _leftover(left):
                    shutil.rmtree(left, ignore_errors=True)  # left by an export that was killed
            self.tmp = Path(tempfile.mkdtemp(prefix=f".tmp_{self.out.name}.", dir=parent))
        except OSError as e:
            raise _write_error(e, self.out) from None
        try:
            os.chmod(self.tmp, default_mode(directory=True))
            (self.tmp / MANIFEST).write_text(json.dumps({"murre_export": 1, "format": fmt, "state": "building"}))
        except OSError as e:
            self.abort()
            raise _write_error(e, self.out) from None

    def commit(self, manifest: dict) -> Path:
        """Write the manifest (with the list of files) and swap the folder into place."""
        man = {"murre_export": 1, "format": self.fmt, **manifest}
        (self.tmp / MANIFEST).unlink()
        man["files"] = sorted([*_listing(self.tmp), MANIFEST])
        (self.tmp / MANIFEST).write_text(json.dumps(man, indent=1, default=str))
        old = None
        if self.out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".old_{self.out.name}.", dir=self.out.parent))
            os.replace(self.out, old / "x")
        try:
            os.replace(self.tmp, self.out)
        except OSError:
            if old is not None:  # put the old export back
                with contextlib.suppress(OSError):
                    os.replace(old / "x", self.out)
                    old.rmdir()
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.out

    def abort(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)

    @contextlib.contextmanager
    def building(self):
        """``with stage.building(): <write into stage.tmp>``: any failure removes the temporary folder; an
        OSError becomes one line naming the file."""
        try:
            yield self.tmp
        except OSError as e:
            self.abort()
            raise _os_error(e, self.out, self.tmp) from None
        except BaseException:
            self.abort()
            raise


# ------------------------------------------------------------------------------------------ images
def place_image(src: Path, dst: Path, mode: str, final_dst: Path) -> str:
    """Put image ``src`` at ``dst`` (inside the staging folder; ``final_dst``: where it will be once the export
    is in place).  ``copy``: a hard link where the file system allows it and the source is as readable as
    the umask would make a new file, else a copy; ``relative``: a relative symlink; ``link``: an absolute
    symlink.  Returns what was done (``hardlink``, ``copy``, ``relative``, ``link``)."""
    if not src.is_file():
        raise ExportError(f"{src}: image not found (the SfM stage's image folder)")
    dst.parent.mkdir(parents=True, exist_ok=True)
    if mode == "link":
        os.symlink(src.resolve(), dst)
        return "link"
    if mode == "relative":
        os.symlink(os.path.relpath(src.resolve(), Path(os.path.abspath(final_dst)).parent), dst)
        return "relative"
    want = default_mode() & 0o444
    real = src.resolve()
    if (os.stat(real).st_mode & want) == want:
        try:
            os.link(real, dst)
            return "hardlink"
        except OSError:
            pass
    shutil.copyfile(real, dst)
    os.chmod(dst, default_mode())
    return "copy"


# ------------------------------------------------------------------------------------------ depth
def png16_global_scale(max_depth: float, metres: bool) -> float:
    """One scale for every view (depth = value x scale): 1 mm when metric depth fits in 16 bits, else the
    largest depth over 65535 (so nothing overflows)."""
    if metres and max_depth <= PNG16_MAX * 0.001:
        return 0.001
    return max_depth / PNG16_MAX if max_depth > 0 else 1.0


def write_png16(path: Path, values: np.ndarray, scale: float) -> None:
    """uint16 PNG of ``values / scale`` (rounded, clipped to 65535; non-finite and <= 0 -> 0)."""
    import cv2

    q = np.zeros(values.shape, np.uint16)
    ok = np.isfinite(values) & (values > 0)
    q[ok] = np.clip(np.rint(values[ok] / scale), 0, PNG16_MAX).astype(np.uint16)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), q):
        raise OutputError(f"{path}: cannot write PNG")


def cameras_record(views: Sequence[ExportView], stems: dict[str, str], units: str) -> dict:
    """Intrinsics and poses of ``views`` (what back-projects the depth maps beside it)."""
    return {
        "convention": "OpenCV/COLMAP: x_cam = R @ x_world + t (cam_from_world = [R | t], camera looks down +z, "
                      "y down); K in COLMAP's pixel convention (the centre of pixel (col, row) is (col + 0.5, row + 0.5)); "
                      "X_cam = depth * K^-1 @ (col + 0.5, row + 0.5, 1)",
        "units": units,
        "image_size": "width x height of the undistorted images (the SfM model's PINHOLE cameras), which is the "
                      "depth maps' size",
        "views": [{"name": v.name, "file": stems[v.name], "width": v.width, "height": v.height,
                   "K": np.asarray(v.K).tolist(), "cam_from_world": np.asarray(v.cam_from_world).tolist()}
                  for v in views]}


def write_depth_folder(views: Sequence[ExportView], folder: Path, units: str, metres: bool,
                       stems: dict[str, str]) -> dict:
    """``folder/<stem>.npy`` (float32 z-depth) and ``folder/<stem>.png`` (uint16, one scale for all views,
    ``folder/depth_scale.json``) and ``folder/cameras.json``; returns the scale record."""
    dmax = 0.0
    for v in views:  # first pass: the global maximum (one view in memory at a time)
        d = v.load_depth()
        if (d > 0).any():
            dmax = max(dmax, float(d.max()))
    scale = png16_global_scale(dmax, metres)
    for v in views:
        d = v.load_depth()
        p = folder / f"{stems[v.name]}.npy"
        p.parent.mkdir(parents=True, exist_ok=True)
        np.save(p, d)
        write_png16(folder / f"{stems[v.name]}.png", d, scale)
    rec = {"scale": scale, "units": units, "max_depth": dmax, "views": len(views),
           "note": "z-depth along the optical axis; depth = png value * scale; .npy holds the depth itself; 0 = no depth; "
                   "maps at the undistorted image size (cameras.json: width, height, K, pose)"}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "depth_scale.json").write_text(json.dumps(rec, indent=1))
    (folder / "cameras.json").write_text(json.dumps(cameras_record(views, stems, units), indent=1))
    return rec


def provenance(work: Path, options: ExportOptions, transform: MetricTransform | None, **extra) -> dict:
    return {"murre_version": murre.__version__, "work_dir": str(work.resolve()), "frame": options.frame,
            "units": "metres" if transform is not None else "sfm",
            "transform_from_sfm": transform.to_dict() if transform is not None else None, **extra}
