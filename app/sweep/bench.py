"""``python -m app bench --sweep``: cases/s of each engine on 1 and 2 workers, and Dask's cost per case.

For each engine and worker count: start the engine (``startup_s``), run a warm-up batch (every worker
loads its CMP and its compiled kernels), then time ``cases`` cases of the table grid (5.5 s episodes,
spread over its translations, variants, arms, directions and magnitudes). The per-case overhead of an
engine is timed apart, with a stand-in case that does no work but returns a row of the real size.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from app.errors import InputError
from app.sweep.engines import ENGINES, CaseFunction, make_engine, run_cases
from app.sweep.run import prepare_tasks
from app.sweep.spec import Case, load_spec

BENCH_SPEC = "builtin:table_grid"
#: Stand-in cases timed per engine for the overhead.
OVERHEAD_CASES = 200


def echo_case(case: Case, data: str | None) -> dict[str, Any]:
    """A stand-in for run_case that does no work: the case's parameters and 25 numbers, like a row."""
    return {"case_id": case.case_id, **case.params, **{f"metric_{i}": float(i) for i in range(25)}}


def _time_cases(
    engine: str, workers: int, cases: list[Case], warmup: list[Case], data: str | None, function: CaseFunction | None
) -> tuple[float, float, float]:
    """On a fresh engine: (startup [s]: its start and a warm-up batch, wall of the timed cases [s], their
    median CPU time [s], 0 for stand-ins)."""
    t0 = time.perf_counter()
    tasks = sorted({(c.params["load"], c.params["redundant"]) for c in cases})
    cpu_s: list[float] = []
    with make_engine(engine, workers, None, data, tasks, function) as runner:
        run_cases(runner, warmup, lambda row: None)
        t1 = time.perf_counter()
        startup = t1 - t0
        run_cases(runner, cases, lambda row: cpu_s.append(row.get("cpu_s", 0.0)))
        return startup, time.perf_counter() - t1, float(np.median(cpu_s))


def run_sweep_bench(cases: int = 64, data: str | None = None, engines: tuple[str, ...] = ENGINES) -> dict[str, Any]:
    """Cases/s per engine on 1 and 2 workers, the scaling efficiency and the per-case overhead.

    Returns, per engine E: E_startup_s (pool or cluster start and the warm-up, 2 workers), E_1_cases_per_s,
    E_2_cases_per_s, E_1_cpu_s_per_case and E_2_cpu_s_per_case (the median CPU time of a case: what it
    costs when other programs share the cores), E_scaling_efficiency (rate on 2 / twice the rate on 1),
    E_overhead_ms_per_case (a case that does no work, 1 worker); dask_extra_ms_per_case (Dask's
    overhead minus the pool's);
    extrapolated_1000_case_s (startup plus 1,000 cases at the best rate: an extrapolation, not a run).
    """
    spec = load_spec(BENCH_SPEC)
    all_cases = spec.cases()
    if not 4 <= cases <= len(all_cases) - 4:
        raise InputError(f"--cases must be in [4, {len(all_cases) - 4}]")
    step = len(all_cases) // cases
    timed = all_cases[::step][:cases]
    spare = [c for c in all_cases if c not in timed]
    prepare_tasks(sorted({(c.params["load"], c.params["redundant"]) for c in timed}), data, progress=False)
    out: dict[str, Any] = {"spec": BENCH_SPEC, "cases": cases}
    best = (0.0, 0.0)
    for engine in engines:
        for workers in (1, 2):
            startup, wall, cpu_s = _time_cases(engine, workers, timed, spare[: 2 * workers], data, None)
            rate = cases / wall
            out[f"{engine}_{workers}_cases_per_s"] = rate
            out[f"{engine}_{workers}_cpu_s_per_case"] = cpu_s
            out[f"{engine}_startup_s"] = startup
            best = max(best, (rate, startup))
        out[f"{engine}_scaling_efficiency"] = out[f"{engine}_2_cases_per_s"] / (2.0 * out[f"{engine}_1_cases_per_s"])
        echo = (all_cases * (OVERHEAD_CASES // len(all_cases) + 1))[:OVERHEAD_CASES]
        unique = [Case(f"{c.case_id}-{i}", c.params) for i, c in enumerate(echo)]
        warm = [Case(f"{c.case_id}-warm", c.params) for c in echo[:2]]
        _, wall, _ = _time_cases(engine, 1, unique, warm, data, echo_case)
        out[f"{engine}_overhead_ms_per_case"] = 1e3 * wall / len(unique)
    if {"local", "dask"} <= set(engines):
        out["dask_extra_ms_per_case"] = out["dask_overhead_ms_per_case"] - out["local_overhead_ms_per_case"]
    rate, startup = best
    out["extrapolated_1000_case_s"] = startup + 1000.0 / rate
    return out
