"""The bimanual CMP control law as pure, compiled functions (paper eqs. kuka_ctrl2, torque_ctrler,
virtual_work_inverse, vft_final, torque_ctrler2, final_ctrl).

Per arm i, with ``f_dyn`` the robot's own dynamics (pinocchio, no load):

    tau_u   = K_q (q_d - q) + D_q (qd_d - qd) + f_dyn(q, qd, qdd_d) + tau_ff
    tau_ff  = tau_rec + tau_biman + tau_vft + tau_hold

* ``tau_rec``: the CMP's learned task torque at the current time (phase).
* ``tau_biman = J^T (K_task e + D_task e_dot)``, the symmetric controller on the 12-D task.
* ``tau_vft = [J_1^T f_2; J_2^T f_1]`` with ``f_i = (J_i^+)^T dtau_i`` the estimated external wrench on
  arm i and ``dtau_i = tau_expected,i - tau_measured,i``.
* ``tau_hold``: not in the paper, off by default (its own switch): the hands' orientation hold
  (orientation_hold_torque), which turns the TCPs towards the absolute target and towards each other
  without moving them.

Sign of tau_vft: our torque sensors read the torque a joint transmits to its link, so a force ``F``
pushing arm i gives ``dtau_i = J_i^T F`` and ``f_i`` is that push in the world. Adding ``J_2^T f_1`` to
arm 2 pushes it the *same* way arm 1 is pushed, which is what the paper's ``- tau_vft`` does with its
sensor's opposite sign. So here the term is added; the variants keep the paper's names.

Every function is compiled with numba and callable from Python. ``control_tick`` composes them for
one tick from what pinocchio computed (M(q), the nonlinear effects, the joint placements and Jacobians; the
TCPs' placements and Jacobians are read off their joints' by kinematics.tcp_from_joint) and writes every term
into one row of a ``TermsTable``. Nothing here re-derives a rigid-body quantity: RNEA is linear in the
acceleration, so ``M qdd + nle`` is pinocchio's rnea at any qdd.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numba import njit, types
from numba.experimental import structref

from app.control.config import VFT_TRANSLATIONS
from app.kinematics import (
    TaskTarget,
    add_into,
    copy_into,
    cross3,
    damped_pinv_solve,
    dot,
    matTvec,
    matvec,
    task_error_into,
    task_jacobian,
    task_pose,
    tcp_from_joint,
)
from app.linalg import matTvec_into, matvec_into

#: The translations' codes inside the compiled tick (their index in VFT_TRANSLATIONS).
FORCE = VFT_TRANSLATIONS.index("force")
DISPLACEMENT = VFT_TRANSLATIONS.index("displacement")
ALIGNED = VFT_TRANSLATIONS.index("aligned")
#: Magnitudes below this are set to zero in the filter state [rad/s^2] (far below any resolution).
SUBNORMAL_GUARD = 1e-200
#: Bounds of the posture-compensated translation (see displacement_translation).
DISPLACEMENT_SIGMA_MIN_M = 0.1
DISPLACEMENT_GAIN_MAX = 2.0
#: The orientation hold tau_hold (see orientation_hold_torque): its stiffness on the orientation errors
#: [Nm/rad], its damping on the angular velocities [Nm s/rad], and the largest torque it adds to one arm
#: [Nm]. Tuned on the table grid's 72 pushes only (app/specs/table_grid.toml), with the aligned translation.
HOLD_NM_PER_RAD = 100.0
HOLD_NMS_PER_RAD = 4.0
HOLD_TAU_MAX_NM = 30.0
#: The aligned translation copies the estimated TCP forces low-passed at this cutoff [Hz] (see aligned_translation).
ALIGNED_FORCE_CUTOFF_HZ = 10.0
#: The copy onto an arm fades out as that arm's TCP Jacobian's smallest singular value falls from the
#: first to the second of these [J units] (reach_fade).
ALIGNED_REACH_SIGMA = (0.06, 0.03)


class LawParams(NamedTuple):
    """The controller's configuration as the compiled tick reads it (built by Controller.set_config).

    K_q [Nm/rad]; D_q, damping [Nm s/rad], armature [kg m^2], tau_max [Nm] (n_q,); K_task, D_task (12,);
    translation: index into VFT_TRANSLATIONS; accel_alpha: the acceleration filter's step gain [-];
    force_alpha: the step gain of the aligned translation's force filter [-];
    dt_s: the control period [s]; vft_pause_arm (an index into ARMS, -1: none), vft_pause_from_s and
    vft_pause_to_s: that arm's tau_vft is left out from the one time to the other [s] (ControllerConfig.vft_pause).
    """

    n_arm: int
    K_q: float
    D_q: np.ndarray
    K_task: np.ndarray
    D_task: np.ndarray
    tau_rec_on: bool
    tau_biman_on: bool
    tau_vft_on: bool
    tau_hold_on: bool
    expected_posture: bool
    translation: int
    redundant: bool
    K_s1: float
    damping: np.ndarray
    armature: np.ndarray
    tau_max: np.ndarray
    accel_alpha: float
    force_alpha: float
    dt_s: float
    sigma_min: float
    vft_pause_arm: int
    vft_pause_from_s: float
    vft_pause_to_s: float


class ControlTerms(NamedTuple):
    """Everything one tick computed, each (n_q,) unless noted, for the plant, the UI and the logs."""

    tau_u: np.ndarray
    tau_impedance: np.ndarray
    f_dyn: np.ndarray
    tau_rec: np.ndarray
    tau_biman: np.ndarray
    tau_vft: np.ndarray
    tau_hold: np.ndarray
    tau_ff: np.ndarray
    tau_expected: np.ndarray
    dtau: np.ndarray
    wrench_est: np.ndarray  # (2, 6) estimated external wrench per arm [N, Nm], world frame
    e_task: np.ndarray  # (12,) task error [m, rad]
    q_d: np.ndarray
    saturated: bool


class RigidBodyViews(NamedTuple):
    """pinocchio's results that the tick reads, as views into the Controller's pinocchio Data (and, for the
    TCP frames' fixed placements, its Model), which Controller.step_into refreshes before each tick (so
    passing them costs nothing per tick).

    M (n_q, n_q): crba (the transpose view of pinocchio's column-major M, which is symmetric: C-ordered, as
    the tick's products read it); nle (n_q,): nonLinearEffects; J (6, n_q): the joint Jacobians in the
    world frame, which crba in the WORLD convention computes; p_joint_i [m] (3,), R_joint_i (3, 3): the
    placement in the world of the joint that carries arm i's TCP, which crba computes too; p_local_i,
    R_local_i: the TCP frame's placement in that joint's frame (kinematics.tcp_from_joint).
    """

    M: np.ndarray
    nle: np.ndarray
    J: np.ndarray
    p_joint_1: np.ndarray
    R_joint_1: np.ndarray
    p_local_1: np.ndarray
    R_local_1: np.ndarray
    p_joint_2: np.ndarray
    R_joint_2: np.ndarray
    p_local_2: np.ndarray
    R_local_2: np.ndarray


class TermsTable(NamedTuple):
    """ControlTerms of many ticks: each field with a leading axis of rows (N, ...)."""

    tau_u: np.ndarray
    tau_impedance: np.ndarray
    f_dyn: np.ndarray
    tau_rec: np.ndarray
    tau_biman: np.ndarray
    tau_vft: np.ndarray
    tau_hold: np.ndarray
    tau_ff: np.ndarray
    tau_expected: np.ndarray
    dtau: np.ndarray
    wrench_est: np.ndarray  # (N, 2, 6)
    e_task: np.ndarray  # (N, 12)
    q_d: np.ndarray
    saturated: np.ndarray  # (N,) bool

    @staticmethod
    def zeros(n_rows: int, n_q: int) -> TermsTable:
        def joint() -> np.ndarray:
            return np.zeros((n_rows, n_q))

        return TermsTable(
            joint(), joint(), joint(), joint(), joint(), joint(), joint(), joint(), joint(), joint(),
            np.zeros((n_rows, 2, 6)), np.zeros((n_rows, 12)), joint(), np.zeros(n_rows, bool),
        )  # fmt: skip

    def row(self, k: int) -> ControlTerms:
        """Row k as ControlTerms (views into the table)."""
        return ControlTerms._make([*(a[k] for a in self[:-1]), bool(self.saturated[k])])


@njit(cache=True)
def joint_impedance_into(
    tau: np.ndarray, K_q: float, D_q: np.ndarray, q_d: np.ndarray, q: np.ndarray, qd_d: np.ndarray, qd: np.ndarray
) -> None:
    """Eq. kuka_ctrl (without f_dyn): tau = K_q (q_d - q) + D_q (qd_d - qd) [Nm], written into tau."""
    for j in range(tau.shape[0]):
        tau[j] = K_q * (q_d[j] - q[j]) + D_q[j] * (qd_d[j] - qd[j])


@njit(cache=True)
def rigid_body_torque_into(tau: np.ndarray, M: np.ndarray, nle: np.ndarray, qdd: np.ndarray) -> None:
    """The robot's inverse dynamics tau = M(q) qdd + nle(q, qd) [Nm] (rnea, which is linear in qdd), into tau."""
    matvec_into(tau, M, qdd)
    for j in range(tau.shape[0]):
        tau[j] += nle[j]


@njit(cache=True)
def symmetric_task_torque_into(
    tau: np.ndarray,
    J: np.ndarray,
    K_task: np.ndarray,
    e: np.ndarray,
    D_task: np.ndarray,
    v_d: np.ndarray,
    qd: np.ndarray,
) -> None:
    """Eq. torque_ctrler: tau_biman = J^T (K_task e + D_task e_dot) [Nm], J (12, n_q), written into tau, with
    e_dot = v_d - J qd (eq. bi-man_diff_kin); one task-sized array holds J qd, then the task force."""
    w = np.empty(J.shape[0])
    matvec_into(w, J, qd)
    for k in range(w.shape[0]):
        w[k] = K_task[k] * e[k] + D_task[k] * (v_d[k] - w[k])
    matTvec_into(tau, J, w)


@njit(cache=True)
def external_wrench(J_i: np.ndarray, dtau_i: np.ndarray, sigma_min: float) -> np.ndarray:
    """Eq. virtual_work_inverse: f_e = (J_i^+)^T dtau_i, the wrench [N, Nm] at arm i's TCP, world frame."""
    return damped_pinv_solve(np.ascontiguousarray(J_i.T), dtau_i, sigma_min)


@njit(cache=True)
def virtual_force_translation_into(
    tau: np.ndarray, J_1: np.ndarray, J_2: np.ndarray, f_1: np.ndarray, f_2: np.ndarray
) -> None:
    """Eq. vft_final with our sensor sign: tau = [J_1^T f_2; J_2^T f_1] [Nm], written into tau (2 n_arm,)."""
    n = J_1.shape[1]
    matTvec_into(tau[:n], J_1, f_2)
    matTvec_into(tau[n:], J_2, f_1)


@njit(cache=True)
def displacement_translation(J_from: np.ndarray, J_to: np.ndarray, f_from: np.ndarray) -> np.ndarray:
    """The posture-compensated translation: the torque that displaces the other TCP as this one was.

    Under a joint stiffness K_q the estimated force f (3,) on one arm displaces its TCP quasi-statically
    by dx = J_p K_q^-1 J_p^T f (J_p the position rows); the other arm reaches the same dx with the
    smallest joint deflection dq = J_p,to^+ dx, which takes K_q dq. With one K_q for every joint the
    stiffness cancels: tau = J_p,to^+ J_p,from J_p,from^T f [Nm]. Only the force is translated: the
    moment estimate would enter with the rotational rows' gain (several times one) and, in a probe,
    made the two-arm loop unstable. Two bounds keep the loop gain finite where the other arm is stiff or
    near a singularity (a 128-push grid diverged in 4 pushes of 25 N without them): the pseudo-inverse
    is damped below DISPLACEMENT_SIGMA_MIN_M, and the torque is at most DISPLACEMENT_GAIN_MAX times the
    paper's force-copy torque J_p,to^T f in norm.
    """
    J_p_from = np.ascontiguousarray(J_from[:3])
    J_p_to = np.ascontiguousarray(J_to[:3])
    tau = damped_pinv_solve(J_p_to, matvec(J_p_from, matTvec(J_p_from, f_from)), DISPLACEMENT_SIGMA_MIN_M)
    tau_copy = matTvec(J_p_to, f_from)
    cap = DISPLACEMENT_GAIN_MAX * np.sqrt(dot(tau_copy, tau_copy))
    norm = np.sqrt(dot(tau, tau))
    return tau * (cap / norm) if norm > cap else tau


@njit(cache=True)
def tcp_force_estimate(J_i: np.ndarray, dtau_i: np.ndarray, sigma_min: float) -> np.ndarray:
    """The perturbation taken as a pure force at arm i's TCP: the least-squares f with J_p^T f = dtau_i [N].

    With six joints, eq. virtual_work_inverse solves for a force and a moment from six torques, so any
    error of the expected torque turns into a moment, and near a singularity into a large force too;
    a push on the TCP carries no moment, and three unknowns from six torques are far better posed.
    """
    return damped_pinv_solve(np.ascontiguousarray(J_i[:3].T), dtau_i, sigma_min)


@njit(cache=True)
def swing_component(v: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The part of a rotation vector v that swings the direction r: v without its component along r."""
    u = r / np.sqrt(dot(r, r))
    return v - u * dot(u, v)


@njit(cache=True)
def reach_fade(J_i: np.ndarray) -> float:
    """1 away from a singular posture of arm i, 0 near one, linear in between (ALIGNED_REACH_SIGMA)."""
    s_min = np.linalg.svd(np.ascontiguousarray(J_i))[1][-1]
    high, low = ALIGNED_REACH_SIGMA
    return min(max((s_min - low) / (high - low), 0.0), 1.0)


@njit(cache=True)
def level_torque(J_i: np.ndarray, m: np.ndarray, sigma_min: float) -> np.ndarray:
    """The joint torques of a moment m (3,) [Nm] at arm i's TCP that do not move the TCP [Nm].

    J_r^T m, less its part in the range of J_p^T (the position rows): quasi-statically that part is
    what would displace the TCP, so what is left turns the TCP and leaves its position as soft as it
    was. At most HOLD_TAU_MAX_NM in norm.
    """
    tau = matTvec(np.ascontiguousarray(J_i[3:]), m)
    J_p = np.ascontiguousarray(J_i[:3])
    tau = tau - matTvec(J_p, damped_pinv_solve(np.ascontiguousarray(J_p.T), tau, sigma_min))
    norm = np.sqrt(dot(tau, tau))
    return tau * (HOLD_TAU_MAX_NM / norm) if norm > HOLD_TAU_MAX_NM else tau


@njit(cache=True)
def aligned_translation(
    J_1: np.ndarray,
    J_2: np.ndarray,
    dtau_1: np.ndarray,
    dtau_2: np.ndarray,
    sigma_min: float,
    force_state: np.ndarray,
    force_alpha: float,
) -> np.ndarray:
    """The aligned translation: the displacement copy of a pure TCP force, low-passed and faded [Nm].

    Equal forces displace differently posed (mirrored) arms differently (README, "the relative-error
    claim"). So: (1) each arm's push is estimated as a pure TCP force (tcp_force_estimate) and the other
    arm is displaced as the pushed one was (displacement_translation). (2) The forces copied are the
    estimates low-passed at ALIGNED_FORCE_CUTOFF_HZ: each arm's estimate errs by its model's inertia times
    the lag of the filtered acceleration, so through the copy each arm's motion feeds the other's
    estimate; near a singular posture, where the pseudo-inverses amplify, that loop exceeded one at the
    sampling rate and the arms chattered tick by tick. A push by a hand has no content up there. (3) The
    copy onto an arm fades out as that arm nears a singular posture (reach_fade): without it a 60 N push
    displaced the other arm into its stretched posture, where it diverged. The hands' orientation hold
    that this translation once carried is its own term now (orientation_hold_torque, switch tau_hold).

    Args:
        J_1, J_2: the arms' world-aligned TCP Jacobians (6, n_arm).
        dtau_1, dtau_2: expected minus measured joint torques (n_arm,) [Nm].
        sigma_min: the damping threshold of the pseudo-inverses (damped_pinv_solve).
        force_state (6,): the low-passed forces of both arms [N], updated in place (low_pass).
        force_alpha: the force filter's step gain [-].

    Returns:
        tau_vft (2 n_arm,).
    """
    f_1 = tcp_force_estimate(J_1, dtau_1, sigma_min)
    f_2 = tcp_force_estimate(J_2, dtau_2, sigma_min)
    low_pass(force_state[:3], f_1, force_alpha)
    low_pass(force_state[3:], f_2, force_alpha)
    f_1, f_2 = force_state[:3], force_state[3:]
    return np.concatenate(
        (
            reach_fade(J_1) * displacement_translation(J_2, J_1, f_2),
            reach_fade(J_2) * displacement_translation(J_1, J_2, f_1),
        )
    )


@njit(cache=True)
def orientation_hold_torque(
    J_1: np.ndarray,
    J_2: np.ndarray,
    e_abs_rot: np.ndarray,
    w_abs: np.ndarray,
    e_rel_rot: np.ndarray,
    w_rel: np.ndarray,
    p_reld_world: np.ndarray,
    sigma_min: float,
) -> np.ndarray:
    """tau_hold: the hands' orientation hold, a term the paper does not have (off by default) [Nm].

    The relative target R_abs p_reld turns with the absolute frame, which K_abs,rot barely holds, while
    the hands do not follow it. So both TCPs are held towards the absolute target orientation by
    HOLD_NM_PER_RAD on its error and HOLD_NMS_PER_RAD on the absolute angular velocity, only about the
    axes that swing the relative target (swing_component: a turn about the hands' line moves no target);
    and the hands' relative orientation is held with the same gains, half on each hand and in opposite
    senses (without it the mirrored hands turned apart, 0.53 rad at the Table I push against biman's
    0.13). Both act through torques that do not move the TCPs (level_torque), at most HOLD_TAU_MAX_NM
    per arm.

    Args:
        J_1, J_2: the arms' world-aligned TCP Jacobians (6, n_arm).
        e_abs_rot: the absolute orientation error (eq. abs_error) [rad]; w_abs: the absolute angular
            velocity [rad/s]; e_rel_rot, w_rel: the relative orientation error (eq. rel_error) [rad] and
            angular velocity w_2 - w_1 [rad/s]; p_reld_world: the desired relative position
            R_abs p_reld^abs [m].
        sigma_min: the damping threshold of the pseudo-inverses (damped_pinv_solve).

    Returns:
        tau_hold (2 n_arm,).
    """
    m = swing_component(HOLD_NM_PER_RAD * e_abs_rot - HOLD_NMS_PER_RAD * w_abs, p_reld_world)
    m_rel = 0.5 * (HOLD_NM_PER_RAD * e_rel_rot - HOLD_NMS_PER_RAD * w_rel)
    return np.concatenate((level_torque(J_1, m - m_rel, sigma_min), level_torque(J_2, m + m_rel, sigma_min)))


@njit(cache=True)
def nullspace_posture_torque(
    J: np.ndarray, K_s1: float, K_q: float, q_demo: np.ndarray, q: np.ndarray, sigma_min: float
) -> np.ndarray:
    """Eq. torque_ctrler2's second term: (I - (J^+)^T J^T) K_s1 K_q (q_demo - q) [Nm], J (12, n_q)."""
    tau0 = K_s1 * K_q * (q_demo - q)
    return tau0 - matTvec(J, damped_pinv_solve(np.ascontiguousarray(J.T), tau0, sigma_min))


@njit(cache=True)
def load_lever(F: np.ndarray, m: np.ndarray) -> np.ndarray:
    """The lever r (perpendicular to F) with m = r x F: r = F x m / |F|^2 [m]; 0 for a negligible F."""
    f2 = dot(F, F)
    return np.zeros(3) if f2 < 1e-6 else cross3(F, m) / f2


@njit(cache=True)
def expected_load_torque(
    J_actual: np.ndarray, R_actual: np.ndarray, wrench_d: np.ndarray, r_flange: np.ndarray
) -> np.ndarray:
    """The learned load torque re-expressed at the actual posture [Nm].

    The load's gravity is a constant world force F; its moment about the TCP is (R r) x F with r the
    load's lever in the flange frame. ``wrench_d = [F; m]`` and ``r_flange`` are recovered once from
    tau_rec at the desired posture (app.control.reference); here they are mapped with J(q)^T.
    """
    F = np.ascontiguousarray(wrench_d[:3])
    w = np.empty(6)
    copy_into(w[:3], F)
    copy_into(w[3:], cross3(matvec(R_actual, r_flange), F))
    return matTvec(J_actual, w)


@njit(cache=True)
def saturate_into(tau: np.ndarray, tau_max: np.ndarray) -> bool:
    """Clamp tau to the torque limits, in place; whether any joint was clamped (a NaN stays NaN, and counts)."""
    changed = False
    for j in range(tau.shape[0]):
        clamped = tau[j]
        if clamped < -tau_max[j]:
            clamped = -tau_max[j]
        if clamped > tau_max[j]:
            clamped = tau_max[j]
        changed = changed or clamped != tau[j]
        tau[j] = clamped
    return changed


@njit(cache=True)
def low_pass(state: np.ndarray, x: np.ndarray, alpha: float) -> None:
    """One step of a first-order low-pass filter: state += alpha (x - state), in place."""
    for j in range(x.shape[0]):
        state[j] += alpha * (x[j] - state[j])


@njit(cache=True)
def filtered_acceleration(state: np.ndarray, qd: np.ndarray, alpha: float, dt_s: float) -> np.ndarray:
    """A first-order low-passed finite difference of qd [rad/s^2], updating its state in place.

    state (1 + 2 n_q,): [has a previous sample, qd of that sample (n_q), the estimate (n_q)].
    """
    n = qd.shape[0]
    for j in range(n):
        if state[0] != 0.0:
            qdd = state[1 + n + j] + alpha * ((qd[j] - state[1 + j]) / dt_s - state[1 + n + j])
            # a joint at rest makes the estimate decay geometrically into subnormal numbers, whose
            # arithmetic costs the processor about a hundred times more: below this it is zero
            state[1 + n + j] = qdd if abs(qdd) > SUBNORMAL_GUARD else 0.0
        state[1 + j] = qd[j]
    state[0] = 1.0
    return state[1 + n :].copy()


@structref.register
class TickContextType(types.StructRef):
    """numba's type of TickContext."""

    def preprocess_fields(self, fields: tuple[tuple[str, types.Type], ...]) -> tuple[tuple[str, types.Type], ...]:
        return tuple((name, types.unliteral(t)) for name, t in fields)


class TickContext(structref.StructRefProxy):
    """What the tick reads besides the measurement, handed to compiled code as one object (so calling
    the tick costs one argument, not the dozens of arrays inside it).

    Fields: ref (the tabulated app.control.reference.Reference, a NamedTuple of arrays: typed here as a
    tuple so that this module, which reference.py imports, imports nothing back), par (LawParams),
    accel_state (see filtered_acceleration), force_state (the aligned translation's filtered forces, see
    aligned_translation), rigid (RigidBodyViews), out (the TermsTable the tick writes into).
    """

    # the fields' types, for mypy: compiled code reads them (the Python proxy object has no such attributes)
    ref: Any
    par: LawParams
    accel_state: np.ndarray
    force_state: np.ndarray
    rigid: RigidBodyViews
    out: TermsTable

    def __new__(cls, *fields: Any) -> TickContext:
        """TickContext(ref, par, accel_state, force_state, rigid, out), built by new_tick_context: structref's
        own constructor would be compiled anew in every process (it is not cached)."""
        return new_tick_context(*fields)  # type: ignore[no-any-return]


structref.define_proxy(TickContext, TickContextType, ["ref", "par", "accel_state", "force_state", "rigid", "out"])


@njit(cache=True)
def new_tick_context(
    ref: tuple[object, ...],
    par: LawParams,
    accel_state: np.ndarray,
    force_state: np.ndarray,
    rigid: RigidBodyViews,
    out: TermsTable,
) -> TickContext:
    """TickContext(...) compiled once and kept in numba's cache (TickContext.__new__ calls it)."""
    return TickContext(ref, par, accel_state, force_state, rigid, out)


@njit(cache=True)
def control_tick(
    ctx: TickContext,
    row: int,
    t_s: float,
    q: np.ndarray,
    qd: np.ndarray,
    tau_measured: np.ndarray,
) -> bool:
    """One control tick: every term of eq. final_ctrl written into row ``row`` of ``ctx.out``.

    Args:
        ctx: the reference, the configuration, the acceleration filter's state, pinocchio's M(q), nonlinear
            effects and TCP placements (ctx.rigid), and the output table.
        row: the row of ctx.out to write.
        t_s: time along the reference [s] (the reference holds its last row after the end).
        q, qd, tau_measured: the measured state and link-side joint torques (n_q,).

    Returns:
        Whether the torque limits clamped tau_u.
    """
    # The reference's, the views' and the table's arrays are taken out of their tuples here, before the first
    # call, and the tuples are not used again: a tuple of arrays held across calls costs a reference count
    # up and down per array (atomic operations; 0.2-0.3 us of the law alone, called in a loop), which numba
    # prunes only within one block of code. (The table's rows are reached through ctx.out at the end, each on its own.)
    ref, par, rigid = ctx.ref, ctx.par, ctx.rigid
    n = par.n_arm
    k = min(max(int(np.rint(t_s / ref.dt_s)), 0), ref.t_s.shape[0] - 1)
    q_d, qd_d, qdd_d, tau_rec_k, v_d = ref.q_d[k], ref.qd_d[k], ref.qdd_d[k], ref.tau_rec[k], ref.v_d[k]
    p_absd, R_absd, p_reld_abs, R_reld = ref.p_absd[k], ref.R_absd[k], ref.p_reld_abs[k], ref.R_reld[k]
    wrench_1, wrench_2 = ref.wrench_d[k, 0], ref.wrench_d[k, 1]
    r_flange_1, r_flange_2 = ref.r_flange[k, 0], ref.r_flange[k, 1]
    # the TCPs from their joints, as C-ordered arrays (M comes C-ordered: no copy): the functions below then
    # compile for the one layout the Python callers give them too, not once more for pinocchio's F order
    M, nle, J_world = rigid.M, rigid.nle, rigid.J
    p_joint_1, R_joint_1, p_local_1, R_local_1 = rigid.p_joint_1, rigid.R_joint_1, rigid.p_local_1, rigid.R_local_1
    p_joint_2, R_joint_2, p_local_2, R_local_2 = rigid.p_joint_2, rigid.R_joint_2, rigid.p_local_2, rigid.R_local_2
    M = np.ascontiguousarray(M)
    # arm 1's first column as 0 * n, an int64 like arm 2's n: for the literal 0 numba would compile a version
    # of tcp_from_joint of its own, on a first start's critical path (the warm-up compiles the int64 one)
    tcp_1 = tcp_from_joint(J_world, 0 * n, n, p_joint_1, R_joint_1, p_local_1, R_local_1)
    tcp_2 = tcp_from_joint(J_world, n, n, p_joint_2, R_joint_2, p_local_2, R_local_2)
    J_1, J_2 = tcp_1.J, tcp_2.J
    pose = task_pose(tcp_1, tcp_2)
    J = task_jacobian(J_1, J_2)
    qdd_est = filtered_acceleration(ctx.accel_state, qd, par.accel_alpha, par.dt_s)

    # every term is written into its row of the table as it is computed (no array of its own, no copy at the end)
    out = ctx.out
    f_dyn, tau_imp, tau_rec = out.f_dyn[row], out.tau_impedance[row], out.tau_rec[row]
    tau_biman, tau_vft, tau_hold = out.tau_biman[row], out.tau_vft[row], out.tau_hold[row]
    tau_ff, tau_u, tau_expected, dtau = out.tau_ff[row], out.tau_u[row], out.tau_expected[row], out.dtau[row]
    rigid_body_torque_into(f_dyn, M, nle, qdd_d)
    damping = par.damping
    for j in range(2 * n):
        f_dyn[j] += damping[j] * qd[j]
    joint_impedance_into(tau_imp, par.K_q, par.D_q, q_d, q, qd_d, qd)
    if par.tau_rec_on:
        copy_into(tau_rec, tau_rec_k)
    else:
        tau_rec[:] = 0.0

    zero = np.zeros(3)
    target = TaskTarget(p_absd, R_absd, p_reld_abs, R_reld, v_d[:6], zero, zero)
    e = out.e_task[row]
    task_error_into(e, pose, target)
    if par.tau_biman_on:
        symmetric_task_torque_into(tau_biman, J, par.K_task, e, par.D_task, v_d, qd)
        if par.redundant:
            add_into(tau_biman, nullspace_posture_torque(J, par.K_s1, par.K_q, q_d, q, par.sigma_min))
    else:
        tau_biman[:] = 0.0

    # expected link-side torque: the robot's rigid-body dynamics without its rotor inertia, at the
    # measured motion (acceleration from filtered differences of qd), plus the load
    rigid_body_torque_into(tau_expected, M, nle, qdd_est)
    armature = par.armature
    for j in range(2 * n):
        tau_expected[j] -= armature[j] * qdd_est[j]
    if par.expected_posture:
        add_into(tau_expected[:n], expected_load_torque(J_1, tcp_1.R, wrench_1, r_flange_1))
        add_into(tau_expected[n:], expected_load_torque(J_2, tcp_2.R, wrench_2, r_flange_2))
    else:
        add_into(tau_expected, tau_rec_k)
    for j in range(2 * n):
        dtau[j] = tau_expected[j] - tau_measured[j]
    dtau_1, dtau_2 = np.ascontiguousarray(dtau[:n]), np.ascontiguousarray(dtau[n:])
    f_1 = external_wrench(J_1, dtau_1, par.sigma_min)
    f_2 = external_wrench(J_2, dtau_2, par.sigma_min)
    copy_into(out.wrench_est[row, 0], f_1)
    copy_into(out.wrench_est[row, 1], f_2)
    if not par.tau_vft_on:
        tau_vft[:] = 0.0
    elif par.translation == FORCE:
        virtual_force_translation_into(tau_vft, J_1, J_2, f_1, f_2)
    elif par.translation == ALIGNED:
        copy_into(
            tau_vft, aligned_translation(J_1, J_2, dtau_1, dtau_2, par.sigma_min, ctx.force_state, par.force_alpha)
        )
    elif par.translation == DISPLACEMENT:
        copy_into(tau_vft[:n], displacement_translation(J_2, J_1, f_2[:3]))
        copy_into(tau_vft[n:], displacement_translation(J_1, J_2, f_1[:3]))
    else:  # no other code: Controller.set_config refuses unknown translations
        tau_vft[:] = 0.0

    if par.vft_pause_arm >= 0 and par.vft_pause_from_s <= t_s < par.vft_pause_to_s:
        tau_vft[par.vft_pause_arm * n : (par.vft_pause_arm + 1) * n] = 0.0

    if par.tau_hold_on:
        tau_hold_terms = orientation_hold_torque(
            J_1,
            J_2,
            np.ascontiguousarray(e[3:6]),
            matvec(np.ascontiguousarray(J[3:6]), qd),
            np.ascontiguousarray(e[9:12]),
            matvec(np.ascontiguousarray(J[9:12]), qd),
            matvec(pose.R_abs, p_reld_abs),
            par.sigma_min,
        )
        copy_into(tau_hold, tau_hold_terms)
    else:
        tau_hold[:] = 0.0

    for j in range(2 * n):
        tau_ff[j] = tau_rec[j] + tau_biman[j] + tau_vft[j] + tau_hold[j]
        tau_u[j] = tau_imp[j] + f_dyn[j] + tau_ff[j]
    saturated = saturate_into(tau_u, par.tau_max)
    copy_into(out.q_d[row], q_d)
    out.saturated[row] = saturated
    return saturated
