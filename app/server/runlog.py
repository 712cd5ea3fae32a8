"""Run logs: every (decimated) tick of a live run, written incrementally as CSV with JSON metadata.

The control loop only hands rows to ``RunRecorder.append``: a bounded queue, never a blocking call
(a full queue drops the row and counts it). A writer thread formats and appends them to
``<runs>/<run_id>.csv`` and flushes a few times per second, so a killed server leaves a readable file
that holds everything up to the last flush (at most one partial last line, which
``complete_csv_bytes`` drops). The writer ends the recording by itself on an error (disk full,
read-only folder) or when a cap (:class:`RunLimits`) is reached; it then sets ``ended`` and the loop
closes the recording at its next tick. The metadata always tells what happened: ``status``,
``rows``, ``dropped_rows``, ``bytes``, ``stopped_utc``, ``ended`` and ``error``.

Run ids are generated here and checked against one pattern before any path is built from them.
:class:`RunStore` keeps an index of the folder (re-read only when the folder changes), lists
unreadable metadata files as broken instead of failing (whatever a file holds: nothing it contains makes
an error), refuses files that lead, through symlinks, out of its folder, and applies the retention limits.
A start refused by a full disk leaves none of its files behind. CSV downloads stream from disk
(``csv_stream``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import queue
import re
import secrets
import shutil
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any, Literal, NamedTuple

import numpy as np

from app.errors import InputError, StorageError, UnknownNameError
from app.server.columns import Column

RUN_ID_PATTERN = re.compile(r"^run-\d{8}-\d{6}-[0-9a-f]{6}$")
FLUSH_S = 0.25
#: Rows the loop may hand over before the writer takes them (5 s at 1 kHz); beyond, rows are dropped.
QUEUE_ROWS = 5000
MIB = 1024 * 1024
#: The longest note a run may carry (the API refuses longer ones; exports cut a longer one from a file).
MAX_NOTE_CHARS = 200
#: Bytes per chunk when a CSV is streamed from disk.
CHUNK_BYTES = 64 * 1024
RunStatus = Literal["recording", "stopped", "capped", "error", "interrupted"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunLimits:
    """Limits of recordings (``serve`` flags set them).

    Attributes:
        max_bytes: a recording ends by itself when its CSV reaches this size.
        max_duration_s: ... or after this long [s, wall clock].
        min_free_bytes: a recording does not start when the data folder has less free space.
        keep_runs: retention: at most this many runs are kept (the oldest are deleted at a start).
        keep_bytes: retention: at most this many bytes of runs are kept.
    """

    max_bytes: int = 200 * MIB
    max_duration_s: float = 3600.0
    min_free_bytes: int = 256 * MIB
    keep_runs: int = 500
    keep_bytes: int = 5 * 1024 * MIB

    def __post_init__(self) -> None:
        for name in ("max_bytes", "min_free_bytes", "keep_runs", "keep_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputError(f"{name} must be an integer >= 0, got {value!r}")
        if not (isinstance(self.max_duration_s, int | float) and 0.0 < self.max_duration_s < float("inf")):
            raise InputError(f"max_duration_s must be a finite time > 0 s, got {self.max_duration_s!r}")
        if self.keep_runs < 1:
            raise InputError("keep_runs must be at least 1 (the run being recorded)")


def new_run_id() -> str:
    return f"run-{datetime.now(timezone.utc):%Y%m%d-%H%M%S}-{secrets.token_hex(3)}"


def check_run_id(run_id: str) -> str:
    """Return run_id if it has the form of our ids (so it is safe in a path), else InputError."""
    if not isinstance(run_id, str) or not RUN_ID_PATTERN.fullmatch(run_id):
        raise InputError("not a run id (expected run-YYYYMMDD-HHMMSS-xxxxxx)")
    return run_id


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def reason_of(exc: OSError) -> str:
    """An OSError without its path (error messages never carry server paths)."""
    return exc.strerror or type(exc).__name__


class BrokenRun(NamedTuple):
    """A metadata file that cannot be read as a run (listed, never served)."""

    name: str
    reason: str


class _Entry(NamedTuple):
    mtime_ns: int
    size: int
    meta: dict[str, Any] | None
    problem: str | None


class RunStore:
    """The folder of run logs: list, locate, read, mark and prune them.

    Args:
        folder: the runs folder (created).
        limits: the retention limits applied by ``prune``.
    """

    def __init__(self, folder: Path, limits: RunLimits | None = None) -> None:
        self.folder = folder
        self.limits = limits or RunLimits()
        self.folder.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._index: dict[str, _Entry] = {}
        self._folder_mtime_ns = -1

    def csv_path(self, run_id: str) -> Path:
        return self.folder / f"{check_run_id(run_id)}.csv"

    def meta_path(self, run_id: str) -> Path:
        return self.folder / f"{check_run_id(run_id)}.json"

    def exports_of(self, run_id: str) -> list[Path]:
        """The cached exports of a run (app.server.artefacts keeps them in ``exports/``)."""
        return list((self.folder / "exports").glob(f"{check_run_id(run_id)}.*"))

    def ensure_folder(self) -> None:
        """Make the runs folder again if it was deleted while the server ran (by hand, or with the whole
        data folder): its runs are gone, and the next recording goes into the new folder.

        Raises:
            StorageError: it cannot be made (a read-only or vanished parent).
        """
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"the runs folder is gone and cannot be made again: {reason_of(exc)}") from exc

    # -- the index ---------------------------------------------------------------------------------
    def _refresh(self) -> None:
        """Bring the index up to date: names only when the folder changed, each file when it changed."""
        try:
            mtime = self.folder.stat().st_mtime_ns
        except FileNotFoundError:  # deleted under the server: no run is left, and the folder is made again
            self.ensure_folder()
            mtime = self.folder.stat().st_mtime_ns
        if mtime != self._folder_mtime_ns:
            names = {p.stem for p in self.folder.glob("run-*.json") if RUN_ID_PATTERN.fullmatch(p.stem)}
            for gone in set(self._index) - names:
                del self._index[gone]
            for name in names - set(self._index):
                self._index[name] = _Entry(-1, -1, None, None)
            self._folder_mtime_ns = mtime
        for run_id in list(self._index):
            self._reload(run_id)

    def _reload(self, run_id: str) -> _Entry | None:
        path = self.folder / f"{run_id}.json"
        try:
            st = path.stat()
        except FileNotFoundError:
            self._index.pop(run_id, None)
            return None
        entry = self._index.get(run_id)
        if entry is not None and (entry.mtime_ns, entry.size) == (st.st_mtime_ns, st.st_size):
            return entry
        meta, problem = read_meta_file(self, path, run_id)
        entry = _Entry(st.st_mtime_ns, st.st_size, meta if problem is None else None, problem)
        self._index[run_id] = entry
        return entry

    def listing(self) -> tuple[list[dict[str, Any]], list[BrokenRun]]:
        """Metadata of every readable run (newest first) and the metadata files that are broken."""
        with self._lock:
            self._refresh()
            runs, broken = [], []
            for run_id in sorted(self._index, reverse=True):
                entry = self._index[run_id]
                if entry.meta is not None:
                    runs.append(entry.meta)
                elif entry.problem is not None:
                    broken.append(BrokenRun(f"{run_id}.json", entry.problem))
            return runs, broken

    def meta(self, run_id: str) -> dict[str, Any]:
        """One run's metadata.

        Raises:
            InputError: not a run id. UnknownNameError: no such run (other runs are not listed).
            StorageError: its metadata file is broken.
        """
        check_run_id(run_id)
        with self._lock:
            entry = self._reload(run_id)
        if entry is None:
            raise UnknownNameError("run", run_id, ["see GET /api/runs"])
        if entry.meta is None:
            raise StorageError(f"the metadata of {run_id} cannot be used: {entry.problem}")
        return dict(entry.meta)

    def checked_stat(self, path: Path) -> os.stat_result:
        """The stat of a file of this folder, refusing one that is, through symlinks, outside it.

        Raises:
            OSError: it does not exist, or leads out of the folder (EACCES, "outside the data folder").
        """
        real = path.resolve()
        if not real.is_relative_to(self.folder.resolve()):
            raise OSError(errno.EACCES, "a symlink that leads out of the data folder")
        return real.stat()

    def csv_stream(self, run_id: str) -> tuple[int, Iterator[bytes]]:
        """The CSV up to its last complete line, as (length, chunks read from disk as they are sent).

        Raises:
            InputError, UnknownNameError, StorageError: as meta; StorageError: the CSV cannot be read.
        """
        self.meta(run_id)
        path = self.csv_path(run_id)
        try:
            self.checked_stat(path)
            f = path.open("rb")
        except OSError as exc:  # metadata without its CSV (deleted by hand), or a link out of the folder
            raise StorageError(f"the log of {run_id} cannot be read: {reason_of(exc)}") from exc
        try:
            length = _complete_length(f)
        except OSError as exc:
            f.close()
            raise StorageError(f"the log of {run_id} cannot be read: {reason_of(exc)}") from exc

        def chunks() -> Iterator[bytes]:
            with f:
                left = length
                while left > 0:
                    chunk = f.read(min(CHUNK_BYTES, left))
                    if not chunk:
                        return
                    left -= len(chunk)
                    yield chunk

        return length, chunks()

    def complete_csv_bytes(self, run_id: str) -> bytes:
        """The CSV up to its last complete line (a killed writer may leave a partial one)."""
        self.meta(run_id)
        try:
            self.checked_stat(self.csv_path(run_id))
            data = self.csv_path(run_id).read_bytes()
        except OSError as exc:  # metadata without its CSV (deleted by hand), or a link out of the folder
            raise StorageError(f"the log of {run_id} cannot be read: {reason_of(exc)}") from exc
        end = data.rfind(b"\n")
        return data[: end + 1] if end >= 0 else b""

    # -- changes -----------------------------------------------------------------------------------
    def mark_interrupted(self, run_id: str, reason: str) -> dict[str, Any] | None:
        """Close the metadata of a run whose process died mid-recording: rows from the CSV, the reason.

        Returns:
            The metadata written, or None when the run's files cannot be read or written (logged).
        """
        path = self.meta_path(run_id)
        try:
            self.checked_stat(path)
            self.checked_stat(self.csv_path(run_id))
            meta = json.loads(path.read_text())
            if not isinstance(meta, dict) or meta.get("stopped_utc"):
                return None  # broken, or its writer did finish it
            data = self.csv_path(run_id).read_bytes()
            rows = max(data.count(b"\n") - 1, 0)  # complete lines minus the header
            meta.update(
                status="interrupted", stopped_utc=utc_now(), ended=reason, rows=rows, bytes=data.rfind(b"\n") + 1
            )
            write_json_atomic(path, meta)
        except (OSError, ValueError, RecursionError) as exc:
            log.warning("could not mark %s as interrupted: %s", run_id, type(exc).__name__)
            return None
        return dict(meta)

    def prune(self, keep: str | None = None) -> list[str]:
        """Delete the oldest runs beyond the retention limits (never ``keep``); returns the ids deleted."""
        with self._lock:
            self._refresh()
            ids = sorted(self._index, reverse=True)  # newest first (ids start with the UTC time)

        def size(run_id: str) -> int:
            with contextlib.suppress(OSError):
                return self.csv_path(run_id).stat().st_size
            return 0

        kept = 1 if keep in ids else 0  # the run being recorded always stays, and counts first
        total = size(keep) if keep in ids else 0
        deleted = []
        for run_id in ids:
            if run_id == keep:
                continue
            total += size(run_id)
            if kept < self.limits.keep_runs and total <= self.limits.keep_bytes:
                kept += 1
                continue
            for path in (self.csv_path(run_id), self.meta_path(run_id), *self.exports_of(run_id)):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
            deleted.append(run_id)
        if deleted:
            log.info("retention: deleted %d old runs", len(deleted))
        return deleted


def read_meta_file(store: RunStore, path: Path, run_id: str) -> tuple[dict[str, Any] | None, str | None]:
    """(metadata, None), or (None, why it cannot be used): never raises, whatever the file holds.

    A link out of the data folder is refused; a file that does not parse (bad UTF-8, not JSON, nested
    too deeply for the parser: RecursionError, too large a number) is broken, not an error.
    """
    try:
        store.checked_stat(path)
        meta = json.loads(path.read_bytes())
    except OSError as exc:
        return None, f"unreadable: {reason_of(exc)}"
    except RecursionError:
        return None, "not JSON that can be read: nested too deeply"
    except (ValueError, MemoryError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        return None, f"not JSON: {str(exc)[:200]}"
    problem = _check_meta(run_id, meta)
    return (meta, None) if problem is None else (None, problem)


def _complete_length(f: IO[bytes]) -> int:
    """The length of an open file up to (and with) its last newline, read backwards from its end."""
    end = f.seek(0, os.SEEK_END)
    pos = end
    while pos > 0:
        step = min(CHUNK_BYTES, pos)
        f.seek(pos - step)
        block = f.read(step)
        newline = block.rfind(b"\n")
        if newline >= 0:
            f.seek(0)
            return pos - step + newline + 1
        pos -= step
    f.seek(0)
    return 0


#: How deep a metadata file may nest (ours: 3); deeper ones are listed as broken, never served.
MAX_META_DEPTH = 16


def _depth(value: Any) -> int:
    """How deeply a parsed JSON value nests (iteratively: no recursion, whatever its depth)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            if depth <= MAX_META_DEPTH:  # no need to look further down
                stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def _check_meta(run_id: str, meta: Any) -> str | None:
    """Why a parsed metadata file cannot be served (None: it can)."""
    if not isinstance(meta, dict):
        return "not a JSON object"
    if _depth(meta) > MAX_META_DEPTH:
        return f"nested deeper than {MAX_META_DEPTH} levels"
    if meta.get("run_id") != run_id:
        return "its run_id does not match its file name"
    types: dict[str, tuple[type, ...]] = {
        "started_utc": (str,),
        "stopped_utc": (str, type(None)),
        "decimation": (int,),
        "rows": (int,),
        "dropped_rows": (int,),
        "note": (str,),
        "columns": (list,),
    }
    for key, allowed in types.items():
        if key in meta and (isinstance(meta[key], bool) or not isinstance(meta[key], allowed)):
            return f"field {key!r} has the wrong type"
    if "columns" in meta and not all(_is_column(c) for c in meta["columns"]):
        return "field 'columns' has the wrong type"
    return None


