"""Holding the task still: the reference of one instant, at rest.

"Stop trajectory" freezes the task time. Freezing only the time leaves that instant's desired
velocities in the reference (q̇_d, q̈_d and the task velocity v_d): the damping terms D_q (q̇_d - q̇)
and D_task (ẋ_d - ẋ) then keep pulling the resting arms forward against K_q and K_task, a
steady error of D q̇_d / K (up to ~20 mm at the task's fastest instants). The held reference keeps
the instant's positions, task targets and learned torque, with every desired velocity and
acceleration zero, so the arms come to rest exactly on q_d of that instant. What remains is the
part of the learned torque tau_rec that accelerated the load at that instant (it was recorded in
motion). Measured: 0.3-0.9 mm at three instants of the demo's 20 s task (11-19 mm with the time
frozen alone); 4.0 mm at the fastest instant of an 8 s task (0.4 rad/s; 42 mm frozen alone).
"""

from __future__ import annotations

import numpy as np

from app.control import Reference

#: Rows of a held reference (build_reference's consumers expect at least two samples).
HELD_ROWS = 2


def held_reference(reference: Reference, k: int) -> Reference:
    """Row k of a reference, at rest: the same targets and tau_rec, zero desired velocities and accelerations.

    Raises:
        IndexError: k is not a row of the reference.
    """
    if not 0 <= k < len(reference.t_s):
        raise IndexError(f"row {k} is not in the reference's {len(reference.t_s)} rows")

    def rows(a: np.ndarray) -> np.ndarray:
        return np.repeat(a[k : k + 1], HELD_ROWS, axis=0)

    return reference._replace(
        t_s=np.arange(HELD_ROWS) * reference.dt_s,
        q_d=rows(reference.q_d),
        qd_d=np.zeros_like(rows(reference.qd_d)),
        qdd_d=np.zeros_like(rows(reference.qdd_d)),
        tau_rec=rows(reference.tau_rec),
        p_absd=rows(reference.p_absd),
        R_absd=rows(reference.R_absd),
        p_reld_abs=rows(reference.p_reld_abs),
        R_reld=rows(reference.R_reld),
        v_d=np.zeros_like(rows(reference.v_d)),
        wrench_d=rows(reference.wrench_d),
        r_flange=rows(reference.r_flange),
    )
