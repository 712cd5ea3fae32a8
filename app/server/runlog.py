"""Run logs: every (decimated) tick of a live run, written incrementally as CSV with JSON metadata.

The control loop only hands rows to ``RunRecorder.append`` (a queue put); a writer thread formats
and appends them to ``<runs>/<run_id>.csv`` and flushes a few times per second, so a killed server
leaves a readable file that holds everything up to the last flush (at most one partial last line,
which ``read_rows`` drops). Run ids are generated here and checked against one pattern before any
path is built from them.
"""

from __future__ import annotations

import json
import os
import queue
import re
import secrets
import threading
import time
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import InputError, UnknownNameError

RUN_ID_PATTERN = re.compile(r"^run-\d{8}-\d{6}-[0-9a-f]{6}$")
FLUSH_S = 0.25


def new_run_id() -> str:
    return f"run-{datetime.now(timezone.utc):%Y%m%d-%H%M%S}-{secrets.token_hex(3)}"


def check_run_id(run_id: str) -> str:
    """Return run_id if it has the form of our ids (so it is safe in a path), else InputError."""
    if not isinstance(run_id, str) or not RUN_ID_PATTERN.fullmatch(run_id):
        raise InputError(f"{run_id!r} is not a run id (expected run-YYYYMMDD-HHMMSS-xxxxxx)")
    return run_id


class RunStore:
    """The folder of run logs: list, locate and read them."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)

    def csv_path(self, run_id: str) -> Path:
        return self.folder / f"{check_run_id(run_id)}.csv"

    def meta_path(self, run_id: str) -> Path:
        return self.folder / f"{check_run_id(run_id)}.json"

    def list(self) -> list[dict[str, Any]]:
        """Metadata of every run, newest first."""
        runs = []
        for path in sorted(self.folder.glob("run-*.json"), reverse=True):
            if not RUN_ID_PATTERN.fullmatch(path.stem):
                continue
            try:
                runs.append(json.loads(path.read_text()))
            except (OSError, ValueError):
                continue
        return runs

    def meta(self, run_id: str) -> dict[str, Any]:
        path = self.meta_path(run_id)
        if not path.is_file():
            raise UnknownNameError("run", run_id, [r["run_id"] for r in self.list()][:20])
        meta: dict[str, Any] = json.loads(path.read_text())
        return meta

    def complete_csv_bytes(self, run_id: str) -> bytes:
        """The CSV up to its last complete line (a killed writer may leave a partial one)."""
        self.meta(run_id)
        data = self.csv_path(run_id).read_bytes()
        end = data.rfind(b"\n")
        return data[: end + 1] if end >= 0 else b""


class RunRecorder:
    """Writes one run: header and metadata at start, rows from a queue, final metadata at stop."""

    def __init__(self, store: RunStore, columns: Sequence[str], meta: dict[str, Any], decimation: int = 1) -> None:
        if not isinstance(decimation, int) or not 1 <= decimation <= 1000:
            raise InputError(f"decimation must be an integer in [1, 1000], got {decimation!r}")
        self.store = store
        self.run_id = new_run_id()
        self.columns = tuple(columns)
        self.decimation = decimation
        self.rows_written = 0
        self._queue: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=200_000)
        self._dropped = 0
        self._meta = {
            "run_id": self.run_id,
            "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "stopped_utc": None,
            "decimation": decimation,
            "columns": list(self.columns),
            "rows": 0,
            "dropped_rows": 0,
            **meta,
        }
        self._csv = store.csv_path(self.run_id).open("w", buffering=1 << 16)
        self._csv.write(",".join(self.columns) + "\n")
        self._csv.flush()
        self._write_meta()
        self._thread = threading.Thread(target=self._writer, name=f"runlog-{self.run_id}", daemon=True)
        self._thread.start()

    def _write_meta(self) -> None:
        path = self.store.meta_path(self.run_id)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self._meta, indent=1))
        os.replace(tmp, path)

    def append(self, row: np.ndarray) -> None:
        """Queue one row (called from the control loop: never blocks)."""
        try:
            self._queue.put_nowait(row)
        except queue.Full:
            self._dropped += 1

    def _writer(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                row = self._queue.get(timeout=FLUSH_S)
            except queue.Empty:
                row = ...  # type: ignore[assignment]
            if row is None:
                break
            if row is not ...:
                self._csv.write(",".join(f"{v:.6g}" for v in row) + "\n")
                self.rows_written += 1
            if time.monotonic() - last_flush >= FLUSH_S:
                self._csv.flush()
                self._meta.update(rows=self.rows_written, dropped_rows=self._dropped)
                self._write_meta()
                last_flush = time.monotonic()
        self._csv.flush()
        self._csv.close()
        self._meta.update(
            rows=self.rows_written,
            dropped_rows=self._dropped,
            stopped_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        )
        self._write_meta()

    def stop(self) -> int:
        """Ask the writer to finish (never blocks: safe in the control loop); returns the rows queued in all."""
        total = self.rows_written + self._queue.qsize()
        self._queue.put(None)
        return total

    def join(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Wait until the file and its metadata are complete; return the final metadata."""
        self._thread.join(timeout=timeout_s)
        return dict(self._meta)
