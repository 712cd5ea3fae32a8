"""``python -m app bench``: the bare physics step against the full control tick, in one run."""

from __future__ import annotations

import time
from typing import Any

import mujoco
import numpy as np

from app.control import ControllerConfig, reference_from_cmp
from app.experiment import run_episode
from app.learning import load_or_learn
from app.sim import Plant, PushProfile


def run_bench(ticks: int = 5000, folder: str | None = None) -> dict[str, Any]:
    """Time ``ticks`` bare mj_step calls and ``ticks`` full ticks (controller + sensing + step).

    Returns:
        mj_step_us, tick_us, ratio, realtime_factor (of a pushed offline episode of the entire
        controller, with its per-tick recording), warmup_s (building the controller and its first
        ticks, where the compiled kernels load or compile), and the sizes timed.
    """
    robot, cmp, _ = load_or_learn(folder=folder)
    reference = reference_from_cmp(robot, cmp)
    from app.control import Controller

    plant = Plant(robot)
    meas = plant.reset(reference.q_d[0])
    model, data = plant.model, plant.data
    data.ctrl[:] = data.qfrc_bias[robot.dof_ids]
    n = ticks
    # the bare physics step, same model and state family
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(model, data)
    mj_step_us = (time.perf_counter() - t0) / n * 1e6

    # a few ticks first: the compiled law (app.control.laws) loads from its cache, or compiles, on the
    # first call; that one-off cost is reported apart from the per-tick time
    t0 = time.perf_counter()
    controller = Controller(robot, reference, ControllerConfig())
    meas = plant.reset(reference.q_d[0])
    for _ in range(3):
        meas = plant.step(controller.step(meas.t_s, meas.q, meas.qd, meas.tau_measured).tau_u)
    warmup_s = time.perf_counter() - t0
    controller.reset()
    meas = plant.reset(reference.q_d[0])
    t0 = time.perf_counter()
    for _ in range(n):
        c = controller.step(meas.t_s, meas.q, meas.qd, meas.tau_measured)
        meas = plant.step(c.tau_u)
    tick_us = (time.perf_counter() - t0) / n * 1e6

    duration = min(reference.duration_s, max(2.0, n * plant.dt_s))
    episode = run_episode(
        robot, reference, ControllerConfig(), "entire", PushProfile(start_s=0.5, duration_s=1.0), duration_s=duration
    )
    sim_s = float(len(episode.t_s)) * plant.dt_s
    return {
        "mj_step_us": mj_step_us,
        "tick_us": tick_us,
        "ratio": tick_us / mj_step_us,
        "realtime_factor": sim_s / episode.wall_s,
        "warmup_s": warmup_s,
        "ticks": n,
        "n_q": robot.n_q,
        "numpy": np.__version__,
        "mujoco": mujoco.__version__,
    }
