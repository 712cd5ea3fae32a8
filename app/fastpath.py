"""Fused per-tick kernels (numba) for the 1 kHz loop: the controller's laws and the plant's sensing.

The readable reference of every formula here is the pure numpy function (or pinocchio algorithm)
named in its docstring (app.controller, app.kinematics, app.sim); tests/test_fastpath.py checks each
kernel against it on random inputs. A Python-level call costs about as much as a few hundred
floating-point operations, so each tick crosses into compiled code as few times as it can: the
controller once (``controller_tick``: the reference row, the acceleration filter, the kinematics and
rnea of pinocchio's model, and every term of the control law), the plant twice (around MuJoCo's step).

Nothing is compiled at import: numba compiles (or loads from its on-disk cache, ``cache=True``) on
the first call. ``AVAILABLE`` is False when numba is missing or ``BIMANUAL_CMP_FASTPATH=0`` is set;
the callers then run the reference implementations.

Array layouts the kernels share with their callers (n_q joints, n = n_q / 2 per arm):

* reference table row (see ``reference_table``): q_d, qd_d, qdd_d, tau_rec (n_q each), p_absd (3),
  R_absd (9, row-major), p_reld_abs (3), R_reld (9), v_d (12), wrench_d (2 x 6), r_flange (2 x 3).
* controller parameters (see ``controller_params``).
* controller state: [has_prev, qd_prev (n_q), qdd_est (n_q)], the acceleration filter.
* controller output: the rows of n_q named in ``TERMS_ROWS``, then wrench_est (2 x 6) and e_task (12).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

try:  # numba is a dependency; without it (or with the switch off) the reference path runs
    import numba

    AVAILABLE = os.environ.get("BIMANUAL_CMP_FASTPATH", "1") != "0"
except ImportError:  # pragma: no cover - exercised only where numba is not installed
    numba = None  # type: ignore[assignment]
    AVAILABLE = False


def _njit(fn: Callable[..., Any]) -> Callable[..., Any]:
    """numba.njit with the on-disk cache, or the plain function where numba is missing.

    error_model="numpy": a division by zero gives inf or nan as in numpy, instead of raising.
    """
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, error_model="numpy")(fn)  # type: ignore[no-any-return]


# -- layouts ---------------------------------------------------------------------------------------

#: The controller output's rows of n_q values, in buffer order (the five recorded terms are adjacent).
TERMS_ROWS: tuple[str, ...] = (
    "tau_impedance",
    "f_dyn",
    "tau_expected",
    "dtau",
    "q_d",
    "tau_rec",
    "tau_biman",
    "tau_vft",
    "tau_ff",
    "tau_u",
)

# controller parameter slots (scalars), then per-joint vectors from P_VECTORS on
P_K_Q, P_ALPHA, P_DT, P_DT_ROW, P_SW_REC, P_SW_BIMAN, P_SW_VFT, P_POSTURE, P_FORCE, P_REDUNDANT, P_K_S1 = range(11)
P_SIGMA, P_DISP_SIGMA, P_DISP_GAIN = 11, 12, 13  # damped_pinv_solve's default, the displacement bounds
P_VECTORS = 14


def reference_table(ref: Any) -> np.ndarray:
    """The per-tick reference rows packed into one (N, 4 n_q + 66) array (layout in the module doc)."""
    n = len(ref.t_s)
    return np.ascontiguousarray(
        np.concatenate(
            (
                ref.q_d,
                ref.qd_d,
                ref.qdd_d,
                ref.tau_rec,
                ref.p_absd,
                ref.R_absd.reshape(n, 9),
                ref.p_reld_abs,
                ref.R_reld.reshape(n, 9),
                ref.v_d,
                ref.wrench_d.reshape(n, 12),
                ref.r_flange.reshape(n, 6),
            ),
            axis=1,
            dtype=float,
        )
    )


def controller_params(
    n_q: int,
    K_q: float,
    accel_alpha: float,
    dt_s: float,
    row_dt_s: float,
    switches: tuple[bool, bool, bool],
    posture: bool,
    force_translation: bool,
    redundant: bool,
    K_s1: float,
    sigma_bounds: tuple[float, float, float],
    D_q: np.ndarray,
    damping: np.ndarray,
    armature: np.ndarray,
    tau_max: np.ndarray,
    K_task: np.ndarray,
    D_task: np.ndarray,
    placements: np.ndarray,
) -> np.ndarray:
    """Everything constant between configuration changes, in one float array.

    dt_s is the acceleration filter's tick, row_dt_s the reference table's (Reference.row);
    sigma_bounds: damped_pinv_solve's default sigma_min, DISPLACEMENT_SIGMA_MIN_M and
    DISPLACEMENT_GAIN_MAX; placements (24,): per arm, the TCP frame's rotation (9, row-major) and
    translation (3) in its parent joint's frame.
    """
    head = [K_q, accel_alpha, dt_s, row_dt_s, *map(float, switches), float(posture), float(force_translation)]
    head += [float(redundant), K_s1, *sigma_bounds]
    out = np.concatenate([np.array(head, dtype=float), D_q, damping, armature, tau_max, K_task, D_task, placements])
    assert out.shape == (P_VECTORS + 4 * n_q + 24 + 24,)
    return out


def controller_state(n_q: int) -> np.ndarray:
    """A fresh controller state buffer (no previous qd, zero acceleration estimate)."""
    return np.zeros(1 + 2 * n_q)


# -- small linear algebra ---------------------------------------------------------------------------


@_njit
def cross_into(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a x b (app.kinematics.cross3)."""
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@_njit
def log3(R: np.ndarray) -> np.ndarray:
    """pinocchio.log3, transcribed from pinocchio's log3_impl (the rotation vector of R, |.| <= pi)."""
    eps = 2.220446049250313e-16
    prec = eps ** (1.0 / 3.0)  # TaylorSeriesExpansion::precision<2>
    # renormalize_rotation_matrix
    c0 = R[:, 0] / math.sqrt(R[0, 0] * R[0, 0] + R[1, 0] * R[1, 0] + R[2, 0] * R[2, 0])
    c1 = R[:, 1] / math.sqrt(R[0, 1] * R[0, 1] + R[1, 1] * R[1, 1] + R[2, 1] * R[2, 1])
    c2 = np.empty(3)
    cross_into(c0, c1, c2)
    c0n = np.empty(3)
    cross_into(c1, c2, c0n)
    Rn = np.empty((3, 3))
    Rn[:, 0] = c0n
    Rn[:, 1] = c1
    Rn[:, 2] = c2
    tr = Rn[0, 0] + Rn[1, 1] + Rn[2, 2]
    cos_value = (tr - 1.0) / 2.0
    out = np.empty(3)
    if cos_value >= -1.0 + prec:
        acos_expansion = math.sqrt(2.0 * (1.0 - cos_value) + eps * eps)
        if tr <= 3.0 - prec:
            theta = math.acos(cos_value) if tr >= -1.0 + prec else math.pi - acos_expansion
        else:
            theta = acos_expansion
        a0 = 0.5 * (Rn[2, 1] - Rn[1, 2])
        a1 = 0.5 * (Rn[0, 2] - Rn[2, 0])
        a2 = 0.5 * (Rn[1, 0] - Rn[0, 1])
        if theta >= prec:
            t = theta / math.sin(theta)
        else:
            n2 = a0 * a0 + a1 * a1 + a2 * a2
            t = 1.0 + n2 / 6.0 + n2 * n2 * 3.0 / 40.0
        out[0] = t * a0
        out[1] = t * a1
        out[2] = t * a2
        return out
    # near pi: the axis from the largest diagonal entry (internal::compute_theta_axis)
    v0 = 2.0 * Rn[0, 0] - tr + 1.0
    v1 = 2.0 * Rn[1, 1] - tr + 1.0
    v2 = 2.0 * Rn[2, 2] - tr + 1.0
    if v0 >= v1:
        i0, val = (0, v0) if v0 >= v2 else (2, v2)
    else:
        i0, val = (1, v1) if v1 >= v2 else (2, v2)
    i1 = (i0 + 1) % 3
    i2 = (i0 + 2) % 3
    s = math.sqrt(val + eps + eps * eps) * (1.0 if Rn[i2, i1] >= Rn[i1, i2] else -1.0)
    axis = np.empty(3)
    axis[i0] = s / 2.0
    axis[i1] = 1.0 / (2.0 * s) * (Rn[i1, i0] + Rn[i0, i1])
    axis[i2] = 1.0 / (2.0 * s) * (Rn[i2, i0] + Rn[i0, i2])
    w = 1.0 / (2.0 * s) * (Rn[i2, i1] - Rn[i1, i2])
    axis_norm = math.sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
    theta = 2.0 * math.atan2(axis_norm, w)
    for i in range(3):
        out[i] = theta * (axis[i] / axis_norm)
    return out


