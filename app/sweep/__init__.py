"""Sweeps: gain x load x push studies from a TOML spec, on a process pool or Dask, resumable.

Modules (this package's ``__init__`` imports nothing, so the CLI can read ENGINES cheaply):
    app.sweep.spec      the spec: parameters, checks (by the core's own dataclasses), cases and their ids
    app.sweep.runner    the worker's side: one CaseRunner per worker process, run_case(case) -> row
    app.sweep.engines   the local process pool and Dask distributed; run_cases with a bounded window
    app.sweep.store     the folder: the journal of finished cases (resume), results.parquet or .csv
    app.sweep.summary   summary.md and summary.png: Pareto fronts, diverged and failed cases
    app.sweep.run       run_sweep(spec, out, engine, workers, scheduler, data): the command
    app.sweep.bench     cases/s per engine and worker count, the per-case overhead of Dask
    app.sweep._core     the imports from the core, in one place
"""
