"""``python -m app sweep``: run a spec's cases on an engine into a folder, resumably."""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from app.errors import InputError, UnknownNameError
from app.sweep.engines import ENGINES, import_distributed, make_engine, run_cases
from app.sweep.runner import CaseRunner, check_push_start
from app.sweep.spec import Spec
from app.sweep.store import ResultStore
from app.sweep.summary import write_summary

logger = logging.getLogger(__name__)


def default_workers() -> int:
    return os.cpu_count() or 1


def prepare_tasks(tasks: list[tuple[float, bool]], data: str | None, progress: bool) -> dict[tuple[float, bool], float]:
    """Load (or learn, here and once) the CMP of each (load, redundant), and warm the compiled kernels
    here, so that the workers find both on disk; returns each task's length [s]."""
    runner = CaseRunner(data)
    out = {}
    for load_kg, redundant in tasks:
        with tqdm(total=100, desc=f"CMP for {load_kg:g} kg", unit="%", disable=not progress, leave=False) as bar:

            def step(k: int, n: int, bar: tqdm = bar) -> None:
                bar.n = int(100 * k / max(n, 1))
                bar.refresh()

            out[(load_kg, redundant)] = runner.task(load_kg, redundant, step).duration_s
    return out


def run_sweep(
    spec: Spec,
    out: str | os.PathLike[str],
    engine: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    data: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the spec's cases that have no row in ``out`` yet; write the results and the summary.

    Args:
        spec: the checked spec (app.sweep.spec.load_spec).
        out: the sweep's folder; run again into it to resume.
        engine: "local" (a process pool) or "dask".
        workers: worker processes (local, or a Dask LocalCluster); default: one per core.
        scheduler: the address of an existing Dask scheduler (dask only; then ``workers`` is unused).
        data: the data folder of the CMPs.
        progress: show progress bars on stderr.

    Returns:
        cases, done (cases with a row of status ok), failed (rows of status failed), ran (cases run by
        this call), wall_s, results (the path), summary and figure (paths), engine, workers (the
        engine's worker count; None for a cluster that was not contacted).
    """
    wall0 = time.perf_counter()
    if engine not in ENGINES:
        raise UnknownNameError("engine", engine, ENGINES)
    if scheduler is not None and engine != "dask":
        raise InputError("--scheduler needs --engine dask")
    if engine == "dask":
        import_distributed()  # a missing extra is said before anything is learned
    if data is not None:
        data = str(Path(data).resolve())  # the workers may run elsewhere (another cwd, another node)
    n_workers = workers or default_workers()
    reported: int | None = None if scheduler is not None else n_workers  # a cluster's is known once it runs
    cases = spec.cases()
    with ResultStore(out) as store:
        todo = [c for c in cases if c.case_id not in store.rows]
        if len(todo) < len(cases):
            logger.info("%s: %d of %d cases already done", out, len(cases) - len(todo), len(cases))
        if todo:
            tasks = sorted({(c.params["load"], c.params["redundant"]) for c in todo})
            task_s = prepare_tasks(tasks, data, progress)
            for case in todo:
                check_push_start(case.params, task_s[(case.params["load"], case.params["redundant"])])
            with (
                make_engine(engine, n_workers, scheduler, data, tasks) as runner,
                tqdm(
                    total=len(cases),
                    initial=len(cases) - len(todo),
                    desc="sweep",
                    unit="case",
                    disable=not progress,
                    file=sys.stderr,
                ) as bar,
            ):
                reported = runner.workers()

                def on_row(row: dict[str, Any]) -> None:
                    store.add(row)
                    bar.update()

                run_cases(runner, todo, on_row)
        rows = [store.rows[c.case_id] for c in cases]
        results = store.write_results(rows)
        summary, figure = write_summary(Path(out), spec, rows, results)
    failed = sum(r["status"] != "ok" for r in rows)
    return {
        "cases": len(cases),
        "done": len(rows) - failed,
        "failed": failed,
        "ran": len(todo),
        "wall_s": time.perf_counter() - wall0,
        "results": str(results),
        "summary": str(summary),
        "figure": str(figure),
        "engine": engine,
        "workers": reported,
    }