@_njit
def exp3(v: np.ndarray) -> np.ndarray:
    """pinocchio.exp3, transcribed from pinocchio's exp3 (the rotation matrix of a rotation vector)."""
    eps = 2.220446049250313e-16
    prec = eps ** (1.0 / 4.0)  # TaylorSeriesExpansion::precision<3>
    t2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + eps * eps
    t = math.sqrt(t2)
    st, ct = math.sin(t), math.cos(t)
    if t > prec:
        a_vxvx = (1.0 - ct) / t2
        a_vx = st / t
    else:
        a_vxvx = 0.5 - t2 / 24.0
        a_vx = 1.0 - t2 / 6.0
        ct = 1.0 - t2 / 2.0
    res = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            res[i, j] = a_vxvx * v[i] * v[j]
    res[0, 1] -= a_vx * v[2]
    res[1, 0] += a_vx * v[2]
    res[0, 2] += a_vx * v[1]
    res[2, 0] -= a_vx * v[1]
    res[1, 2] -= a_vx * v[0]
    res[2, 1] += a_vx * v[0]
    for i in range(3):
        res[i, i] += ct
    return res


@_njit
def lu_solve(A: np.ndarray, b: np.ndarray, x: np.ndarray) -> bool:
    """x = A^-1 b by LU with partial pivoting (LAPACK dgesv's method); False if A is singular."""
    n = A.shape[0]
    M = A.copy()
    for i in range(n):
        x[i] = b[i]
    for c in range(n):
        p = c
        big = abs(M[c, c])
        for r in range(c + 1, n):
            if abs(M[r, c]) > big:
                big = abs(M[r, c])
                p = r
        if not big > 0.0:
            return False
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            x[c], x[p] = x[p], x[c]
        inv = 1.0 / M[c, c]
        for r in range(c + 1, n):
            f = M[r, c] * inv
            if f != 0.0:
                for j in range(c + 1, n):
                    M[r, j] -= f * M[c, j]
                x[r] -= f * x[c]
    for c in range(n - 1, -1, -1):
        s = x[c]
        for j in range(c + 1, n):
            s -= M[c, j] * x[j]
        x[c] = s / M[c, c]
    return True