#: Spaces kept at the end of a metadata file, so that its final version can be written over it in
#: place when the disk is full (JSON ignores trailing whitespace).
META_RESERVE_BYTES = 1024


def _is_column(c: Any) -> bool:
    """A column entry: {name, unit, description} strings, or a bare name (logs written before units)."""
    if isinstance(c, str):
        return True
    return isinstance(c, dict) and all(isinstance(c.get(k), str) for k in ("name", "unit", "description"))


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write a metadata file: a new file moved into place; on a full disk, over the old one in place.

    Raises:
        OSError: neither worked (a read-only folder, or a disk full before the first version).
    """
    text = json.dumps(data, indent=1).encode()
    tmp = path.with_suffix(".json.tmp")
    try:
        tmp.write_bytes(text + b" " * META_RESERVE_BYTES)
        os.replace(tmp, path)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        with contextlib.suppress(OSError):
            tmp.unlink()
        with path.open("r+b") as f:  # the blocks of the old version are reused: nothing to allocate
            size = f.seek(0, os.SEEK_END)
            if len(text) > size:
                raise
            f.seek(0)
            f.write(text + b" " * (size - len(text)))


class RunRecorder:
    """Writes one run: header and metadata at start, rows from a bounded queue, final metadata at the end.

    Args:
        store: the runs folder.
        columns: the CSV columns (app.server.columns.Column): the header, and ``columns`` in the metadata.
        meta: extra metadata (note, load, model hash).
        decimation: every how many ticks the loop appends a row (only recorded here).
        limits: size and duration caps, free space needed to start.

    Raises:
        InputError: a bad decimation. StorageError: less free space than limits.min_free_bytes.
        OSError: the files cannot be created.
    """

    def __init__(
        self,
        store: RunStore,
        columns: Sequence[Column],
        meta: dict[str, Any],
        decimation: int = 1,
        limits: RunLimits | None = None,
    ) -> None:
        if isinstance(decimation, bool) or not isinstance(decimation, int) or not 1 <= decimation <= 1000:
            raise InputError(f"decimation must be an integer in [1, 1000], got {decimation!r}")
        self.store = store
        self.limits = limits or store.limits
        store.ensure_folder()
        free = shutil.disk_usage(store.folder).free
        if free < self.limits.min_free_bytes:
            raise StorageError(
                f"only {free / MIB:.0f} MiB free in the data folder; a recording needs "
                f"{self.limits.min_free_bytes / MIB:.0f} MiB"
            )
        self.run_id = new_run_id()
        self.columns = tuple(c.name for c in columns)
        self.decimation = decimation
        self.rows_written = 0
        self.bytes_written = 0
        #: Why the writer ended the recording by itself ("write error: ...", "size cap", ...); None while it runs.
        self.ended: str | None = None
        self.error: str | None = None
        self.done = False
        self._queue: queue.Queue[np.ndarray] = queue.Queue(maxsize=QUEUE_ROWS)
        self._dropped = 0
        self._stop = threading.Event()
        self._stop_reason = "stopped"
        self._log_deleted = False  # its CSV was deleted under the writer (see _flush)
        self._ended_before_stop = False  # the writer had ended it by itself when it was asked to stop
        self._meta: dict[str, Any] = {
            "run_id": self.run_id,
            "status": "recording",
            "started_utc": utc_now(),
            "stopped_utc": None,
            "decimation": decimation,
            "columns": [c.as_dict() for c in columns],
            "rows": 0,
            "dropped_rows": 0,
            "bytes": 0,
            "ended": None,
            "error": None,
            "max_bytes": self.limits.max_bytes,
            "max_duration_s": self.limits.max_duration_s,
            **meta,
        }
        header = ",".join(self.columns) + "\n"
        self._csv = store.csv_path(self.run_id).open("w", buffering=1 << 16)
        try:
            self._csv.write(header)
            self._csv.flush()
            self.bytes_written = len(header)
            write_json_atomic(store.meta_path(self.run_id), self._meta)
        except OSError:  # a full disk: the run never started, so none of its files stays behind
            with contextlib.suppress(OSError):
                self._csv.close()
            meta_path = store.meta_path(self.run_id)
            for path in (store.csv_path(self.run_id), meta_path, meta_path.with_suffix(".json.tmp")):
                with contextlib.suppress(OSError):
                    path.unlink()
            raise
        self._started = time.monotonic()
        self._thread = threading.Thread(target=self._writer, name=f"runlog-{self.run_id}", daemon=True)
        self._thread.start()

    def append(self, row: np.ndarray) -> None:
        """Queue one row (called from the control loop: never blocks; a full queue drops the row)."""
        try:
            self._queue.put_nowait(row)
        except queue.Full:
            self._dropped += 1

    def stop(self, reason: str = "stopped") -> int:
        """Ask the writer to finish (never blocks: safe in the control loop); returns the rows it got in all."""
        total = self.rows_written + self._queue.qsize()
        self._ended_before_stop = self.ended is not None
        self._stop_reason = reason
        self._stop.set()
        return total

    @property
    def failed_after_stop(self) -> bool:
        """Its writer finished with an error that came after it was asked to stop (the last rows could not
        be written, or its log had been deleted), which no one was told of while it recorded."""
        return self.done and self.error is not None and not self._ended_before_stop

    def join(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Wait until the file and its metadata are complete; return the final metadata."""
        self._thread.join(timeout=timeout_s)
        return dict(self._meta)

    # -- the writer thread -------------------------------------------------------------------------
    def _writer(self) -> None:
        status: RunStatus = "stopped"
        try:
            with contextlib.suppress(OSError):
                self.store.prune(keep=self.run_id)  # retention, in the background
            status = self._write_rows()
        except OSError as exc:
            self.error = reason_of(exc)
            status = "error"
            self.ended = f"write error: {self.error}"
            log.warning("recording %s ended by a write error: %s", self.run_id, self.error)
        finally:
            with contextlib.suppress(OSError):  # the buffer may not fit on a full disk
                self._csv.close()
            if status == "error":
                self._count_rows_on_disk()
            self._finish(status)

    def _count_rows_on_disk(self) -> None:
        """After a write error: the rows that really are in the file (buffered ones were lost)."""
        try:
            data = self.store.csv_path(self.run_id).read_bytes()
        except OSError:
            return
        lost = self.rows_written - max(data.count(b"\n") - 1, 0)
        self.rows_written -= lost
        self._dropped += lost
        self.bytes_written = data.rfind(b"\n") + 1

    def _write_rows(self) -> RunStatus:
        last_flush = time.monotonic()
        limits = self.limits
        while True:
            stopping = self._stop.is_set()
            try:
                row = self._queue.get(timeout=0 if stopping else FLUSH_S)
            except queue.Empty:
                if stopping:
                    self._flush()
                    return "stopped"
            else:
                line = ",".join(f"{v:.6g}" for v in row) + "\n"
                self._csv.write(line)
                self.rows_written += 1
                self.bytes_written += len(line)
            now = time.monotonic()
            if now - last_flush >= FLUSH_S:
                self._flush()
                self._meta.update(rows=self.rows_written, dropped_rows=self._dropped, bytes=self.bytes_written)
                write_json_atomic(self.store.meta_path(self.run_id), self._meta)
                last_flush = now
            if self.bytes_written >= limits.max_bytes:
                self.ended = f"size cap ({limits.max_bytes} bytes)"
            elif now - self._started >= limits.max_duration_s:
                self.ended = f"duration cap ({limits.max_duration_s:g} s)"
            if self.ended is not None and not stopping:
                self._flush()
                return "capped"

    def _flush(self) -> None:
        """Flush the CSV, then raise if it is no longer the file being written (deleted by hand, or with the
        whole data folder): its rows would go nowhere, and metadata written now would list a run without its
        log.

        Raises:
            OSError: a write error, or the log was deleted or replaced.
        """
        self._csv.flush()
        try:
            here = os.path.samestat(os.fstat(self._csv.fileno()), os.stat(self.store.csv_path(self.run_id)))
        except FileNotFoundError:
            here = False
        if not here:
            self._log_deleted = True
            raise OSError(errno.ENOENT, "its log was deleted")

    def _finish(self, status: RunStatus) -> None:
        self._dropped += self._queue.qsize()  # handed over but never written
        self._meta.update(
            status=status,
            rows=self.rows_written,
            dropped_rows=self._dropped,
            bytes=self.bytes_written,
            stopped_utc=utc_now(),
            ended=self.ended or self._stop_reason,
            error=self.error,
        )
        if self._log_deleted:  # and its metadata goes too: the list would offer a run without its log
            with contextlib.suppress(OSError):
                self.store.meta_path(self.run_id).unlink()
            log.warning("recording %s ended: its log was deleted", self.run_id)
            self.done = True
            return
        try:
            write_json_atomic(self.store.meta_path(self.run_id), self._meta)
        except OSError as exc:
            log.warning("the final metadata of %s could not be written: %s", self.run_id, reason_of(exc))
        self.done = True
