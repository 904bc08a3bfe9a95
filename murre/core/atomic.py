"""Writing outputs safely: atomic replacement, the umask's permissions, one-line OS errors, file records.

Every output of a run goes through these helpers:

* :func:`atomic_write` / :func:`atomic_open` / :func:`atomic_json` / :func:`atomic_dir` write to a temporary
  sibling (``.tmp_<name>.*``, which the next run removes if this one dies) and ``os.replace`` it into
  place, so a reader never sees a half-written file.  The temporary file gets the permissions a plain
  ``open()`` would give (``0o666 & ~umask``; folders ``0o777 & ~umask``): ``tempfile`` creates them
  ``0o600`` / ``0o700``, which would make every output private.
* An ``OSError`` while writing (disk full, read-only file system, permission denied, quota) becomes an
  :class:`OutputError` whose one-line message names the path and the cause, e.g.
  ``WORK/mesh.ply: cannot write (No space left on device)``.
* :func:`file_record` / :func:`record_matches` describe a finished output (size, mtime, SHA-256) so a
  cache can tell the file it wrote from one that was replaced, truncated or emptied since.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import IO, Callable, Iterator

from murre.core.errors import OutputError

__all__ = ["OutputError", "atomic_write", "atomic_open", "atomic_json", "read_json", "atomic_dir", "default_mode",
           "apply_default_mode", "os_error_message", "file_record", "record_matches", "ensure_dir",
           "is_writable_dir", "check_free_space", "OUTPUT_ERRNOS"]

#: errno values that mean "the output cannot be written here" (as opposed to a programming error)
OUTPUT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG, errno.ENAMETOOLONG,
                 errno.ENOTDIR, errno.EISDIR, errno.ENOENT, errno.EIO}


def _umask() -> int:
    """The process umask, read without changing it where Linux tells it (``/proc/self/status``)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)  # portable fallback (not thread-safe, but only momentarily different)
    os.umask(old)
    return old


def default_mode(directory: bool = False) -> int:
    """The mode ``open()`` / ``mkdir()`` would give a new file / folder under the current umask."""
    return (0o777 if directory else 0o666) & ~_umask()


def apply_default_mode(path: Path | str, directory: bool | None = None) -> None:
    """Give a file or folder made by ``tempfile`` (0600 / 0700) the umask's usual permissions."""
    p = Path(path)
    os.chmod(p, default_mode(p.is_dir() if directory is None else directory))


def os_error_message(e: OSError, path: Path | str | None = None, action: str | None = None) -> str:
    """``PATH: <action> (<cause>)`` for an OSError: the cause as the OS words it ("No space left on
    device", "Read-only file system", "Permission denied"); ``action`` defaults to "cannot write" for
    space and read-only errors and "cannot access" otherwise."""
    where = path if path is not None else (e.filename or "?")
    if action is None:
        action = "cannot write" if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS) else "cannot access"
    cause = e.strerror or str(e) or type(e).__name__
    if e.errno == errno.EROFS:
        cause += "; use a writable work folder: work_dir=PATH"
    return f"{where}: {action} ({cause})"


def _translate(e: OSError, path: Path) -> OutputError:
    return OutputError(os_error_message(e, path, "cannot write"))


def ensure_dir(path: Path | str) -> Path:
    """``mkdir -p`` whose failure is an :class:`OutputError` naming the folder."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(os_error_message(e, p, "cannot create the folder")) from None
    return p


def _tmp_name(path: Path) -> str:
    return f".tmp_{path.name}."


def atomic_write(path: Path | str, write: Callable[[str], None], suffix: str | None = None) -> Path:
    """Call ``write(tmp_path)`` then rename the temporary sibling onto ``path``.

    ``suffix`` (default: ``path``'s) is kept on the temporary name for writers that pick the format by
    extension (OpenCV).  Raises :class:`OutputError` for OS errors; any other exception propagates (the
    temporary file is removed either way).
    """
    path = Path(path)
    with _staged(path, path.suffix if suffix is None else suffix) as (fd, tmp):
        os.close(fd)
        write(tmp)
    return path


@contextlib.contextmanager
def _staged(path: Path, suffix: str) -> Iterator[tuple[int, str]]:
    """A temporary file beside ``path`` (its open descriptor and name); when the block succeeds it gets the
    umask's mode and replaces ``path``; it is removed in every case, and OS errors name ``path``."""
    ensure_dir(path.parent)
    try:
        fd, tmp = tempfile.mkstemp(prefix=_tmp_name(path), suffix=suffix, dir=path.parent)
    except OSError as e:
        raise _translate(e, path) from None
    try:
        yield fd, tmp
        os.chmod(tmp, default_mode())
        os.replace(tmp, path)
    except OSError as e:
        raise _translate(e, path) from None
    finally:
        if os.path.exists(tmp):
            with contextlib.suppress(OSError):
                os.unlink(tmp)


@contextlib.contextmanager
def atomic_open(path: Path | str, mode: str = "wb", **kwargs) -> Iterator[IO]:
    """``with atomic_open(p, "w") as f: ...``: the file appears at ``p`` only when the block succeeds."""
    path = Path(path)
    with _staged(path, path.suffix) as (fd, tmp):
        try:
            f = os.fdopen(fd, mode, **kwargs)
        except BaseException:
            os.close(fd)
            raise
        with f:
            yield f


def atomic_json(path: Path | str, obj, **dump_kwargs) -> Path:
    """Write ``obj`` as JSON atomically (``indent=1, sort_keys=True, default=str`` unless given)."""
    kw = {"indent": 1, "sort_keys": True, "default": str, **dump_kwargs}
    with atomic_open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, **kw)
    return Path(path)