@_njit
def damped_pinv_solve(J: np.ndarray, b: np.ndarray, sigma_min: float, x: np.ndarray) -> bool:
    """x = J^+ b, damped near singularities (app.kinematics.damped_pinv_solve); False: not finite."""
    m, n = J.shape
    if m == n and lu_solve(J, b, x):
        xx = 0.0
        bb = 0.0
        for i in range(n):
            xx += x[i] * x[i]
            bb += b[i] * b[i]
        if sigma_min * sigma_min * xx <= bb:
            return True
    for i in range(m):
        if not math.isfinite(b[i]):
            return False
        for j in range(n):
            if not math.isfinite(J[i, j]):
                return False
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    s_last = s[-1]
    lam2 = 0.0 if s_last >= sigma_min else (1.0 - (s_last / sigma_min) ** 2) * sigma_min**2
    r = len(s)
    for i in range(n):
        x[i] = 0.0
    for k in range(r):
        ub = 0.0
        for i in range(m):
            ub += U[i, k] * b[i]
        g = (s[k] / (s[k] * s[k] + lam2)) * ub
        for i in range(n):
            x[i] += Vt[k, i] * g
    return True


# -- rigid-body kinematics and dynamics (pinocchio's algorithms, for the model's revolute joints) ----

#: Columns of a model table row (see ``model_table``): parent, placement R (9) and p (3), axis (3),
#: mass, lever (3), rotational inertia about the centre of mass (9), armature. Row 0: gravity (3),
#: then the parent joints of the two TCP frames.
MODEL_COLUMNS = 30


def model_table(model: Any, tcp_joints: tuple[int, int]) -> np.ndarray | None:
    """pinocchio's model as one array for ``rigid_body``, or None if it has a joint other than a
    one-degree-of-freedom revolute joint whose q and v index is its joint index minus one."""
    import pinocchio as pin

    rows = np.zeros((model.njoints, MODEL_COLUMNS))
    rows[0, 0:3] = model.gravity.linear
    rows[0, 3:5] = tcp_joints
    q0 = pin.neutral(model)
    for i in range(1, model.njoints):
        joint = model.joints[i]
        if joint.nq != 1 or joint.nv != 1 or joint.idx_q != i - 1 or joint.idx_v != i - 1:
            return None
        jdata = joint.createData()
        joint.calc(jdata, q0)
        S = np.asarray(jdata.S, dtype=float).reshape(6)
        if np.any(S[:3] != 0.0) or abs(float(np.linalg.norm(S[3:])) - 1.0) > 1e-12:
            return None  # not a revolute joint
        placement, inertia = model.jointPlacements[i], model.inertias[i]
        rows[i, 0] = model.parents[i]
        rows[i, 1:10] = placement.rotation.reshape(9)
        rows[i, 10:13] = placement.translation
        rows[i, 13:16] = S[3:]
        rows[i, 16] = inertia.mass
        rows[i, 17:20] = inertia.lever
        rows[i, 20:29] = inertia.inertia.reshape(9)
        rows[i, 29] = model.armature[i - 1]
    return rows


