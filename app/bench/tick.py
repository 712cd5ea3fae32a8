"""``python -m app bench``: the bare physics step against the full control tick, in one run."""

from __future__ import annotations

import statistics
import time
from typing import Any

import mujoco
import numpy as np

from app.control import ControllerConfig, TermsTable, reference_from_cmp
from app.experiment import run_episode
from app.family import cmp_for_load
from app.rig import Rig, SafetyPolicy
from app.robot import DEFAULT_LOAD_KG
from app.sim import PushProfile

#: Each timing is the median of this many runs, the bare step and the tick alternating in one process.
RUNS = 5
#: Ticks of the paced run (paced_tick_us): a second of the loop's own time.
PACED_TICKS = 1000


def paced_tick_us(rig: Rig, table: TermsTable, ticks: int) -> float:
    """The median CPU time [us] of the rig's tick when it sleeps until the next millisecond between ticks, as
    the live loop runs it (app.server.pacing), instead of ticking back to back.

    The same tick costs more then: after each sleep the processor's caches and predictors hold what ran
    meanwhile (on a virtual machine, perhaps another machine's work). Measured here: 38 us back to back,
    101-109 us paced, with nothing else of ours running. This is the fair yardstick of the live loop's
    ``live_tick_us_per_rig``, which pays it on every tick.
    """
    rig.reset()
    cpu_us = []
    next_s = time.perf_counter()
    for _ in range(ticks):
        next_s += rig.plant.dt_s
        time.sleep(max(next_s - time.perf_counter(), 0.0))
        t0 = time.thread_time()
        rig.step_into(table, 0)
        cpu_us.append((time.thread_time() - t0) * 1e6)
    return statistics.median(cpu_us)


def run_bench(ticks: int = 5000, folder: str | None = None) -> dict[str, Any]:
    """Time ``ticks`` bare mj_step calls and ``ticks`` full ticks (app.rig.Rig.step_into: controller, forces,
    safety policy, sensing, step), RUNS times.

    Returns:
        mj_step_us, tick_us (medians), their ratio, paced_tick_us (paced_tick_us), realtime_factor (the
        median over RUNS pushed offline episodes of the entire controller, with their per-tick recording,
        after a first one, whose figure is realtime_factor_first), warmup_s (building the controller and its
        first ticks, where the compiled law loads from its cache or compiles), and the sizes timed.
    """
    robot, chosen = cmp_for_load(DEFAULT_LOAD_KG, folder=folder)
    cmp = chosen.cmp
    reference = reference_from_cmp(robot, cmp)
    t0 = time.perf_counter()
    rig = Rig(robot, reference, ControllerConfig(), policy=SafetyPolicy.OFFLINE)  # the tick every loop runs
    plant = rig.plant
    table = TermsTable.zeros(1, robot.n_q)
    for _ in range(3):
        rig.step_into(table, 0)
    warmup_s = time.perf_counter() - t0

    model, data = plant.model, plant.data
    bare_us, tick_us = [], []
    for _ in range(RUNS):
        # the bare physics step, same model and state family (the arms held at the reference's start)
        plant.reset(reference.q_d[0])
        data.ctrl[:] = data.qfrc_bias[robot.dof_ids]
        t0 = time.perf_counter()
        for _ in range(ticks):
            mujoco.mj_step(model, data)
        bare_us.append((time.perf_counter() - t0) / ticks * 1e6)
        rig.reset()
        t0 = time.perf_counter()
        for _ in range(ticks):
            rig.step_into(table, 0)
        tick_us.append((time.perf_counter() - t0) / ticks * 1e6)
    mj_step_us, tick = statistics.median(bare_us), statistics.median(tick_us)
    paced_us = paced_tick_us(rig, table, min(ticks, PACED_TICKS))

    # the offline real-time factor in steady state, as a sweep's worker runs episode after episode: the
    # first pushed episode of a process also loads (or compiles) the push's compiled helpers, so it is
    # run first, untimed, and the figure is the median of RUNS episodes after it
    duration = min(reference.duration_s, max(2.0, ticks * plant.dt_s))
    push = PushProfile(start_s=0.5, duration_s=1.0)
    factors = []
    for _ in range(RUNS + 1):
        episode = run_episode(robot, reference, ControllerConfig(), "entire", push, duration_s=duration)
        factors.append(float(len(episode.t_s)) * plant.dt_s / episode.wall_s)
    return {
        "mj_step_us": mj_step_us,
        "tick_us": tick,
        "ratio": tick / mj_step_us,
        "paced_tick_us": paced_us,
        "realtime_factor": statistics.median(factors[1:]),
        "realtime_factor_first": factors[0],
        "warmup_s": warmup_s,
        "runs": RUNS,
        "ticks": ticks,
        "n_q": robot.n_q,
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
    }