def read_json(path: Path | str) -> dict | list | None:
    """A JSON file written by :func:`atomic_json`, or None when it is missing or unreadable (a cache miss)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def atomic_dir(path: Path | str) -> Iterator[Path]:
    """``with atomic_dir(p) as tmp: <fill tmp>``: then ``p`` is replaced by ``tmp`` (old folder removed)."""
    path = Path(path)
    ensure_dir(path.parent)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=_tmp_name(path), dir=path.parent))
        os.chmod(tmp, default_mode(directory=True))
    except OSError as e:
        raise _translate(e, path) from None
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        tmp.rename(path)
    except OSError as e:
        raise _translate(e, path) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def is_writable_dir(path: Path | str) -> bool:
    """Whether new files can be created in ``path`` (or, when it does not exist, in its nearest parent)."""
    p = Path(path)
    while not p.exists():
        if p.parent == p:
            return False
        p = p.parent
    return p.is_dir() and os.access(p, os.W_OK | os.X_OK)


def free_bytes(path: Path | str) -> int | None:
    """Free bytes on the file system that holds ``path`` (or its nearest existing parent); None when unknown."""
    p = Path(path)
    while not p.exists() and p.parent != p:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def check_free_space(path: Path | str, needed_bytes: int, what: str) -> None:
    """Raise :class:`OutputError` when the file system of ``path`` has less than ``needed_bytes`` free."""
    free = free_bytes(path)
    if free is not None and free < needed_bytes:
        raise OutputError(f"{path}: not enough free space for {what}: {_mb(free)} free, about "
                          f"{_mb(needed_bytes)} needed (free some space or use another work_dir=PATH)")


def _mb(n: int) -> str:
    return f"{n / 2 ** 20:.1f} MB" if n < 2 ** 30 else f"{n / 2 ** 30:.2f} GB"


# ------------------------------------------------------------------------------------------ records
#: SQLite's header fields that every write transaction moves, even one that changes nothing (COLMAP opens its
#: database with one): the file change counter (bytes 24-27), version-valid-for and the writer's library
#: version (92-99).  A record of an SQLite file hashes it with them zeroed, so opening it is not a change.
SQLITE_MAGIC = b"SQLite format 3\x00"
SQLITE_COUNTERS = ((24, 28), (92, 100))


def _sha256(path: Path, chunk: int = 1 << 22, sqlite: bool = False) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        first = True
        while True:
            b = f.read(chunk)
            if not b:
                break
            if first and sqlite:
                b = bytearray(b)
                for lo, hi in SQLITE_COUNTERS:
                    b[lo:hi] = bytes(len(b[lo:hi]))
            first = False
            h.update(b)
    return h.hexdigest()


def _is_sqlite(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(len(SQLITE_MAGIC)) == SQLITE_MAGIC


def file_record(path: Path | str) -> dict:
    """``{"size", "mtime_ns", "sha256"}`` of a finished output (what :func:`record_matches` checks); an SQLite
    database's also says ``"sqlite": true`` (its hash leaves out the header's change counters)."""
    p = Path(path)
    st = p.stat()
    sqlite = _is_sqlite(p)
    return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "sha256": _sha256(p, sqlite=sqlite),
            **({"sqlite": True} if sqlite else {})}


def record_matches(path: Path | str, record: dict | None) -> bool:
    """Whether ``path`` is still the file ``record`` describes.

    The size must match; when the mtime matches too the file is taken as unchanged (as make and git do),
    otherwise (a copy, a ``touch``) its SHA-256 decides.  A missing file or record never matches.
    """
    if not record:
        return False
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return False
    if not p.is_file() or st.st_size != record.get("size"):
        return False
    if st.st_mtime_ns == record.get("mtime_ns"):
        return True
    try:
        return _sha256(p, sqlite=bool(record.get("sqlite"))) == record.get("sha256")
    except OSError:
        return False
