"""The engines that run a sweep's cases: a local process pool (the default) or Dask ``distributed``.

Both run the same function (app.sweep.runner.run_case) in fresh worker processes, so they give the
same rows. ``run_cases`` keeps a bounded window of cases in flight, so a sweep of 100,000 cases
holds a few futures, not 100,000.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import time
from collections.abc import Callable, Iterable
from concurrent.futures.process import BrokenProcessPool
from types import TracebackType
from typing import TYPE_CHECKING, Any

from app.errors import InputError, SweepAbortedError, UnknownNameError

if TYPE_CHECKING:
    from app.sweep.spec import Case

ENGINES = ("local", "dask")
#: Cases in flight per worker: enough that none idles while its next case is sent.
IN_FLIGHT_PER_WORKER = 4
#: How long to wait for a scheduler to answer, and for its first worker to join [s].
CONNECT_TIMEOUT_S = 30.0
FIRST_WORKER_TIMEOUT_S = 300.0
#: How often the worker count of a Dask cluster (which may grow or shrink) is asked again [s].
WORKER_COUNT_REFRESH_S = 2.0
CLUSTER_EXTRA_HINT = "pip install -e '.[cluster]'"


Row = dict[str, Any]
#: What a worker runs per case: (case, data folder) -> row. app.sweep.runner.run_case, or a bench's stand-in.
CaseFunction = Callable[["Case", "str | None"], Row]


class Engine:
    """Runs cases on workers: ``submit`` one, ``wait`` for some, take a ``result``; ``close`` at the end."""

    name: str

    def workers(self) -> int:
        """The number of cases the engine runs at once (its worker processes or threads)."""
        raise NotImplementedError

    def submit(self, case: Case) -> Any:
        raise NotImplementedError

    def wait(self, futures: set[Any]) -> tuple[set[Any], set[Any]]:
        """Block until at least one future is done; return (done, not done)."""
        raise NotImplementedError

    def result(self, future: Any) -> Row:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


class LocalEngine(Engine):
    """A pool of fresh (spawned) processes on this machine; each loads the sweep's CMPs once at start."""

    name = "local"

    def __init__(
        self, workers: int, data: str | None, tasks: list[tuple[float, bool]], function: CaseFunction | None = None
    ) -> None:
        from app.sweep.runner import run_case, warm_worker

        self._n = workers
        self._data = data
        self._run_case = function or run_case
        self._pool = concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=warm_worker, initargs=(data, tasks)
        )

    def workers(self) -> int:
        return self._n

    def submit(self, case: Case) -> concurrent.futures.Future[Row]:
        return self._pool.submit(self._run_case, case, self._data)

    def wait(self, futures: set[Any]) -> tuple[set[Any], set[Any]]:
        done, pending = concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_COMPLETED)
        return set(done), set(pending)

    def result(self, future: concurrent.futures.Future[Row]) -> Row:
        try:
            return future.result()
        except BrokenProcessPool as exc:
            raise SweepAbortedError(f"a worker process died ({exc}); run the sweep again to resume") from None

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def import_distributed() -> Any:
    """The ``distributed`` module, or InputError saying which extra installs it."""
    try:
        import distributed
    except ImportError:
        raise InputError(
            f"--engine dask needs Dask distributed, from the optional extra: {CLUSTER_EXTRA_HINT}"
        ) from None
    return distributed


class DaskEngine(Engine):
    """Dask ``distributed``: a LocalCluster of ``workers`` single-threaded processes, or an existing
    cluster at ``scheduler`` (``tcp://host:8786``). Each worker thread loads its CMPs on its first case.
    """

    name = "dask"

    def __init__(
        self, workers: int, scheduler: str | None, data: str | None, function: CaseFunction | None = None
    ) -> None:
        from app.sweep.runner import run_case

        self._distributed = distributed = import_distributed()
        self._data = data
        self._run_case = function or run_case
        self._cluster = None
        try:
            if scheduler is None:
                self._cluster = distributed.LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address="127.0.0.1:0",
                )
                self._client = distributed.Client(self._cluster)
            else:
                self._client = distributed.Client(scheduler, timeout=CONNECT_TIMEOUT_S)
                self._client.wait_for_workers(1, timeout=FIRST_WORKER_TIMEOUT_S)
        except OSError as exc:  # TimeoutError included: no scheduler there, or no worker joined it
            self.close()
            raise SweepAbortedError(f"Dask cluster at {scheduler or 'a local address'} not usable: {exc}") from None
        self._n, self._counted_at = 0, -WORKER_COUNT_REFRESH_S

    def workers(self) -> int:
        now = time.monotonic()
        if now - self._counted_at >= WORKER_COUNT_REFRESH_S:
            self._n = int(sum(self._client.nthreads().values()))
            self._counted_at = now
        return self._n

    def submit(self, case: Case) -> Any:
        return self._client.submit(self._run_case, case, self._data, key=f"sweep-case-{case.case_id}", pure=False)

    def wait(self, futures: set[Any]) -> tuple[set[Any], set[Any]]:
        done, pending = self._distributed.wait(list(futures), return_when="FIRST_COMPLETED")
        return set(done), set(pending)

    def result(self, future: Any) -> Row:
        try:
            row: Row = future.result()
        except self._distributed.KilledWorker as exc:
            raise SweepAbortedError(
                f"Dask workers died running a case ({exc}); run the sweep again to resume"
            ) from None
        future.release()
        return row

    def close(self) -> None:
        client = getattr(self, "_client", None)
        if client is not None:
            client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_engine(
    name: str,
    workers: int,
    scheduler: str | None,
    data: str | None,
    tasks: list[tuple[float, bool]],
    function: CaseFunction | None = None,
) -> Engine:
    """Start an engine by name (one of ENGINES); its workers run ``function`` (default: run_case)."""
    if name == "local":
        return LocalEngine(workers, data, tasks, function)
    if name == "dask":
        return DaskEngine(workers, scheduler, data, function)
    raise UnknownNameError("engine", name, ENGINES)


def run_cases(engine: Engine, cases: Iterable[Case], on_row: Callable[[Row], None]) -> None:
    """Run every case, at most IN_FLIGHT_PER_WORKER per worker at a time; ``on_row`` each row as it comes."""
    todo = iter(cases)
    pending: set[Any] = set()

    def fill() -> None:
        window = IN_FLIGHT_PER_WORKER * max(engine.workers(), 1)
        while len(pending) < window:
            case = next(todo, None)
            if case is None:
                return
            pending.add(engine.submit(case))

    fill()
    while pending:
        done, pending = engine.wait(pending)
        for future in done:
            on_row(engine.result(future))
        fill()