@_njit
def rigid_body(
    mt: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    qdd_a: np.ndarray,
    qdd_b: np.ndarray,
    oR: np.ndarray,
    op: np.ndarray,
    Jw: np.ndarray,
    tau_a: np.ndarray,
    tau_b: np.ndarray,
) -> None:
    """pinocchio's computeJointJacobians and rnea at two accelerations, in one pass.

    Out: oR (nj, 3, 3), op (nj, 3) the joint placements (data.oMi), Jw (6, n_q) the world-frame joint
    Jacobian (data.J), tau_a, tau_b = rnea(q, qd, qdd_a), rnea(q, qd, qdd_b), which includes the
    model's armature (rotor inertia) as pinocchio's does. Spatial vectors are [linear; angular] in
    each joint's frame, as pinocchio's (RneaForwardStep, RneaBackwardStep).
    """
    nj = mt.shape[0]
    liR = np.empty((nj, 3, 3))
    v = np.zeros((nj, 6))
    a = np.zeros((2, nj, 6))
    f = np.zeros((2, nj, 6))
    Rq = np.empty((3, 3))
    h = np.empty(6)
    t3 = np.empty(3)
    for r in range(3):
        for c in range(3):
            oR[0, r, c] = 1.0 if r == c else 0.0
        op[0, r] = 0.0
        a[0, 0, r] = -mt[0, r]  # a_gf[0] = -gravity
        a[1, 0, r] = -mt[0, r]
    for i in range(1, nj):
        par = int(mt[i, 0])
        j = i - 1
        ux, uy, uz = mt[i, 13], mt[i, 14], mt[i, 15]
        sq, cq = math.sin(q[j]), math.cos(q[j])
        c1 = 1.0 - cq
        Rq[0, 0] = cq + ux * ux * c1
        Rq[0, 1] = ux * uy * c1 - uz * sq
        Rq[0, 2] = ux * uz * c1 + uy * sq
        Rq[1, 0] = ux * uy * c1 + uz * sq
        Rq[1, 1] = cq + uy * uy * c1
        Rq[1, 2] = uy * uz * c1 - ux * sq
        Rq[2, 0] = ux * uz * c1 - uy * sq
        Rq[2, 1] = uy * uz * c1 + ux * sq
        Rq[2, 2] = cq + uz * uz * c1
        # liMi = jointPlacement * M_joint(q) (a rotation), oMi = oMi[parent] * liMi
        for r in range(3):
            P0, P1, P2 = mt[i, 1 + 3 * r], mt[i, 2 + 3 * r], mt[i, 3 + 3 * r]
            for cc in range(3):
                liR[i, r, cc] = P0 * Rq[0, cc] + P1 * Rq[1, cc] + P2 * Rq[2, cc]
        Li = liR[i]
        for r in range(3):
            O0, O1, O2 = oR[par, r, 0], oR[par, r, 1], oR[par, r, 2]
            for cc in range(3):
                oR[i, r, cc] = O0 * Li[0, cc] + O1 * Li[1, cc] + O2 * Li[2, cc]
            op[i, r] = op[par, r] + (O0 * mt[i, 10] + O1 * mt[i, 11] + O2 * mt[i, 12])
        # the world Jacobian's column: oMi.act(S) with S = [0; axis]
        for r in range(3):
            t3[r] = oR[i, r, 0] * ux + oR[i, r, 1] * uy + oR[i, r, 2] * uz
            Jw[3 + r, j] = t3[r]
        Jw[0, j] = op[i, 1] * t3[2] - op[i, 2] * t3[1]
        Jw[1, j] = op[i, 2] * t3[0] - op[i, 0] * t3[2]
        Jw[2, j] = op[i, 0] * t3[1] - op[i, 1] * t3[0]
        # v_i = liMi^-1 v_parent + S qd
        wq0, wq1, wq2 = ux * qd[j], uy * qd[j], uz * qd[j]
        if par > 0:
            act_inv(liR[i], mt[i, 10:13], v[par], v[i])
        v[i, 3] += wq0
        v[i, 4] += wq1
        v[i, 5] += wq2
        # a_i = v_i x (S qd) + S qdd + liMi^-1 a_parent
        for b in range(2):
            qdd = qdd_a[j] if b == 0 else qdd_b[j]
            ai = a[b, i]
            act_inv(liR[i], mt[i, 10:13], a[b, par], ai)
            ai[0] += v[i, 1] * wq2 - v[i, 2] * wq1
            ai[1] += v[i, 2] * wq0 - v[i, 0] * wq2
            ai[2] += v[i, 0] * wq1 - v[i, 1] * wq0
            ai[3] += v[i, 4] * wq2 - v[i, 5] * wq1 + ux * qdd
            ai[4] += v[i, 5] * wq0 - v[i, 3] * wq2 + uy * qdd
            ai[5] += v[i, 3] * wq1 - v[i, 4] * wq0 + uz * qdd
        # f_i = I a_i + v_i x* (I v_i)
        inertia_times(mt[i], v[i], h)
        for b in range(2):
            fi = f[b, i]
            inertia_times(mt[i], a[b, i], fi)
            vi = v[i]
            fi[0] += vi[4] * h[2] - vi[5] * h[1]
            fi[1] += vi[5] * h[0] - vi[3] * h[2]
            fi[2] += vi[3] * h[1] - vi[4] * h[0]
            fi[3] += vi[4] * h[5] - vi[5] * h[4] + vi[1] * h[2] - vi[2] * h[1]
            fi[4] += vi[5] * h[3] - vi[3] * h[5] + vi[2] * h[0] - vi[0] * h[2]
            fi[5] += vi[3] * h[4] - vi[4] * h[3] + vi[0] * h[1] - vi[1] * h[0]
    for i in range(nj - 1, 0, -1):
        par = int(mt[i, 0])
        j = i - 1
        for b in range(2):
            fi = f[b, i]
            t = mt[i, 13] * fi[3] + mt[i, 14] * fi[4] + mt[i, 15] * fi[5]
            if b == 0:
                tau_a[j] = t + mt[i, 29] * qdd_a[j]
            else:
                tau_b[j] = t + mt[i, 29] * qdd_b[j]
            if par > 0:  # f_parent += liMi.act(f_i)
                R = liR[i]
                for r in range(3):
                    t3[r] = R[r, 0] * fi[0] + R[r, 1] * fi[1] + R[r, 2] * fi[2]
                p0, p1, p2 = mt[i, 10], mt[i, 11], mt[i, 12]
                fp = f[b, par]
                for r in range(3):
                    fp[r] += t3[r]
                fp[3] += R[0, 0] * fi[3] + R[0, 1] * fi[4] + R[0, 2] * fi[5] + (p1 * t3[2] - p2 * t3[1])
                fp[4] += R[1, 0] * fi[3] + R[1, 1] * fi[4] + R[1, 2] * fi[5] + (p2 * t3[0] - p0 * t3[2])
                fp[5] += R[2, 0] * fi[3] + R[2, 1] * fi[4] + R[2, 2] * fi[5] + (p0 * t3[1] - p1 * t3[0])


@_njit
def act_inv(R: np.ndarray, p: np.ndarray, m: np.ndarray, out: np.ndarray) -> None:
    """out = M^-1 m for the placement M = (R, p) and a motion m = [v; w]: [R^T (v - p x w); R^T w]."""
    d0 = m[0] - (p[1] * m[5] - p[2] * m[4])
    d1 = m[1] - (p[2] * m[3] - p[0] * m[5])
    d2 = m[2] - (p[0] * m[4] - p[1] * m[3])
    for r in range(3):
        out[r] = R[0, r] * d0 + R[1, r] * d1 + R[2, r] * d2
        out[3 + r] = R[0, r] * m[3] + R[1, r] * m[4] + R[2, r] * m[5]


@_njit
def inertia_times(row: np.ndarray, m: np.ndarray, out: np.ndarray) -> None:
    """out = I m, the spatial inertia of a model table row times a motion: [mass (v - c x w); I_c w + c x f]."""
    mass = row[16]
    c0, c1, c2 = row[17], row[18], row[19]
    f0 = mass * (m[0] - (c1 * m[5] - c2 * m[4]))
    f1 = mass * (m[1] - (c2 * m[3] - c0 * m[5]))
    f2 = mass * (m[2] - (c0 * m[4] - c1 * m[3]))
    out[0], out[1], out[2] = f0, f1, f2
    for r in range(3):
        out[3 + r] = row[20 + 3 * r] * m[3] + row[21 + 3 * r] * m[4] + row[22 + 3 * r] * m[5]
    out[3] += c1 * f2 - c2 * f1
    out[4] += c2 * f0 - c0 * f2
    out[5] += c0 * f1 - c1 * f0


