"""A sweep's folder: the journal of finished cases, which makes a sweep resumable, and its results file.

Each finished case is appended to ``rows.jsonl`` as one JSON line (floats written exactly) the moment
it arrives, so a killed sweep loses at most the cases in flight; a rerun reads the journal and runs
only the cases without a row. A line cut short by the kill is dropped. At the end the rows of the
spec's cases, in the spec's order, are written to ``results.parquet`` (with pyarrow: typed columns,
nulls for metrics a case does not have, readable by pandas, polars and DuckDB) or, where pyarrow is not
installed (the local engine needs no extra), to ``results.csv``. A lock file keeps two sweeps from
writing into one folder at once.
"""

from __future__ import annotations

import csv
import fcntl
import importlib.util
import json
import logging
import os
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from app.errors import StorageError
from app.sweep.spec import PARAMETERS

logger = logging.getLogger(__name__)

JOURNAL_NAME = "rows.jsonl"
LOCK_NAME = ".sweep.lock"
RESULTS_STEM = "results"
#: The first columns of the results, in order; the metrics follow in the order the rows give them.
HEAD_COLUMNS = ("case_id", "status", "error", *PARAMETERS, "tail_s")

Row = dict[str, Any]


def results_format() -> str:
    """ "parquet" where pyarrow is installed, else "csv"."""
    return "parquet" if importlib.util.find_spec("pyarrow") is not None else "csv"


def columns_of(rows: list[Row]) -> list[str]:
    """HEAD_COLUMNS, then every other key of the rows in the order they first appear."""
    out = dict.fromkeys(HEAD_COLUMNS)
    for row in rows:
        out.update(dict.fromkeys(row))
    return list(out)


class ResultStore:
    """The journal and results of one sweep folder; use as a context manager (it holds the folder's lock).

    Args:
        out: the folder (created if missing).
    """

    def __init__(self, out: str | os.PathLike[str]) -> None:
        self.out = Path(out)
        self.journal_path = self.out / JOURNAL_NAME
        self.rows: dict[str, Row] = {}
        self._lock: IO[str] | None = None
        self._journal: IO[str] | None = None

    def __enter__(self) -> ResultStore:
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            self._lock = (self.out / LOCK_NAME).open("w")
        except OSError as exc:
            raise StorageError(f"cannot write into {self.out}: {exc.strerror or exc}") from exc
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise StorageError(f"another sweep is writing into {self.out}") from None
        self.rows = self._read_journal()
        self._journal = self.journal_path.open("a", encoding="utf-8")
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        for f in (self._journal, self._lock):
            if f is not None:
                f.close()
        self._journal = self._lock = None

    def _read_journal(self) -> dict[str, Row]:
        if not self.journal_path.exists():
            return {}
        data = self.journal_path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end < len(data):  # the last line was cut short (the sweep was killed while writing it)
            logger.warning("%s: dropping a partial last line", self.journal_path)
            with self.journal_path.open("r+b") as f:
                f.truncate(end)
        rows = {}
        for number, line in enumerate(data[:end].splitlines(), start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                rows[row["case_id"]] = row
            except (ValueError, KeyError, TypeError) as exc:
                raise StorageError(f"{self.journal_path}: line {number} is not a sweep row ({exc})") from None
        return rows

    def add(self, row: Row) -> None:
        """Append one finished case to the journal (flushed at once) and to ``rows``."""
        if self._journal is None:
            raise StorageError("the store is not open")
        self._journal.write(json.dumps(row) + "\n")
        self._journal.flush()
        self.rows[row["case_id"]] = row

    def write_results(self, rows: list[Row]) -> Path:
        """Write the rows (one per case, in order) to results.parquet or results.csv; returns its path."""
        fmt = results_format()
        path = self.out / f"{RESULTS_STEM}.{fmt}"
        tmp = path.with_name(f".{path.name}.tmp")
        columns = columns_of(rows)
        try:
            if fmt == "parquet":
                import pyarrow as pa
                import pyarrow.parquet as pq

                table = pa.Table.from_pylist([{c: row.get(c) for c in columns} for row in rows])
                pq.write_table(table, tmp)
            else:
                with tmp.open("w", newline="", encoding="utf-8") as f:
                    writer = csv.DictWriter(f, fieldnames=columns)
                    writer.writeheader()
                    writer.writerows({c: _csv_cell(row.get(c)) for c in columns} for row in rows)
            os.replace(tmp, path)
        except OSError as exc:
            raise StorageError(f"cannot write {path}: {exc.strerror or exc}") from exc
        other = self.out / f"{RESULTS_STEM}.{'csv' if fmt == 'parquet' else 'parquet'}"
        other.unlink(missing_ok=True)  # a stale file of the other format would disagree with this one
        return path


def _csv_cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, list | tuple):
        return json.dumps(list(value))
    return value


def read_results(path: str | os.PathLike[str]) -> list[Row]:
    """The rows of a results file (parquet as written; CSV cells as strings, empty for None)."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        rows: list[Row] = pq.read_table(path).to_pylist()
        return rows
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
