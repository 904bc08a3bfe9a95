"""The one stage engine: a cached, resumable stage is a fingerprint, a record and its outputs.

SfM's stages (``WORK/sfm/state.json``) and reconstruct's (``WORK/run.json``) both keep their records here::

    records = StageRecords(WORK / "run.json", root=WORK, log=log, force=["fusion"])
    if not records.fresh("fusion", fp, [mesh]):          # logs the one-line reason when it runs again
        with records.running("fusion", [mesh]):          # OS / disk-full failures: one line naming the file
            write(mesh)
        records.done("fusion", fp, seconds, outputs=[mesh], stats=...)
    else:
        records.done("fusion", fp, seconds, cached=True)

A stage is reused when its record is finished, carries the same fingerprint (:func:`murre.core.fingerprint.
fingerprint` of its inputs and options) and every output is still the file the record describes (size, then
SHA-256 when the mtime moved: :func:`murre.core.atomic.file_record` / :func:`record_matches`); an output that
is a folder stands for the files under it.  A file that a later stage rewrites (SfM's database) is checked
against the record of the stage that wrote it last.  Otherwise the stage runs again and one line says why::

    [fusion] recomputing: WORK/mesh.ply is not the file this stage wrote (replaced, truncated or emptied since)
    [sfm] matching: recomputing: options or inputs changed

With ``chained=True`` (SfM, whose fingerprints do not cover the earlier stages' outputs) every stage after
one that runs again runs too.  The records are written with :func:`murre.core.atomic.atomic_json` after each
stage, so an interrupted run resumes after its last finished stage.
"""
from __future__ import annotations

import contextlib
import shutil
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

from murre.core.atomic import OUTPUT_ERRNOS, atomic_json, file_record, free_bytes, os_error_message, read_json, record_matches
from murre.core.errors import OutputError, UsageError

__all__ = ["StageRecords", "remove_leftovers", "TMP_PREFIX"]

TMP_PREFIX = ".tmp_"  # what murre.core.atomic names its temporary siblings


def _files(path: Path) -> list[Path]:
    """A file, or the finished files under a folder (temporary siblings left out)."""
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file()
                      and not any(part.startswith(TMP_PREFIX) for part in p.relative_to(path).parts))
    return [path] if path.is_file() else []