@_njit
def controller_tick(
    t_s: float,
    q: np.ndarray,
    qd: np.ndarray,
    tau_m: np.ndarray,
    mt: np.ndarray,
    table: np.ndarray,
    par: np.ndarray,
    state: np.ndarray,
    out: np.ndarray,
) -> int:
    """The whole controller tick: controller_pre, rigid_body, controller_step.

    Returns controller_step's status, or -1 (nothing done) for a time Reference.row refuses.
    """
    n_q = q.shape[0]
    qdd_d = np.empty(n_q)
    k = controller_pre(t_s, qd, table, par, state, qdd_d)
    if k < 0:
        return -1
    nj = mt.shape[0]
    oR = np.empty((nj, 3, 3))
    op = np.empty((nj, 3))
    Jw = np.empty((6, n_q))
    rnea_d = np.empty(n_q)
    rnea_e = np.empty(n_q)
    rigid_body(mt, q, qd, qdd_d, state[1 + n_q : 1 + 2 * n_q], oR, op, Jw, rnea_d, rnea_e)
    j1, j2 = int(mt[0, 3]), int(mt[0, 4])
    return controller_step(Jw, oR[j1], op[j1], oR[j2], op[j2], rnea_d, rnea_e, q, qd, tau_m, table, k, par, state, out)


# -- the controller --------------------------------------------------------------------------------


@_njit
def mat3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A @ B for 3x3 arrays."""
    C = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            C[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]
    return C


@_njit
def mat3_tn(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A.T @ B for 3x3 arrays."""
    C = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            C[r, c] = A[0, r] * B[0, c] + A[1, r] * B[1, c] + A[2, r] * B[2, c]
    return C


