"""The worker's side of a sweep: run one case and return its row.

Each worker (a pool process, or a Dask worker thread) keeps one CaseRunner. It loads (or learns) the
CMP of each load once, builds the controller's reference from it once, warms the compiled kernels
once, and keeps the last few runs without a push, which many cases share (every push of a grid with
the same gains). The rows do not depend on which worker ran a case, nor in what order: every number
is a function of the case's parameters alone, except the timing columns.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, NamedTuple

from app.errors import BimanualCmpError, InputError, SweepAbortedError
from app.sweep._core import (
    ControllerConfig,
    Episode,
    Reference,
    Robot,
    SensorConfig,
    cmp_for_load,
    describe_generalized,
    metrics,
    reference_from_cmp,
    run_episode,
)
from app.sweep.spec import Case, build_config, build_push, build_sensor

logger = logging.getLogger(__name__)

#: Columns that measure the machine rather than the controller: the only ones that differ between runs.
TIMING_COLUMNS = ("wall_s", "cpu_s", "realtime_factor")
#: Runs without a push kept per worker (each holds every tick of an episode: a few MB).
FREE_RUNS_KEPT = 8
#: Length of the warm-up episode that loads (or compiles) the kernels [s].
WARMUP_S = 0.02


class Task(NamedTuple):
    """A learned task on one robot: the robot, the controller's reference and its length [s]."""

    robot: Robot
    reference: Reference
    duration_s: float


def episode_s(case: Case, task_s: float) -> float | None:
    """How long the case's episodes run [s]: to ``tail_s`` after the push, capped at the task; None: all of it."""
    p = case.params
    if p["tail_s"] is None:
        return None
    return min(task_s, p["push_start"] + p["push_duration"] + p["tail_s"])


def check_push_start(params: dict[str, Any], task_s: float) -> None:
    """Refuse a push that starts after the task has ended (InputError naming push_start)."""
    if params["push_peak"] > 0.0 and params["push_start"] > task_s:
        raise InputError(f"push_start {params['push_start']:g} s is after the end of the task ({task_s:.1f} s)")


class CaseRunner:
    """One worker's tasks and recent runs without a push; ``run(case)`` gives the case's row.

    Args:
        data: the data folder of the CMPs (None: $BIMANUAL_CMP_DATA or the default).
    """

    def __init__(self, data: str | None) -> None:
        self.data = data
        self._tasks: dict[tuple[float, bool], Task] = {}
        self._free: OrderedDict[tuple[Any, ...], Episode] = OrderedDict()

    def task(self, load_kg: float, redundant: bool, progress: Callable[[int, int], None] | None = None) -> Task:
        """The robot and reference of one load, loaded (or learned, with ``progress``) on first use.

        The first task also warms the compiled kernels (they load from numba's cache, or compile and
        fill it), so no case pays for that.
        """
        key = (load_kg, redundant)
        if key not in self._tasks:
            robot, chosen = cmp_for_load(load_kg, redundant, self.data, progress)
            cmp = chosen.cmp
            reference = reference_from_cmp(robot, cmp)
            if not self._tasks:
                run_episode(robot, reference, ControllerConfig(), "entire", None, duration_s=WARMUP_S)
            self._tasks[key] = Task(robot, reference, float(cmp.duration_s))
            if chosen.generalized:
                logger.warning("worker %d: %s", os.getpid(), describe_generalized(load_kg, chosen))
            else:
                logger.info("worker %d: loaded %s", os.getpid(), chosen.path)
        return self._tasks[key]

    def _free_run(
        self,
        task: Task,
        key: tuple[Any, ...],
        variant: str,
        config: ControllerConfig,
        duration_s: float | None,
        sensor: SensorConfig,
        rate_hz: float | None,
    ) -> Episode:
        if key in self._free:
            self._free.move_to_end(key)
            return self._free[key]
        episode = run_episode(
            task.robot, task.reference, config, variant, None, sensor, duration_s=duration_s, rate_hz=rate_hz
        )
        self._free[key] = episode
        if len(self._free) > FREE_RUNS_KEPT:
            self._free.popitem(last=False)
        return episode

    def run(self, case: Case) -> dict[str, Any]:
        """The case's row: its id, parameters, status, and every metric of the experiment JSON.

        ``wall_s`` is the case's own time: its runs (the one without a push too, unless this worker
        kept it from an earlier case) and its metrics; ``cpu_s`` the CPU time of the same (what the
        case costs when other programs share the cores).

        A case whose inputs the core refuses (a BimanualCmpError) gives a row with status "failed" and
        the message; a diverged run is a result (status "ok", diverged true).
        """
        p = case.params
        row: dict[str, Any] = {"case_id": case.case_id, **p}
        try:
            push, config, sensor, rate_hz = build_push(p), build_config(p), build_sensor(p), p["rate_hz"]
            task = self.task(p["load"], p["redundant"])  # loaded once per worker: not the case's time
            wall0, cpu0 = time.perf_counter(), time.process_time()
            check_push_start(p, task.duration_s)
            duration = episode_s(case, task.duration_s)
            key = (p["load"], p["redundant"], p["variant"], config, duration, sensor, rate_hz)
            free = self._free_run(task, key, p["variant"], config, duration, sensor, rate_hz)
            pushed = (
                free
                if push is None
                else run_episode(
                    task.robot, task.reference, config, p["variant"], push, sensor, duration_s=duration, rate_hz=rate_hz
                )
            )
        except BimanualCmpError as exc:
            return {**row, "status": "failed", "error": str(exc)}
        result = metrics(pushed, free, push)
        dt_s = task.robot.mj_model.opt.timestep
        sim_s = dt_s * (len(pushed.t_s) + (0 if pushed is free else len(free.t_s)))
        wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
        row.update(status="ok", error=None)
        row.update((k, v) for k, v in result.items() if k not in p)
        row.update(sim_s=sim_s, wall_s=wall_s, cpu_s=cpu_s, realtime_factor=sim_s / wall_s)
        return row


_THREAD = threading.local()


def run_case(case: Case, data: str | None) -> dict[str, Any]:
    """Run one case on this worker's CaseRunner (one per process or thread, made on first use).

    Raises:
        SweepAbortedError: this worker's warm-up failed (warm_worker), with its reason.
    """
    warm_error = getattr(_THREAD, "warm_error", None)
    if warm_error is not None:
        raise SweepAbortedError(f"a worker could not load the sweep's CMPs ({warm_error}); fix that and run again")
    runner: CaseRunner | None = getattr(_THREAD, "runner", None)
    if runner is None or runner.data != data:
        runner = _THREAD.runner = CaseRunner(data)
    return runner.run(case)


def warm_worker(data: str | None, tasks: list[tuple[float, bool]]) -> None:
    """Load the sweep's tasks and warm the kernels before the first case (a pool's initializer).

    A failure here is kept and raised by this worker's first case (run_case), which brings its reason to
    the sweep: raised from an initializer it would only break the pool, and the sweep would report that
    a worker process died.
    """
    try:
        runner = _THREAD.runner = CaseRunner(data)
        for load_kg, redundant in tasks:
            runner.task(load_kg, redundant)
    except Exception as exc:  # any reason at all: it is reported, with its type
        _THREAD.warm_error = f"{type(exc).__name__}: {exc}"
