"""Binary PLY writing, atomic (temporary sibling + ``os.replace``) and, for point clouds, streaming:
:class:`PointStreamWriter` appends points chunk by chunk to a temporary body file and writes the header
(which needs the count) at the end, so a point cloud never has to be held in memory.

:func:`ply_problem` checks a PLY file's data against its header before a reader trusts it: Open3D reads a
binary PLY cut to half without an error (the missing vertices and faces are simply not there), so a
truncated ground-truth mesh would be scored as a smaller one."""
from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from murre.core.atomic import OutputError, atomic_open, ensure_dir, os_error_message

__all__ = ["write_mesh_ply", "write_points_ply", "PointStreamWriter", "read_mesh_ply", "read_points_ply", "PlyElement",
           "read_ply_header", "ply_problem"]

_VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])


def _vertex_dtype(normals: bool, colors: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    return np.dtype(fields)


def _header(n_vertices: int, normals: bool, colors: bool, n_faces: int | None = None) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", "comment written by murre", f"element vertex {n_vertices}",
             "property float x", "property float y", "property float z"]
    if normals:
        lines += ["property float nx", "property float ny", "property float nz"]
    if colors:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    if n_faces is not None:
        lines += [f"element face {n_faces}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def _to_u8(colors: np.ndarray) -> np.ndarray:
    c = np.asarray(colors)
    if c.dtype != np.uint8:
        c = np.clip(np.asarray(c, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return c


def _vertex_records(points, normals=None, colors=None) -> np.ndarray:
    P = np.asarray(points, np.float32).reshape(-1, 3)
    rec = np.empty(len(P), _vertex_dtype(normals is not None, colors is not None))
    rec["x"], rec["y"], rec["z"] = P[:, 0], P[:, 1], P[:, 2]
    if normals is not None:
        N = np.asarray(normals, np.float32).reshape(-1, 3)
        rec["nx"], rec["ny"], rec["nz"] = N[:, 0], N[:, 1], N[:, 2]
    if colors is not None:
        C = _to_u8(colors).reshape(-1, 3)
        rec["red"], rec["green"], rec["blue"] = C[:, 0], C[:, 1], C[:, 2]
    return rec


def write_mesh_ply(path: Path | str, vertices, triangles, colors=None, normals=None) -> Path:
    """Binary PLY triangle mesh (colors: (V, 3) uint8 or float in [0, 1])."""
    path = Path(path)
    V = _vertex_records(vertices, normals, colors)
    F = np.asarray(triangles, np.int32).reshape(-1, 3)
    faces = np.empty(len(F), np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
    faces["n"] = 3
    faces["i"] = F
    with atomic_open(path, "wb") as f:
        f.write(_header(len(V), normals is not None, colors is not None, len(F)))
        f.write(V.tobytes())
        f.write(faces.tobytes())
    return path


def write_points_ply(path: Path | str, points, colors=None, normals=None) -> Path:
    with PointStreamWriter(path, colors=colors is not None, normals=normals is not None) as w:
        w.add(points, colors, normals)
    return Path(path)


class PointStreamWriter:
    """Append points (and colours / normals) chunk by chunk; ``close()`` writes the PLY atomically.

    Used as a context manager: on an exception nothing is written and the temporary files are removed.
    """

    def __init__(self, path: Path | str, colors: bool = True, normals: bool = False):
        self.path = Path(path)
        self.colors, self.normals = colors, normals
        self.count = 0
        ensure_dir(self.path.parent)
        try:
            fd, self._body = tempfile.mkstemp(prefix=f".tmp_{self.path.name}.", suffix=".body", dir=self.path.parent)
        except OSError as e:
            raise OutputError(os_error_message(e, self.path, "cannot write")) from None
        self._f = os.fdopen(fd, "wb")

    def add(self, points, colors=None, normals=None) -> None:
        P = np.asarray(points).reshape(-1, 3)
        if len(P) == 0:
            return
        if self.colors and colors is None:
            raise ValueError("this writer stores colours: pass colors")
        if self.normals and normals is None:
            raise ValueError("this writer stores normals: pass normals")
        rec = _vertex_records(P, normals if self.normals else None, colors if self.colors else None)
        try:
            self._f.write(rec.tobytes())
        except OSError as e:
            raise OutputError(os_error_message(e, self.path, "cannot write")) from None
        self.count += len(P)

    def close(self) -> Path:
        try:
            try:
                self._f.close()
            except OSError as e:
                raise OutputError(os_error_message(e, self.path, "cannot write")) from None
            with atomic_open(self.path, "wb") as f:
                f.write(_header(self.count, self.normals, self.colors))
                with open(self._body, "rb") as b:
                    shutil.copyfileobj(b, f, 1 << 22)
        finally:
            if os.path.exists(self._body):
                os.unlink(self._body)
        return self.path

    def abort(self) -> None:
        if not self._f.closed:
            try:
                self._f.close()
            except OSError:  # e.g. the disk is full: the body is discarded anyway
                pass
        if os.path.exists(self._body):
            os.unlink(self._body)

    def __enter__(self) -> "PointStreamWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def read_mesh_ply(path: Path | str):
    """(vertices (V, 3), triangles (F, 3), colors (V, 3) float in [0, 1] or None) via Open3D."""
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    V = np.asarray(m.vertices)
    C = np.asarray(m.vertex_colors) if m.has_vertex_colors() else None
    return V, np.asarray(m.triangles), C


def read_points_ply(path: Path | str):
    """(points (N, 3), colors (N, 3) float in [0, 1] or None) via Open3D."""
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    return np.asarray(pc.points), (np.asarray(pc.colors) if pc.has_colors() else None)


# ----------------------------------------------------------------------------------------------------
# checking a PLY file against its header

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_MAX_HEADER = 1 << 16


@dataclass
class PlyElement:
    """One ``element`` of a PLY header: its name, row count and properties, each ``(name, type)`` or
    ``(name, (count type, item type))`` for a list (types as numpy codes, e.g. ``"f4"``)."""

    name: str
    count: int
    properties: list = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(isinstance(t, tuple) for _, t in self.properties)


class _PlyHeaderError(ValueError):
    pass


def read_ply_header(path: Path | str) -> tuple[str, list[PlyElement], int]:
    """(format: ``ascii`` / ``binary_little_endian`` / ``binary_big_endian``, elements, header length in bytes).

    Raises ``ValueError`` saying what is wrong with the header (not a PLY file, no ``end_header``, an
    unknown type, a count that is not a number)."""
    with open(path, "rb") as f:
        head = f.read(_MAX_HEADER)
    if not head.startswith(b"ply"):
        raise _PlyHeaderError("not a PLY file (it does not start with 'ply')")
    end = head.find(b"end_header")
    if end < 0:
        raise _PlyHeaderError(f"no end_header in its first {len(head)} bytes: truncated or not a PLY file")
    stop = head.find(b"\n", end)
    if stop < 0:
        raise _PlyHeaderError("the file ends at end_header (no data)")
    fmt, elements = None, []
    for line in head[:end].decode("ascii", "replace").splitlines()[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise _PlyHeaderError(f"unknown format line {line.strip()!r}")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise _PlyHeaderError(f"bad element line {line.strip()!r}")
            elements.append(PlyElement(tok[1], int(tok[2])))
        elif tok[0] == "property":
            if not elements:
                raise _PlyHeaderError(f"property before any element: {line.strip()!r}")
            if len(tok) == 5 and tok[1] == "list" and tok[2] in _PLY_TYPES and tok[3] in _PLY_TYPES:
                elements[-1].properties.append((tok[4], (_PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]])))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1].properties.append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise _PlyHeaderError(f"bad property line {line.strip()!r}")
        else:
            raise _PlyHeaderError(f"unknown header line {line.strip()!r}")
    if fmt is None:
        raise _PlyHeaderError("no format line")
    return fmt, elements, stop + 1


def _declared(elements: list[PlyElement]) -> str:
    return " and ".join(f"{e.count} {'vertices' if e.name == 'vertex' else e.name + 's'}" for e in elements)


def _binary_rows_end(buf: memoryview, pos: int, e: PlyElement, order: str) -> int:
    """Where the rows of element ``e`` starting at byte ``pos`` end (``len(buf) + 1`` when they run past)."""
    size = len(buf)
    if not e.has_lists:
        return pos + e.count * sum(np.dtype(order + t).itemsize for _, t in e.properties)
    if e.count == 0:
        return pos
    # lists: every row the same length as the first (triangles), checked on the count fields; else row by row
    first, rowsize = pos, 0
    fields = []  # (offset in the row, count dtype) of each list
    for _, t in e.properties:
        if isinstance(t, tuple):
            ct, it = np.dtype(order + t[0]), np.dtype(order + t[1])
            if first + rowsize + ct.itemsize > size:
                return size + 1
            n = int(np.frombuffer(buf, ct, 1, first + rowsize)[0])
            fields.append((rowsize, ct, n))
            rowsize += ct.itemsize + max(n, 0) * it.itemsize
        else:
            rowsize += np.dtype(order + t).itemsize
    end = pos + e.count * rowsize
    if end <= size and all(n >= 0 for _, _, n in fields):
        uniform = True
        for off, ct, n in fields:
            counts = np.ndarray((e.count,), ct, buf, pos + off, (rowsize,))
            if not (counts == n).all():
                uniform = False
                break
        if uniform:
            return end
    for _ in range(e.count):  # mixed list lengths (polygons): walk the rows
        for _, t in e.properties:
            if isinstance(t, tuple):
                ct, it = np.dtype(order + t[0]), np.dtype(order + t[1])
                if pos + ct.itemsize > size:
                    return size + 1
                n = int(np.frombuffer(buf, ct, 1, pos)[0])
                if n < 0:
                    return size + 1
                pos += ct.itemsize + n * it.itemsize
            else:
                pos += np.dtype(order + t).itemsize
            if pos > size:
                return size + 1
    return pos


def ply_problem(path: Path | str) -> str | None:
    """What is wrong with a PLY file's data given its header, or None when they agree.

    Binary: the data must be exactly as long as the header's element counts and property types make it
    (list lengths read from the file).  ASCII: one line per declared row, each with the number of values its
    properties take, and a line end after the last (a file cut inside its last number would parse).  The
    answer names the counts and sizes: ``"truncated: its header declares 6286 vertices
    and 11800 faces (304470 bytes), the file has 152235"``.
    """
    path = Path(path)
    try:
        fmt, elements, header = read_ply_header(path)
    except _PlyHeaderError as e:
        return str(e)
    size = path.stat().st_size
    if fmt == "ascii":
        return _ascii_ply_problem(path, elements, header)
    order = "<" if fmt == "binary_little_endian" else ">"
    with open(path, "rb") as f:
        buf = memoryview(f.read())
    pos = header
    for e in elements:
        nxt = _binary_rows_end(buf, pos, e, order)
        if nxt > size:
            return (f"truncated: its header declares {_declared(elements)}, the data ends inside the {e.name} rows "
                    f"(the file has {size} bytes)")
        pos = nxt
    if pos != size:
        return (f"its header declares {_declared(elements)} ({pos} bytes), the file has {size} bytes: "
                f"{size - pos} byte(s) more than the header accounts for")
    return None


def _ascii_ply_problem(path: Path, elements: list[PlyElement], header: int) -> str | None:
    with open(path, "rb") as f:
        f.seek(header)
        data = f.read()
    total = sum(e.count for e in elements)
    if total and not data.rstrip(b" \t").endswith((b"\n", b"\r")):  # a cut inside the last number still parses
        return "truncated: its last line has no end of line (every writer ends the data with one)"
    lines = [ln for ln in data.decode("ascii", "replace").splitlines() if ln.strip()]
    if len(lines) < total:
        return f"truncated: its header declares {_declared(elements)} ({total} lines), the file has {len(lines)}"
    if len(lines) > total:
        return f"its header declares {_declared(elements)} ({total} lines), the file has {len(lines)}"
    k = 0
    for e in elements:
        fixed = sum(1 for _, t in e.properties if not isinstance(t, tuple))
        lists = [i for i, (_, t) in enumerate(e.properties) if isinstance(t, tuple)]
        for r in range(e.count):
            tok = lines[k].split()
            k += 1
            want = fixed
            if len(lists) == 1 and len(e.properties) == lists[0] + 1:  # the usual face row: ... n i1 .. in
                if len(tok) <= fixed or not tok[fixed].isdigit():
                    return (f"{e.name} {r} (data line {k}) has {len(tok)} values, expected {fixed} and a list: "
                            f"truncated or corrupt")
                want = fixed + 1 + int(tok[fixed])
            elif lists:
                continue  # several lists or a list before other values: the reader checks those rows
            if len(tok) != want:
                return (f"{e.name} {r} (data line {k}) has {len(tok)} values, its properties take {want}: "
                        f"truncated or corrupt")
    return None