class StageRecords:
    """The records of a sequence of stages in one JSON file (``{**header, "stages": {name: record}}``).

    ``root``: output paths are recorded relative to it (a moved work folder keeps its cache).  ``version``:
    the file's format; a file of another version is not read (every stage runs once).  ``force``: stage
    names to run whatever their record says.  ``readonly``: nothing is written and a stage that has to run
    is an :class:`OutputError`.  ``prefix``: the log tag (``[prefix] stage: ...``; default ``[stage] ...``).
    """

    def __init__(self, path: Path | str, root: Path | str, *, log: Callable[[str], None] = print,
                 version: int | None = None, force: Iterable[str] = (), chained: bool = False,
                 readonly: bool = False, prefix: str | None = None, legacy_outputs: bool = False):
        self.path, self.root = Path(path), Path(root)
        self.log, self.version, self.force = log, version, set(force)
        self.chained, self.readonly, self.prefix = chained, readonly, prefix
        self.legacy_outputs = legacy_outputs
        doc = read_json(self.path)
        doc = doc if isinstance(doc, dict) else {}
        if version is not None and doc.get("version") != version:
            doc = {}
        self.previous: dict = doc  # the file as the last run left it (empty when missing, unreadable or old)
        self.records: dict[str, dict] = dict(doc.get("stages") or {}) if isinstance(doc.get("stages"), dict) else {}
        self.header: dict = {}  # written beside the records (version, config, ...)
        self.ran: list[str] = []  # stages (re)computed by this run, in order
        self.current: dict[str, dict] = {}  # stages done by this run (computed or reused)
        self._touched = False

    # -------------------------------------------------------------------------------- paths and logging
    def rel(self, path: Path | str) -> str:
        try:
            return Path(path).relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def _tag(self, stage: str) -> str:
        return f"[{self.prefix}] {stage}:" if self.prefix else f"[{stage}]"

    # -------------------------------------------------------------------------------- reuse or run
    def _latest(self, key: str) -> dict | None:
        """The record of output ``key`` by the stage that wrote it last (records are kept in write order)."""
        found = None
        for rec in self.records.values():
            outs = rec.get("outputs")
            if isinstance(outs, dict) and key in outs:
                found = outs[key]
        return found

    def reason(self, stage: str, fp: str, outputs: Sequence[Path | str] = ()) -> str | None:
        """Why ``stage`` has to run (one phrase), or None when its record and outputs let it be reused."""
        if not self.previous.get("stages"):
            return "first run"
        if stage in self.force:
            return "forced (force=...)"
        if self.chained and self.ran:
            return f"the {self.ran[-1]} stage before it ran"
        rec = self.records.get(stage)
        if not rec:
            return "no record of a finished run"
        if rec.get("fingerprint") != fp:
            return "options or inputs changed"
        if not rec.get("finished", self.legacy_outputs):
            return "it did not finish"
        outs = rec.get("outputs")
        if outs is None:
            if not self.legacy_outputs:
                return "its record has no outputs"
            for o in map(Path, outputs):  # a record of an earlier version: the outputs must exist (as it checked)
                if not o.exists():
                    return f"{o} is missing"
            return None
        for o in map(Path, outputs):
            key = self.rel(o)
            inside = [k for k in outs if k.startswith(key + "/")]
            if inside or o.is_dir():  # a folder: the files recorded under it
                if not o.is_dir():
                    return f"{o} is missing"
                whys = (self._file_reason(self.root / k, self._latest(k)) for k in inside)
            else:
                whys = (self._file_reason(o, self._latest(key)),)
            why = next((w for w in whys if w), None)
            if why:
                return why
        return None

    def _file_reason(self, path: Path, record: dict | None) -> str | None:
        if not path.exists():
            return f"{path} is missing"
        if not record_matches(path, record):
            return f"{path} is not the file this stage wrote (replaced, truncated or emptied since)"
        mtime = path.stat().st_mtime_ns
        if record is not None and record.get("mtime_ns") != mtime:  # the same content (its hash): next time
            record["mtime_ns"] = mtime                                # the size and mtime suffice again
            self._touched = True
        return None

    def fresh(self, stage: str, fp: str, outputs: Sequence[Path | str] = ()) -> bool:
        """Whether ``stage`` can be reused; when not, log why (one line, except on a first run) and check
        that it can be written."""
        self._touched = False
        why = self.reason(stage, fp, outputs)
        if why is None:
            rec = self.records[stage]
            if rec.get("outputs") is None and outputs:  # an earlier version's record: its outputs from now on
                rec["outputs"] = self._record(outputs)
                self._touched = True
            if self._touched:
                self.save()
            return True
        if why != "first run":
            self.log(f"{self._tag(stage)} recomputing: {why}")
        if self.readonly:
            raise OutputError(f"{self.root}: the work folder is read-only but the {stage} stage has to run "
                              f"({why}); use a writable work_dir=PATH")
        self.ran.append(stage)
        return False

    def require(self, stage: str) -> None:
        """A stage that runs without :meth:`fresh` (its own per-item cache) marks itself run."""
        if self.readonly:
            raise OutputError(f"{self.root}: the work folder is read-only but the {stage} stage has to run "
                              f"(not finished, options or inputs changed); use a writable work_dir=PATH")
        if stage not in self.ran:
            self.ran.append(stage)

    @contextlib.contextmanager
    def running(self, stage: str, outputs: Sequence[Path | str] = (), need_bytes: int = 0) -> Iterator[None]:
        """The body of a stage that runs: an OS error writing (disk full, read-only, permissions) becomes one
        line naming the file (the stage's first output when the error names none), and so does a library's
        generic error while the disk is full (COLMAP's SQLite "database or disk is full")."""
        where = Path(outputs[0]) if outputs else self.root
        try:
            yield
        except UsageError:
            raise
        except OSError as e:
            if e.errno in OUTPUT_ERRNOS and not isinstance(e, FileNotFoundError):
                raise OutputError(os_error_message(e, e.filename or where, "cannot write") +
                                  f" in the {stage} stage") from None
            raise
        except (RuntimeError, ValueError, MemoryError) as e:
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            if _disk_full(msg) or _nearly_full(where, need_bytes):
                raise OutputError(f"{where}: cannot write (No space left on device) in the {stage} stage "
                                  f"({msg}); free some space or use another work_dir=PATH") from None
            raise

    # -------------------------------------------------------------------------------- records
    def _record(self, outputs: Sequence[Path | str]) -> dict:
        return {self.rel(f): file_record(f) for o in outputs for f in _files(Path(o))}

    def done(self, stage: str, fp: str, seconds: float, outputs: Sequence[Path | str] = (), cached: bool = False,
             **extra) -> dict:
        """Record ``stage`` as finished (``cached``: reused; its previous record is kept, with this run's
        wall time) and write the records.  Returns the record."""
        prev = self.records.get(stage, {})
        if cached:
            rec = {**prev, "fingerprint": fp, "cached": True, "finished": True, "wall_seconds": seconds, **extra}
            rec.setdefault("seconds", seconds)
        else:
            rec = {"fingerprint": fp, "seconds": seconds, "cached": False, "finished": True,
                   "outputs": self._record(outputs), **extra}
            self.records.pop(stage, None)  # kept in write order (see _latest)
        self.records[stage] = rec
        self.current[stage] = rec
        self.save()
        return rec

    def forget(self, stage: str) -> None:
        """Drop a stage's record (it is about to rewrite what it recorded)."""
        if self.records.pop(stage, None) is not None:
            self.save()

    def recorded_outputs(self, stage: str) -> list[Path]:
        """The files ``stage``'s record says it wrote (those the project may remove: it wrote them)."""
        outs = (self.records.get(stage) or {}).get("outputs") or {}
        return [self.root / k for k in outs]

    def save(self, **extra) -> None:
        if self.readonly:
            return
        doc = {**self.header, **extra, "stages": self.records}
        if self.version is not None:
            doc = {"version": self.version, **doc}
        atomic_json(self.path, doc)


def _disk_full(msg: str) -> bool:
    m = msg.lower()
    return "disk is full" in m or "no space left" in m or "disk full" in m


def _nearly_full(path: Path, need_bytes: int) -> bool:
    free = free_bytes(path)
    return free is not None and free < max(int(need_bytes), 1 << 20)


def remove_leftovers(roots: Iterable[Path | str], recursive: Sequence[Path | str] = ()) -> int:
    """Remove the temporary files / folders (``.tmp_*``) a run that died left in ``roots`` (and under the
    folders in ``recursive``); returns how many."""
    n = 0
    deep = {Path(r) for r in recursive}
    for root in [*map(Path, roots), *deep]:
        if not root.is_dir():
            continue
        for p in list(root.rglob(TMP_PREFIX + "*") if root in deep else root.glob(TMP_PREFIX + "*")):
            try:
                shutil.rmtree(p) if p.is_dir() else p.unlink()
                n += 1
            except OSError:
                pass
    return n

