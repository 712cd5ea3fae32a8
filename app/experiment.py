"""Offline experiments: the controller variants under scripted pushes, faster than real time.

One episode runs the CMP's task once in the plant with one controller variant, optionally with a
smooth force bump on one arm, and records every tick. The metrics are the paper's Table I (absolute
and relative position error at the maximum perturbation, perturbation force estimated from the
measured joint torques) plus what only a simulation knows: the true applied force.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import numpy as np

from app.cmp import CMP
from app.control import (
    TAU_TERM_NAMES,
    ControllerConfig,
    Reference,
    TermsTable,
    reference_from_cmp,
    variant_switches,
)
from app.errors import DivergenceError
from app.kinematics import hand_distance_error_m
from app.rig import Rig, SafetyPolicy, control_decimation
from app.robot import ARMS, Robot
from app.sim import PushProfile, SensorConfig

__all__ = ["Episode", "control_decimation", "metrics", "run_episode", "run_experiment"]


class Episode(NamedTuple):
    """Every tick of one run. Arrays are (N, ...) over ticks."""

    variant: str
    t_s: np.ndarray
    e_task: np.ndarray  # (N, 12)
    push_n: np.ndarray  # (N, 2, 3) true applied force per arm
    wrench_est: np.ndarray  # (N, 2, 6) estimated external wrench per arm
    tcp_m: np.ndarray  # (N, 2, 3) TCP positions
    tau_terms: np.ndarray  # (N, 5, n_q): tau_rec, tau_biman, tau_vft, tau_ff, tau_u
    q: np.ndarray
    q_d: np.ndarray
    diverged: bool
    saturated_ticks: int
    wall_s: float



def run_episode(
    robot: Robot,
    reference: Reference,
    config: ControllerConfig,
    variant: str,
    push: PushProfile | None = None,
    sensor: SensorConfig | None = None,
    duration_s: float | None = None,
    rate_hz: float | None = None,
) -> Episode:
    """Run the task once with one variant (and optionally a push), recording every tick.

    Each tick the controller writes all its terms into one row of a TermsTable; the Episode's arrays
    are cut from it at the end. With ``rate_hz`` below the physics rate the controller runs every
    ``control_decimation`` physics ticks and its torques are held in between (a zero-order hold), as
    the paper's 500 Hz loop drove the LWR-4; the rows in between repeat the last control tick's.
    """
    rig = Rig(robot, reference, config.with_variant(variant), sensor, rate_hz, SafetyPolicy.OFFLINE)
    plant = rig.plant
    meas = rig.meas
    n = round((duration_s or reference.duration_s) / plant.dt_s)
    nq = robot.n_q
    terms = TermsTable.zeros(n, nq)
    t, q = np.empty(n), np.empty((n, nq))
    tcp = np.zeros((n, 2, 3))
    magnitude = np.zeros(n)
    tcp_now = plant.tcp_now_m
    arm = push.arm if push is not None else "left"
    unit = push.unit() if push is not None else np.zeros(3)
    if push is not None:
        rig.forces.scripted = (push, 0.0)
    diverged = False
    wall0 = time.perf_counter()
    k = 0
    try:
        for k in range(n):
            t_k = meas.t_s
            if push is not None:
                magnitude[k] = push.magnitude_n(t_k)
            t[k], q[k] = t_k, meas.q
            tcp[k] = tcp_now
            meas = rig.step_into(terms, k)
        k = n
    except DivergenceError:
        diverged = True
    wall = time.perf_counter() - wall0
    push_n = np.zeros((k, 2, 3))
    if push is not None:
        push_n[:, ARMS.index(arm)] = magnitude[:k, None] * unit
    tau_terms = np.stack([getattr(terms, name)[:k] for name in TAU_TERM_NAMES], axis=1)
    return Episode(
        variant,
        t[:k],
        terms.e_task[:k].copy(),
        push_n,
        terms.wrench_est[:k].copy(),
        tcp[:k],
        tau_terms,
        q[:k],
        terms.q_d[:k].copy(),
        diverged,
        int(terms.saturated[:k].sum()),
        wall,
    )


def hand_distance_error(episode: Episode, k: int) -> float:
    """|p_2 - p_1| minus the desired distance at tick k [m] (> 0: the hands are farther apart).

    The desired distance is |p_reld| = |R_abs p_reld^abs| = |p_rel + e_rel| (eq. rel_error), so it
    comes from the recorded error without the reference.
    """
    tcp, e = episode.tcp_m[k].tolist(), episode.e_task[k].tolist()
    return hand_distance_error_m(tcp[0], tcp[1], e[6:9])


def metrics(pushed: Episode, free: Episode, push: PushProfile | None) -> dict[str, Any]:
    """Table I metrics at the maximum perturbation, plus tracking, compliance and the true force.

    abs_error_m, rel_error_m: |e_abs| and |e_rel| (position parts) at the tick of the largest applied
    force; perturbation_n: the estimated force on the pushed arm there; applied_n: the true force;
    tracking_*: the largest errors of the run without the push; compliance_m_per_n: the absolute
    displacement per newton; rel_rejection_m_per_n: the relative error per newton;
    other_arm_along_push_m: how far the *other* TCP moved along the push direction (vs the free run).
    The paper's relative error also moves when the absolute frame turns (its target is R_abs p_reld),
    so two more keys there: hand_distance_error_m, |p_2 - p_1| minus the desired distance |p_reld|
    (signed: > 0 the hands are farther apart than desired), and rel_rot_error_rad, the relative
    orientation error's norm; abs_rot_error_rad is the absolute one's, by which the target turns.
    """
    def free_max(rows: slice) -> float | None:
        return float(np.linalg.norm(free.e_task[:, rows], axis=1).max()) if len(free.t_s) else None

    out: dict[str, Any] = {
        "variant": pushed.variant,
        "tracking_abs_max_m": free_max(slice(0, 3)),
        "tracking_rel_max_m": free_max(slice(6, 9)),
        "tracking_rel_rot_max_rad": free_max(slice(9, 12)),
        "diverged": pushed.diverged or free.diverged,
        "saturated_ticks": int(pushed.saturated_ticks),
    }
    if push is None or push.peak_n == 0.0 or pushed.diverged:
        k = len(pushed.t_s) - 1 if pushed.diverged else int(np.argmax(np.linalg.norm(pushed.e_task[:, 6:9], axis=1)))
        out.update(
            abs_error_m=float(np.linalg.norm(pushed.e_task[k, 0:3])),
            rel_error_m=float(np.linalg.norm(pushed.e_task[k, 6:9])),
            rel_rot_error_rad=float(np.linalg.norm(pushed.e_task[k, 9:12])),
            abs_rot_error_rad=float(np.linalg.norm(pushed.e_task[k, 3:6])),
            hand_distance_error_m=hand_distance_error(pushed, k),
            perturbation_n=float(np.linalg.norm(pushed.wrench_est[k, :, :3], axis=1).max()),
            applied_n=0.0,
        )
        return out
    i = ARMS.index(push.arm)
    applied = np.linalg.norm(pushed.push_n[:, i], axis=1)
    k = int(np.argmax(applied))
    other = 1 - i
    kf = min(k, len(free.t_s) - 1)
    other_shift = pushed.tcp_m[k, other] - free.tcp_m[kf, other]
    pushed_shift = pushed.tcp_m[k, i] - free.tcp_m[kf, i]
    abs_err = float(np.linalg.norm(pushed.e_task[k, 0:3]))
    rel_err = float(np.linalg.norm(pushed.e_task[k, 6:9]))
    rel_rot_err = float(np.linalg.norm(pushed.e_task[k, 9:12]))
    estimated = pushed.wrench_est[k, i, :3]
    out.update(
        abs_error_m=abs_err,
        rel_error_m=rel_err,
        rel_rot_error_rad=rel_rot_err,
        abs_rot_error_rad=float(np.linalg.norm(pushed.e_task[k, 3:6])),
        hand_distance_error_m=hand_distance_error(pushed, k),
        posture_dev_rad=float(np.linalg.norm(pushed.q[k] - pushed.q_d[k])),
        perturbation_n=float(np.linalg.norm(estimated)),
        applied_n=float(applied[k]),
        estimate_error_n=float(np.linalg.norm(estimated - pushed.push_n[k, i])),
        t_peak_s=float(pushed.t_s[k]),
        compliance_m_per_n=abs_err / float(applied[k]),
        rel_rejection_m_per_n=rel_err / float(applied[k]),
        pushed_arm_along_push_m=float(pushed_shift @ push.unit()),
        other_arm_along_push_m=float(other_shift @ push.unit()),
    )
    return out


def run_experiment(
    robot: Robot,
    cmp: CMP,
    variant: str,
    push: PushProfile | None,
    config: ControllerConfig | None = None,
    reference: Reference | None = None,
    sensor: SensorConfig | None = None,
    rate_hz: float | None = None,
) -> tuple[dict[str, Any], Episode, Episode]:
    """A pushed run and the same run without the push; returns (metrics, pushed, free).

    sensor: the torque sensors' noise and bias (app.sim.SensorConfig); rate_hz: the control rate
    (see run_episode). Both runs use the same sensor noise sequence (its seed).
    """
    variant_switches(variant)
    config = config or ControllerConfig()
    reference = reference or reference_from_cmp(robot, cmp)
    wall0 = time.perf_counter()
    free = run_episode(robot, reference, config, variant, None, sensor, rate_hz=rate_hz)
    pushed = (
        free
        if push is None or push.peak_n == 0.0
        else run_episode(robot, reference, config, variant, push, sensor, rate_hz=rate_hz)
    )
    result = metrics(pushed, free, push)
    sim_s = float(pushed.t_s[-1] - pushed.t_s[0] + 0.001) + (0 if pushed is free else float(free.t_s[-1] + 0.001))
    wall = time.perf_counter() - wall0
    result.update(sim_s=sim_s, wall_s=wall, realtime_factor=sim_s / wall if wall > 0 else None)
    return result, pushed, free