@_njit
def relative_and_absolute_rotation(R1: np.ndarray, R2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """kinematics.relative_rotation and absolute_rotation: R_12 = R_1^T R_2, R_abs = R_1 exp(log(R_12) / 2)."""
    R12 = mat3_tn(R1, R2)
    h = log3(R12)
    for i in range(3):
        h[i] = 0.5 * h[i]
    return R12, mat3(R1, exp3(h))


@_njit
def add_task_jacobian_times(J: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out (12,) += J_task x for J_task = [J_1/2, J_2/2; -J_1, J_2] (kinematics.task_jacobian), J (2, 6, n)."""
    n = J.shape[2]
    for i in range(2):
        sign = -1.0 if i == 0 else 1.0
        for r in range(6):
            for c in range(n):
                a = J[i, r, c] * x[i * n + c]
                out[r] += 0.5 * a
                out[6 + r] += sign * a


@_njit
def vee_error(Rd: np.ndarray, R: np.ndarray, out: np.ndarray) -> None:
    """kinematics.orientation_error(R, Rd): vee(M - M^T) / 2 with M = Rd R^T, into out (3,)."""
    M = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            M[r, c] = Rd[r, 0] * R[c, 0] + Rd[r, 1] * R[c, 1] + Rd[r, 2] * R[c, 2]
    out[0] = 0.5 * (M[2, 1] - M[1, 2])
    out[1] = 0.5 * (M[0, 2] - M[2, 0])
    out[2] = 0.5 * (M[1, 0] - M[0, 1])


@_njit
def tcp_frames(
    Jw: np.ndarray,
    R1j: np.ndarray,
    p1j: np.ndarray,
    R2j: np.ndarray,
    p2j: np.ndarray,
    placements: np.ndarray,
    Rs: np.ndarray,
    ps: np.ndarray,
    J: np.ndarray,
) -> None:
    """ArmKinematics.tcp_states from the joint placements: Rs (2, 3, 3), ps (2, 3), J (2, 6, n).

    The TCP placements are oMf = oMi * placement (placements: per arm R (9, row-major), p (3)), the
    Jacobians LOCAL_WORLD_ALIGNED as pinocchio's getFrameJacobian makes them from the world Jacobian
    Jw: its linear rows moved to the TCP, the arm's own columns.
    """
    n = J.shape[2]
    for i in range(2):
        Rj = R1j if i == 0 else R2j
        pj = p1j if i == 0 else p2j
        b = 12 * i
        for r in range(3):
            s = pj[r]
            for c in range(3):
                Rs[i, r, c] = (
                    Rj[r, 0] * placements[b + c] + Rj[r, 1] * placements[b + 3 + c] + Rj[r, 2] * placements[b + 6 + c]
                )
                s += Rj[r, c] * placements[b + 9 + c]
            ps[i, r] = s
        for c in range(n):
            col = i * n + c
            w0, w1, w2 = Jw[3, col], Jw[4, col], Jw[5, col]
            J[i, 0, c] = Jw[0, col] - (ps[i, 1] * w2 - ps[i, 2] * w1)
            J[i, 1, c] = Jw[1, col] - (ps[i, 2] * w0 - ps[i, 0] * w2)
            J[i, 2, c] = Jw[2, col] - (ps[i, 0] * w1 - ps[i, 1] * w0)
            J[i, 3, c] = w0
            J[i, 4, c] = w1
            J[i, 5, c] = w2


@_njit
def reference_rows(
    mt: np.ndarray,
    placements: np.ndarray,
    q_d: np.ndarray,
    qd_d: np.ndarray,
    tau_rec: np.ndarray,
    sigma_min: float,
    task: np.ndarray,
    wrench: np.ndarray,
    lever: np.ndarray,
) -> bool:
    """controller.build_reference's loop: per row the task targets and the load's wrench and lever.

    task (N, 36): p_absd (3), R_absd (9), p_reld_abs (3), R_reld (9), v_d (12); wrench (N, 2, 6) and
    lever (N, 2, 3) as Reference's. False if a value is not finite (the caller then runs the loop).
    """
    N, n_q = q_d.shape
    n = n_q // 2
    nj = mt.shape[0]
    j1, j2 = int(mt[0, 3]), int(mt[0, 4])
    oR = np.empty((nj, 3, 3))
    op = np.empty((nj, 3))
    Jw = np.empty((6, n_q))
    tau = np.empty(n_q)
    zero = np.zeros(n_q)
    Rs = np.empty((2, 3, 3))
    ps = np.empty((2, 3))
    J = np.empty((2, 6, n))
    x = np.empty(6)
    for k in range(N):
        rigid_body(mt, q_d[k], zero, zero, zero, oR, op, Jw, tau, tau)
        tcp_frames(Jw, oR[j1], op[j1], oR[j2], op[j2], placements, Rs, ps, J)
        R12, R_abs = relative_and_absolute_rotation(Rs[0], Rs[1])
        row = task[k]
        for r in range(3):
            row[r] = 0.5 * (ps[0, r] + ps[1, r])
            # R_abs^T p_rel
            row[12 + r] = (
                R_abs[0, r] * (ps[1, 0] - ps[0, 0])
                + R_abs[1, r] * (ps[1, 1] - ps[0, 1])
                + R_abs[2, r] * (ps[1, 2] - ps[0, 2])
            )
            for c in range(3):
                row[3 + 3 * r + c] = R_abs[r, c]
                row[15 + 3 * r + c] = R12[r, c]
        # v_d = J qd_d with J = [J_1/2, J_2/2; -J_1, J_2]
        for r in range(12):
            row[24 + r] = 0.0
        add_task_jacobian_times(J, qd_d[k], row[24:36])
        for i in range(2):
            if not damped_pinv_solve(J[i].T.copy(), tau_rec[k, i * n : (i + 1) * n], sigma_min, x):
                return False
            for r in range(6):
                wrench[k, i, r] = x[r]
            # load_lever: r = F x m / |F|^2 (0 for a negligible F), into the flange frame
            f2 = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
            lw = np.zeros(3)
            if f2 >= 1e-6:
                lw[0] = (x[1] * x[5] - x[2] * x[4]) / f2
                lw[1] = (x[2] * x[3] - x[0] * x[5]) / f2
                lw[2] = (x[0] * x[4] - x[1] * x[3]) / f2
            for r in range(3):
                lever[k, i, r] = Rs[i, 0, r] * lw[0] + Rs[i, 1, r] * lw[1] + Rs[i, 2, r] * lw[2]
        for r in range(36):
            if not math.isfinite(row[r]):
                return False
    return True


@_njit
def controller_pre(t_s: float, qd: np.ndarray, table: np.ndarray, par: np.ndarray, state: np.ndarray,
                   qdd_d: np.ndarray) -> int:
    """Reference.row(t_s), that row's qdd_d, and Controller._estimate_acceleration's filter update.

    Returns the row, or -1 (state untouched) for a non-finite time, which Reference.row refuses.
    """
    n_q = qdd_d.shape[0]
    x = t_s / par[P_DT_ROW]
    if not math.isfinite(x):
        return -1
    x = np.rint(x)  # round half to even, as Python's round
    last = table.shape[0] - 1
    k = 0 if x < 0.0 else (last if x > last else int(x))
    for j in range(n_q):
        qdd_d[j] = table[k, 2 * n_q + j]
    # first-order low-pass of the finite difference of qd
    alpha = par[P_ALPHA]
    dt = par[P_DT]
    if state[0] != 0.0:
        for j in range(n_q):
            raw = (qd[j] - state[1 + j]) / dt
            state[1 + n_q + j] += alpha * (raw - state[1 + n_q + j])
    for j in range(n_q):
        state[1 + j] = qd[j]
    state[0] = 1.0
    return k


@_njit
def controller_step(
    Jw: np.ndarray,
    R1j: np.ndarray,
    p1j: np.ndarray,
    R2j: np.ndarray,
    p2j: np.ndarray,
    rnea_d: np.ndarray,
    rnea_e: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    tau_m: np.ndarray,
    table: np.ndarray,
    k: int,
    par: np.ndarray,
    state: np.ndarray,
    out: np.ndarray,
) -> int:
    """Controller._reference_terms for one tick, fused: 1 if tau_u was clamped, 0 if not, 2 to fall back.

    Jw: pinocchio's world-frame joint Jacobian (6, n_q) after computeJointJacobians; RXj, pXj: the
    placement of each TCP's parent joint (data.oMi); rnea_d, rnea_e: pinocchio's rnea at qdd_d and
    at qdd_est. Fall back (2) means a value this kernel does not reproduce (a non-finite one, which the
    reference path may refuse): the caller then runs the reference path on the same inputs.
    """
    n_q = q.shape[0]
    n = n_q // 2
    o = 4 * n_q  # start of the task-space part of a reference row
    v = P_VECTORS
    o_kt = v + 4 * n_q  # K_task, then D_task, then the TCP placements
    o_w = 10 * n_q  # wrench_est, then e_task, in out
    o_e = o_w + 12
    K_q = par[P_K_Q]

    Rs = np.empty((2, 3, 3))
    ps = np.empty((2, 3))
    J = np.empty((2, 6, n))
    tcp_frames(Jw, R1j, p1j, R2j, p2j, par[o_kt + 24 : o_kt + 48], Rs, ps, J)
    R1 = Rs[0]

    # task pose (kinematics.task_pose): R_abs = R_1 exp(log(R_1^T R_2) / 2), R_rel = R_1^T R_2
    R12, R_abs = relative_and_absolute_rotation(R1, Rs[1])

    # task error (kinematics.task_error)
    R_d = np.empty((3, 3))
    for r in range(3):
        for c in range(3):
            R_d[r, c] = table[k, o + 3 + 3 * r + c]
    vee_error(R_d, R_abs, out[o_e + 3 : o_e + 6])
    for r in range(3):
        out[o_e + r] = table[k, o + r] - 0.5 * (ps[0, r] + ps[1, r])
        pr = 0.0
        for c in range(3):
            pr += R_abs[r, c] * table[k, o + 12 + c]
            R_d[r, c] = table[k, o + 15 + 3 * r + c]
        out[o_e + 6 + r] = pr - (ps[1, r] - ps[0, r])
    er = np.empty(3)
    vee_error(R_d, R12, er)
    for r in range(3):
        out[o_e + 9 + r] = R1[r, 0] * er[0] + R1[r, 1] * er[1] + R1[r, 2] * er[2]

    # rows of out, in TERMS_ROWS order
    tau_imp, f_dyn, tau_exp, dtau, q_d_out = 0, n_q, 2 * n_q, 3 * n_q, 4 * n_q
    tau_rec, tau_biman, tau_vft, tau_ff, tau_u = 5 * n_q, 6 * n_q, 7 * n_q, 8 * n_q, 9 * n_q
    sw_rec = par[P_SW_REC] != 0.0
    for j in range(n_q):
        out[tau_imp + j] = K_q * (table[k, j] - q[j]) + par[v + j] * (table[k, n_q + j] - qd[j])
        out[f_dyn + j] = rnea_d[j] + par[v + n_q + j] * qd[j]
        out[tau_rec + j] = table[k, 3 * n_q + j] if sw_rec else 0.0
        out[q_d_out + j] = table[k, j]

    # tau_biman = J^T (K_task e + D_task (v_d - J qd)) with J = [J_1/2, J_2/2; -J_1, J_2]
    if par[P_SW_BIMAN] != 0.0:
        Jqd = np.zeros(12)
        add_task_jacobian_times(J, qd, Jqd)
        w = np.empty(12)
        for r in range(12):
            w[r] = par[o_kt + r] * out[o_e + r] + par[o_kt + 12 + r] * (table[k, o + 24 + r] - Jqd[r])
        for i in range(2):
            sign = -1.0 if i == 0 else 1.0
            for c in range(n):
                s = 0.0
                for r in range(6):
                    s += 0.5 * J[i, r, c] * w[r] + sign * J[i, r, c] * w[6 + r]
                out[tau_biman + i * n + c] = s
        if par[P_REDUNDANT] != 0.0 and not nullspace_posture_into(
            J, par[P_K_S1] * K_q, table[k, 0:n_q], q, par[P_SIGMA], out[tau_biman : tau_biman + n_q]
        ):
            return 2
    else:
        out[tau_biman : tau_biman + n_q] = 0.0

    # expected torque: rigid-body dynamics at the measured motion, plus the load
    for j in range(n_q):
        out[tau_exp + j] = rnea_e[j] - par[v + 2 * n_q + j] * state[1 + n_q + j]
    if par[P_POSTURE] != 0.0:  # controller.expected_load_torque per arm
        wl = np.empty(6)
        r_w = np.empty(3)
        for i in range(2):
            b = o + 36 + 6 * i
            for r in range(3):
                wl[r] = table[k, b + r]
                r_w[r] = (
                    Rs[i, r, 0] * table[k, o + 48 + 3 * i]
                    + Rs[i, r, 1] * table[k, o + 49 + 3 * i]
                    + Rs[i, r, 2] * table[k, o + 50 + 3 * i]
                )
            cross_into(r_w, wl[0:3], wl[3:6])
            for c in range(n):
                s = 0.0
                for r in range(6):
                    s += J[i, r, c] * wl[r]
                out[tau_exp + i * n + c] += s
    else:
        for j in range(n_q):
            out[tau_exp + j] += table[k, 3 * n_q + j]
    for j in range(n_q):
        out[dtau + j] = out[tau_exp + j] - tau_m[j]

    # the estimated external wrenches f_i = (J_i^+)^T dtau_i (controller.external_wrench)
    x = np.empty(6)
    for i in range(2):
        if not damped_pinv_solve(J[i].T.copy(), out[dtau + i * n : dtau + (i + 1) * n], par[P_SIGMA], x):
            return 2
        for r in range(6):
            out[o_w + 6 * i + r] = x[r]

    # tau_vft: [J_1^T f_2; J_2^T f_1], or the displacement translation
    if par[P_SW_VFT] == 0.0:
        out[tau_vft : tau_vft + n_q] = 0.0
    elif par[P_FORCE] != 0.0:
        for i in range(2):
            b = o_w + 6 * (1 - i)
            for c in range(n):
                s = 0.0
                for r in range(6):
                    s += J[i, r, c] * out[b + r]
                out[tau_vft + i * n + c] = s
    else:
        for i in range(2):
            b = o_w + 6 * (1 - i)
            tau_i = out[tau_vft + i * n : tau_vft + (i + 1) * n]
            if not displacement_into(J[1 - i], J[i], out[b : b + 3], par[P_DISP_SIGMA], par[P_DISP_GAIN], tau_i):
                return 2

    saturated = 0
    for j in range(n_q):
        out[tau_ff + j] = out[tau_rec + j] + out[tau_biman + j] + out[tau_vft + j]
        raw = out[tau_imp + j] + out[f_dyn + j] + out[tau_ff + j]
        t_max = par[v + 3 * n_q + j]
        clamped = min(max(raw, -t_max), t_max)
        out[tau_u + j] = clamped
        if clamped != raw:
            saturated = 1
    for i in range(out.shape[0]):
        if not math.isfinite(out[i]):
            return 2
    return saturated


@_njit
def nullspace_posture_into(
    J: np.ndarray, gain: float, q_demo: np.ndarray, q: np.ndarray, sigma_min: float, tau: np.ndarray
) -> bool:
    """tau += (I - (J^+)^T J^T) gain (q_demo - q) (controller.nullspace_posture_torque), J per arm (2, 6, n)."""
    n = J.shape[2]
    n_q = 2 * n
    JT = np.zeros((n_q, 12))  # the task Jacobian's transpose
    for i in range(2):
        sign = -1.0 if i == 0 else 1.0
        for c in range(n):
            for r in range(6):
                JT[i * n + c, r] = 0.5 * J[i, r, c]
                JT[i * n + c, 6 + r] = sign * J[i, r, c]
    tau0 = np.empty(n_q)
    for j in range(n_q):
        tau0[j] = gain * (q_demo[j] - q[j])
    y = np.empty(12)
    if not damped_pinv_solve(JT, tau0, sigma_min, y):
        return False
    for j in range(n_q):
        s = 0.0
        for r in range(12):
            s += JT[j, r] * y[r]
        tau[j] = tau[j] + (tau0[j] - s)
    return True


@_njit
def displacement_into(
    J_from: np.ndarray, J_to: np.ndarray, f_from: np.ndarray, sigma_min: float, gain_max: float, tau: np.ndarray
) -> bool:
    """controller.displacement_translation into tau (n,); J_from, J_to (6, n)."""
    n = J_from.shape[1]
    g = np.empty(n)  # J_p,from^T f
    for c in range(n):
        g[c] = J_from[0, c] * f_from[0] + J_from[1, c] * f_from[1] + J_from[2, c] * f_from[2]
    dx = np.empty(3)
    for r in range(3):
        s = 0.0
        for c in range(n):
            s += J_from[r, c] * g[c]
        dx[r] = s
    if not damped_pinv_solve(J_to[0:3].copy(), dx, sigma_min, tau):
        return False
    cap2 = 0.0
    norm2 = 0.0
    for c in range(n):
        h = J_to[0, c] * f_from[0] + J_to[1, c] * f_from[1] + J_to[2, c] * f_from[2]
        cap2 += h * h
        norm2 += tau[c] * tau[c]
    cap = gain_max * math.sqrt(cap2)
    norm = math.sqrt(norm2)
    if norm > cap:
        for c in range(n):
            tau[c] = tau[c] * (cap / norm)
    return True


# -- the plant -------------------------------------------------------------------------------------

# integer index rows of the plant's ``idx`` array
I_JOINT, I_CHILD, I_ROOT, I_QPOS, I_DOF = range(5)


@_njit
def plant_pre(
    tau_u: np.ndarray,
    ctrl: np.ndarray,
    xfrc: np.ndarray,
    xpos: np.ndarray,
    xmat: np.ndarray,
    xipos: np.ndarray,
    push: np.ndarray,
    bodies: np.ndarray,
    warn: np.ndarray,
    state: np.ndarray,
) -> bool:
    """Before mj_forward (Plant.step): the torque command, the pushes (Plant._apply_pushes) and the
    instability warning count. False, with nothing written, for a non-finite command.

    push (2, 6): per arm the force [N] (world) and its point [m] (flange frame); bodies: the flange
    bodies then the warning indices.
    """
    for j in range(tau_u.shape[0]):
        if not math.isfinite(tau_u[j]):
            return False
    for j in range(tau_u.shape[0]):
        ctrl[j] = tau_u[j]
    point = np.empty(3)
    lever = np.empty(3)
    for a in range(2):
        b = bodies[a]
        f = push[a, 0:3]
        if f[0] == 0.0 and f[1] == 0.0 and f[2] == 0.0:
            xfrc[b, :] = 0.0
            continue
        pl = push[a, 3:6]
        for r in range(3):
            point[r] = xpos[b, r] + (xmat[b, 3 * r] * pl[0] + xmat[b, 3 * r + 1] * pl[1] + xmat[b, 3 * r + 2] * pl[2])
            lever[r] = point[r] - xipos[b, r]
        xfrc[b, 0:3] = f
        cross_into(lever, f, xfrc[b, 3:6])
    count = 0
    for i in range(2, bodies.shape[0]):
        count += warn[bodies[i]]
    state[0] = count
    return True


@_njit
def plant_post(
    xaxis: np.ndarray,
    xanchor: np.ndarray,
    cfrc_int: np.ndarray,
    subtree_com: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    idx: np.ndarray,
    bodies: np.ndarray,
    warn: np.ndarray,
    state: np.ndarray,
    tau_last: np.ndarray,
    out: np.ndarray,
) -> float:
    """After mj_implicit (Plant.step): the divergence checks, the link-side joint torques
    (sim.link_side_joint_torques) into tau_last, and the measurement [q, qd, tau] into out.

    MuJoCo's integration step leaves the positions and cfrc_int of the forward pass untouched, so the
    sensors read the state the step started from, as in the reference. Returns the largest |qd|, or
    -1 (nothing written) if the step diverged.
    """
    count = 0
    for i in range(2, bodies.shape[0]):
        count += warn[bodies[i]]
    if count != state[0]:
        return -1.0
    for i in range(qvel.shape[0]):
        if not math.isfinite(qvel[i]):
            return -1.0
    n_q = idx.shape[1]
    lever = np.empty(3)
    moment = np.empty(3)
    top = 0.0
    for j in range(n_q):
        jid = idx[I_JOINT, j]
        b = idx[I_CHILD, j]
        root = idx[I_ROOT, j]
        for r in range(3):
            lever[r] = subtree_com[root, r] - xanchor[jid, r]
        cross_into(lever, cfrc_int[b, 3:6], moment)
        s = 0.0
        for r in range(3):
            s += xaxis[jid, r] * (cfrc_int[b, r] + moment[r])
        tau_last[j] = s
        out[2 * n_q + j] = s
        out[j] = qpos[idx[I_QPOS, j]]
        v = qvel[idx[I_DOF, j]]
        out[n_q + j] = v
        top = max(top, abs(v))
    return top
