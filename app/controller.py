"""The bimanual CMP controller (paper eqs. kuka_ctrl2, torque_ctrler, vft_final, final_ctrl).

Per arm i, with ``f_dyn`` the robot's own dynamics (pinocchio, no load):

    tau_u   = K_q (q_d - q) + D_q (qd_d - qd) + f_dyn(q, qd, qdd_d) + tau_ff
    tau_ff  = tau_rec + tau_biman + tau_vft

* ``tau_rec``: the CMP's learned task torque at the current time (phase).
* ``tau_biman = J^T (K_task e + D_task e_dot)``, the symmetric controller on the 12-D task.
* ``tau_vft = [J_1^T f_2; J_2^T f_1]`` with ``f_i = (J_i^+)^T dtau_i`` the estimated external wrench on
  arm i and ``dtau_i = tau_expected,i - tau_measured,i``.

Sign of tau_vft: our torque sensors read the torque a joint transmits to its link, so a force ``F``
pushing arm i gives ``dtau_i = J_i^T F`` and ``f_i`` is that push in the world. Adding ``J_2^T f_1`` to
arm 2 pushes it the *same* way arm 1 is pushed, which is what the paper's ``- tau_vft`` does with its
sensor's opposite sign. So here the term is added; the variants keep the paper's names.

The controller sees only what a real robot's controller sees: time, q, qd and measured torques.
"""

from __future__ import annotations

import warnings
import weakref
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal, NamedTuple

import numpy as np
import pinocchio as pin

from app.errors import InputError, UnknownNameError
from app.kinematics import SIGMA_MIN, ArmKinematics, TaskTarget, cross3, damped_pinv_solve, task_error
from app.robot import ARMS, Robot

ExpectedTorque = Literal["posture", "recorded"]
VftTranslation = Literal["force", "displacement"]
VFT_TRANSLATIONS: tuple[str, ...] = ("force", "displacement")
#: Cut-off of the joint acceleration estimate used in the expected torque [Hz].
ACCEL_CUTOFF_HZ = 20.0


class Switches(NamedTuple):
    """Which feed-forward terms are on."""

    tau_rec: bool
    tau_biman: bool
    tau_vft: bool


#: The paper's variants (Table I columns) plus ``none`` (tau_ff = 0).
VARIANTS: dict[str, Switches] = {
    "none": Switches(False, False, False),
    "rec": Switches(True, False, False),
    "biman": Switches(True, True, False),
    "vft": Switches(True, False, True),
    "entire": Switches(True, True, True),
}


def variant_switches(variant: str) -> Switches:
    """The switches of a named variant, or UnknownNameError listing the variants."""
    if variant not in VARIANTS:
        raise UnknownNameError("variant", variant, tuple(VARIANTS))
    return VARIANTS[variant]


#: Allowed range of every Gains field (min, max), in its unit. The API and the GUI sliders use these
#: same ranges. The damping ratio has a floor: a stiff joint impedance without damping oscillates into
#: the velocity limit (seen: K_q 5000 Nm/rad with zero damping cycled through safety stops).
GAIN_BOUNDS: dict[str, tuple[float, float]] = {
    "K_q_nm_per_rad": (5.0, 200.0),
    "damping_ratio": (0.3, 2.0),
    "K_abs_pos_n_per_m": (0.0, 500.0),
    "K_abs_rot_nm_per_rad": (0.0, 50.0),
    "K_rel_pos_n_per_m": (0.0, 5000.0),
    "K_rel_rot_nm_per_rad": (0.0, 100.0),
    "D_abs_pos_ns_per_m": (0.0, 200.0),
    "D_abs_rot_nms_per_rad": (0.0, 20.0),
    "D_rel_pos_ns_per_m": (0.0, 400.0),
    "D_rel_rot_nms_per_rad": (0.0, 20.0),
}


def _check_gain(name: str, value: float, lo: float, hi: float) -> None:
    if isinstance(value, bool) or not (isinstance(value, int | float) and np.isfinite(value) and lo <= value <= hi):
        raise InputError(f"{name} must be a finite number in [{lo:g}, {hi:g}], got {value!r}")


@dataclass(frozen=True)
class Gains:
    """All gains, in SI units. Defaults: the paper's K_q, and K_abs << K_rel.

    The relative orientation gain is 0 by default: the paper controlled the relative position only.
    D_q is set per joint from a damping ratio and the robot's own inertia at home, as the LWR-4's
    joint impedance mode does.
    """

    K_q_nm_per_rad: float = 25.0
    damping_ratio: float = 0.7
    K_abs_pos_n_per_m: float = 20.0
    K_abs_rot_nm_per_rad: float = 1.0
    K_rel_pos_n_per_m: float = 2000.0
    K_rel_rot_nm_per_rad: float = 0.0
    D_abs_pos_ns_per_m: float = 10.0
    D_abs_rot_nms_per_rad: float = 0.5
    D_rel_pos_ns_per_m: float = 80.0
    D_rel_rot_nms_per_rad: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_gain(f.name, getattr(self, f.name), *GAIN_BOUNDS[f.name])

    def K_task(self) -> np.ndarray:
        """The 12 diagonal task stiffnesses [N/m, Nm/rad]: abs pos, abs rot, rel pos, rel rot."""
        return np.repeat(
            [self.K_abs_pos_n_per_m, self.K_abs_rot_nm_per_rad, self.K_rel_pos_n_per_m, self.K_rel_rot_nm_per_rad],
            3,
        )

    def D_task(self) -> np.ndarray:
        """The 12 diagonal task dampings [N s/m, Nm s/rad]."""
        return np.repeat(
            [
                self.D_abs_pos_ns_per_m,
                self.D_abs_rot_nms_per_rad,
                self.D_rel_pos_ns_per_m,
                self.D_rel_rot_nms_per_rad,
            ],
            3,
        )


@dataclass(frozen=True)
class ControllerConfig:
    """Gains, switches and options of the controller.

    Args:
        gains: see Gains.
        switches: which feed-forward terms are on.
        expected_torque: "recorded" uses f_dyn + tau_rec as the expected torque (the paper); "posture"
            re-expresses the learned load torque at the actual posture (see expected_load_torque).
        vft_translation: "force" copies the estimated wrench (the paper, eq. vft_final);
            "displacement" copies the quasi-static TCP displacement instead (see
            displacement_translation): the paper's proposed fix for the arms' different postures.
        K_s1: gain of the null-space posture torque of the redundant (7-joint) controller
            (eq. torque_ctrler2) [-]; unused for 6-joint arms.
    """

    gains: Gains = field(default_factory=Gains)
    switches: Switches = VARIANTS["entire"]
    expected_torque: ExpectedTorque = "posture"
    vft_translation: VftTranslation = "force"
    K_s1: float = 1.0

    def __post_init__(self) -> None:
        if self.expected_torque not in ("posture", "recorded"):
            raise UnknownNameError("expected_torque", self.expected_torque, ("posture", "recorded"))
        if self.vft_translation not in VFT_TRANSLATIONS:
            raise UnknownNameError("vft_translation", self.vft_translation, VFT_TRANSLATIONS)
        _check_gain("K_s1", self.K_s1, 0.0, 10.0)

    def with_variant(self, variant: str) -> ControllerConfig:
        return replace(self, switches=variant_switches(variant))


# -- the pure laws ---------------------------------------------------------------------------------


def joint_impedance(
    K_q: np.ndarray | float, D_q: np.ndarray, q_d: np.ndarray, q: np.ndarray, qd_d: np.ndarray, qd: np.ndarray
) -> np.ndarray:
    """Eq. kuka_ctrl (without f_dyn): K_q (q_d - q) + D_q (qd_d - qd) [Nm]."""
    return K_q * (q_d - q) + D_q * (qd_d - qd)


def symmetric_task_torque(
    J: np.ndarray, K_task: np.ndarray, e: np.ndarray, D_task: np.ndarray, e_dot: np.ndarray
) -> np.ndarray:
    """Eq. torque_ctrler: tau_biman = J^T (K_task e + D_task e_dot) [Nm], J (12, n_q)."""
    return J.T @ (K_task * e + D_task * e_dot)


def external_wrench(J_i: np.ndarray, dtau_i: np.ndarray) -> np.ndarray:
    """Eq. virtual_work_inverse: f_e = (J_i^+)^T dtau_i, the wrench [N, Nm] at arm i's TCP, world frame."""
    return damped_pinv_solve(J_i.T, dtau_i)


def virtual_force_translation(J_1: np.ndarray, J_2: np.ndarray, f_1: np.ndarray, f_2: np.ndarray) -> np.ndarray:
    """Eq. vft_final with our sensor sign: [J_1^T f_2; J_2^T f_1] [Nm]."""
    return np.concatenate((J_1.T @ f_2, J_2.T @ f_1))


#: Bounds of the posture-compensated translation (see displacement_translation).
DISPLACEMENT_SIGMA_MIN_M = 0.1
DISPLACEMENT_GAIN_MAX = 2.0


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
    J_p_from, J_p_to = J_from[:3], J_to[:3]
    tau = damped_pinv_solve(J_p_to, J_p_from @ (J_p_from.T @ f_from), DISPLACEMENT_SIGMA_MIN_M)
    cap = DISPLACEMENT_GAIN_MAX * float(np.linalg.norm(J_p_to.T @ f_from))
    norm = float(np.linalg.norm(tau))
    return tau * (cap / norm) if norm > cap else tau


def nullspace_posture_torque(J: np.ndarray, K_s1: float, K_q: float, q_demo: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Eq. torque_ctrler2's second term: (I - (J^+)^T J^T) K_s1 K_q (q_demo - q) [Nm], J (12, n_q)."""
    tau0 = K_s1 * K_q * (q_demo - q)
    return tau0 - J.T @ damped_pinv_solve(J.T, tau0)


def expected_load_torque(
    J_actual: np.ndarray, R_actual: np.ndarray, wrench_d: np.ndarray, r_flange: np.ndarray
) -> np.ndarray:
    """The learned load torque re-expressed at the actual posture [Nm].

    The load's gravity is a constant world force F; its moment about the TCP is (R r) x F with r the
    load's lever in the flange frame. ``wrench_d = [F; m]`` and ``r_flange`` are recovered once from
    tau_rec at the desired posture (see reference_wrenches); here they are mapped with J(q)^T.
    """
    F = wrench_d[:3]
    w = np.empty(6)
    w[:3] = F
    w[3:] = cross3(R_actual @ r_flange, F)
    return J_actual.T @ w


def saturate(tau: np.ndarray, tau_max: np.ndarray) -> tuple[np.ndarray, bool]:
    """Clamp to the torque limits; also say whether any joint was clamped."""
    clamped = np.minimum(np.maximum(tau, -tau_max), tau_max)
    return clamped, bool((clamped != tau).any())


# -- the reference built from a CMP ---------------------------------------------------------------


class Reference(NamedTuple):
    """The CMP tabulated at the control rate, with the task targets it implies.

    t_s (N,); q_d, qd_d, qdd_d, tau_rec (N, n_q); p_absd, p_reld_abs (N, 3); R_absd, R_reld (N, 3, 3);
    v_d (N, 12) the desired task velocity; wrench_d (N, 2, 6) and r_flange (N, 2, 3) the load's wrench
    at each TCP and its lever in the flange frame, recovered from tau_rec at q_d.
    """

    dt_s: float
    t_s: np.ndarray
    q_d: np.ndarray
    qd_d: np.ndarray
    qdd_d: np.ndarray
    tau_rec: np.ndarray
    p_absd: np.ndarray
    R_absd: np.ndarray
    p_reld_abs: np.ndarray
    R_reld: np.ndarray
    v_d: np.ndarray
    wrench_d: np.ndarray
    r_flange: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def row(self, t_s: float) -> int:
        """The table row for time t_s (clamped: after the end the reference holds)."""
        return int(min(max(round(t_s / self.dt_s), 0), len(self.t_s) - 1))

    def target(self, k: int) -> TaskTarget:
        zero = np.zeros(3)
        return TaskTarget(
            self.p_absd[k], self.R_absd[k], self.p_reld_abs[k], self.R_reld[k], self.v_d[k, :6], zero, zero
        )


def load_lever(F: np.ndarray, m: np.ndarray) -> np.ndarray:
    """The lever r (perpendicular to F) with m = r x F: r = F x m / |F|^2 [m]; 0 for a negligible F."""
    f2 = float(F @ F)
    return np.zeros(3) if f2 < 1e-6 else cross3(F, m) / f2


def build_reference(
    kin: ArmKinematics,
    t_s: np.ndarray,
    q_d: np.ndarray,
    qd_d: np.ndarray,
    qdd_d: np.ndarray,
    tau_rec: np.ndarray,
) -> Reference:
    """Tabulate the task targets and load wrenches implied by joint references and learned torques."""
    n = len(t_s)
    if n < 2:
        raise InputError("a reference needs at least two samples")
    shapes = {a.shape for a in (q_d, qd_d, qdd_d, tau_rec)}
    if shapes != {(n, kin.robot.n_q)}:
        raise InputError(f"reference arrays must all be ({n}, {kin.robot.n_q}), got {shapes}")
    dt = float(t_s[1] - t_s[0])
    fast = _fast_model(kin.robot)
    if fast is not None:  # the loop below, compiled (app.fastpath.reference_rows)
        fastpath, mt, placements = fast
        task, wrench, lever = np.empty((n, 36)), np.empty((n, 2, 6)), np.empty((n, 2, 3))
        q_d, qd_d, tau_rec = (np.ascontiguousarray(a, dtype=float) for a in (q_d, qd_d, tau_rec))
        if fastpath.reference_rows(mt, placements, q_d, qd_d, tau_rec, SIGMA_MIN, task, wrench, lever):
            p_absd, R_absd = task[:, 0:3], task[:, 3:12].reshape(n, 3, 3)
            p_reld, R_reld, v_d = task[:, 12:15], task[:, 15:24].reshape(n, 3, 3), task[:, 24:36]
            return Reference(dt, t_s, q_d, qd_d, qdd_d, tau_rec, p_absd, R_absd, p_reld, R_reld, v_d, wrench, lever)
    return _build_reference_rows(kin, dt, t_s, q_d, qd_d, qdd_d, tau_rec)


def _build_reference_rows(
    kin: ArmKinematics,
    dt: float,
    t_s: np.ndarray,
    q_d: np.ndarray,
    qd_d: np.ndarray,
    qdd_d: np.ndarray,
    tau_rec: np.ndarray,
) -> Reference:
    """build_reference's tables row by row with the pure functions (the reference of its kernel)."""
    n = len(t_s)
    p_absd = np.empty((n, 3))
    R_absd = np.empty((n, 3, 3))
    p_reld = np.empty((n, 3))
    R_reld = np.empty((n, 3, 3))
    v_d = np.empty((n, 12))
    wrench = np.empty((n, 2, 6))
    lever = np.empty((n, 2, 3))
    slices = [kin.robot.arm_slice(a) for a in ARMS]
    for k in range(n):
        pose, J, tcps = kin.task(q_d[k], check=False)
        p_absd[k], R_absd[k] = pose.p_abs, pose.R_abs
        p_reld[k], R_reld[k] = pose.R_abs.T @ pose.p_rel, pose.R_rel
        v_d[k] = J @ qd_d[k]
        for i, (tcp, sl) in enumerate(zip(tcps, slices, strict=True)):
            w = external_wrench(tcp.J, tau_rec[k, sl])  # J^T w = tau_rec
            wrench[k, i] = w
            lever[k, i] = tcp.R.T @ load_lever(w[:3], w[3:])
    return Reference(dt, t_s, q_d, qd_d, qdd_d, tau_rec, p_absd, R_absd, p_reld, R_reld, v_d, wrench, lever)


# -- the controller --------------------------------------------------------------------------------


class ControlTerms(NamedTuple):
    """Everything one tick computed, each (n_q,) unless noted, for the plant, the UI and the logs."""

    tau_u: np.ndarray
    tau_impedance: np.ndarray
    f_dyn: np.ndarray
    tau_rec: np.ndarray
    tau_biman: np.ndarray
    tau_vft: np.ndarray
    tau_ff: np.ndarray
    tau_expected: np.ndarray
    dtau: np.ndarray
    wrench_est: np.ndarray  # (2, 6) estimated external wrench per arm [N, Nm], world frame
    e_task: np.ndarray  # (12,) task error [m, rad]
    q_d: np.ndarray
    saturated: bool


class Controller:
    """Holds the pinocchio workspace and the reference; ``step`` is one 1 kHz tick.

    ``reference_step`` is the tick written with the pure laws above. ``step`` gives the same terms (to
    floating-point accuracy) from fused compiled kernels (app.fastpath) where numba is available, and
    falls back to the reference for a tick the kernels do not reproduce (non-finite values).
    """

    def __init__(self, robot: Robot, reference: Reference, config: ControllerConfig | None = None) -> None:
        self.robot = robot
        self.kin = ArmKinematics(robot)
        self.reference = reference
        self.config = config or ControllerConfig()
        self._pin_data = robot.pin_model.createData()
        self._slices = tuple(robot.arm_slice(a) for a in ARMS)
        M = pin.crba(robot.pin_model, self._pin_data, robot.q_home)
        self._M_home_diag = np.diag(M).copy()
        self.dt_s = reference.dt_s
        self._accel_alpha = 1.0 - np.exp(-2.0 * np.pi * ACCEL_CUTOFF_HZ * self.dt_s)
        n_q = robot.n_q
        # the acceleration filter's state, shared by both paths: [has_prev, qd_prev (n_q), qdd_est (n_q)]
        self._accel_state = np.zeros(1 + 2 * n_q)
        self._qd_prev = self._accel_state[1 : 1 + n_q]
        self._qdd_est = self._accel_state[1 + n_q :]
        self._n_out = 10 * n_q + 24
        self._shape = (n_q,)
        # the terms' places in the flat output (app.fastpath.TERMS_ROWS, then wrench_est and e_task)
        rows = tuple(slice(i * n_q, (i + 1) * n_q) for i in range(len(_TERMS_ROWS)))
        self._out_slices = (*rows, slice(10 * n_q, 10 * n_q + 12), slice(10 * n_q + 12, 10 * n_q + 24))
        self._fast = _FastController.create(self)
        self.reset()
        self.set_config(self.config)

    def set_config(self, config: ControllerConfig) -> None:
        """Switch gains, switches or options; takes effect on the next tick."""
        self.config = config
        g = config.gains
        self._K_q = g.K_q_nm_per_rad
        self._D_q = 2.0 * g.damping_ratio * np.sqrt(g.K_q_nm_per_rad * self._M_home_diag)
        self._K_task = g.K_task()
        self._D_task = g.D_task()
        if self._fast is not None:
            self._fast.prepare(self)

    def reset(self) -> None:
        """Forget the filter state (call when the plant is reset)."""
        self._accel_state[:] = 0.0

    def _estimate_acceleration(self, qd: np.ndarray) -> np.ndarray:
        """First-order low-passed finite difference of qd [rad/s^2] (cut-off ACCEL_CUTOFF_HZ)."""
        if self._accel_state[0]:
            raw = (qd - self._qd_prev) / self.dt_s
            self._qdd_est += self._accel_alpha * (raw - self._qdd_est)
        self._qd_prev[:] = qd
        self._accel_state[0] = 1.0
        return self._qdd_est

    def step(self, t_s: float, q: np.ndarray, qd: np.ndarray, tau_measured: np.ndarray) -> ControlTerms:
        """One control tick: measured state in, every torque term out (limits applied to tau_u)."""
        if self._fast is None:
            return self.reference_step(t_s, q, qd, tau_measured)
        out = np.empty(self._n_out)
        saturated = self._step_into(t_s, q, qd, tau_measured, out)
        s_imp, s_dyn, s_exp, s_dtau, s_qd, s_rec, s_biman, s_vft, s_ff, s_u, s_w, s_e = self._out_slices
        return ControlTerms(
            out[s_u],
            out[s_imp],
            out[s_dyn],
            out[s_rec],
            out[s_biman],
            out[s_vft],
            out[s_ff],
            out[s_exp],
            out[s_dtau],
            out[s_w].reshape(2, 6),
            out[s_e],
            out[s_qd],
            saturated,
        )

    def _step_into(self, t_s: float, q: np.ndarray, qd: np.ndarray, tau_measured: np.ndarray, out: np.ndarray) -> bool:
        """One tick with its terms written into out (app.fastpath.TERMS_ROWS layout); returns ``saturated``."""
        fast = self._fast
        if fast is not None:
            try:
                shape = self._shape
                fits = q.shape == shape and qd.shape == shape and tau_measured.shape == shape
            except AttributeError:
                fits = False
            if fits:
                if self.reference is not fast.reference or self.config is not fast.config:
                    fast.prepare(self)
                status = fast.tick(t_s, q, qd, tau_measured, *fast.args, out)
                if 0 <= status < 2:
                    return status == 1
                if status == 2:  # a tick the kernels leave to the reference, the filter already updated
                    c = self._reference_terms(self.reference.row(t_s), q, qd, tau_measured, self._qdd_est)
                    _write_terms(c, out)
                    return c.saturated
        c = self.reference_step(t_s, q, qd, tau_measured)
        _write_terms(c, out)
        return c.saturated

    def reference_step(self, t_s: float, q: np.ndarray, qd: np.ndarray, tau_measured: np.ndarray) -> ControlTerms:
        """``step`` written with the pure laws: the reference of the fused kernels."""
        k = self.reference.row(t_s)
        return self._reference_terms(k, q, qd, tau_measured, self._estimate_acceleration(qd))

    def _reference_terms(
        self, k: int, q: np.ndarray, qd: np.ndarray, tau_measured: np.ndarray, qdd_est: np.ndarray
    ) -> ControlTerms:
        """Every term of the tick at reference row k, with the acceleration estimate already updated."""
        robot, ref, sw = self.robot, self.reference, self.config.switches
        q_d, qd_d, qdd_d = ref.q_d[k], ref.qd_d[k], ref.qdd_d[k]
        pose, J, tcps = self.kin.task(q, check=False)
        rnea = pin.rnea(robot.pin_model, self._pin_data, q, qd, qdd_d)
        f_dyn = rnea + robot.damping * qd
        tau_imp = joint_impedance(self._K_q, self._D_q, q_d, q, qd_d, qd)
        tau_rec = ref.tau_rec[k] if sw.tau_rec else np.zeros(robot.n_q)

        e = task_error(pose, ref.target(k))
        e_dot = ref.v_d[k] - J @ qd
        tau_biman = (
            symmetric_task_torque(J, self._K_task, e, self._D_task, e_dot) if sw.tau_biman else np.zeros(robot.n_q)
        )

        # expected link-side torque: the robot's rigid-body dynamics (no rotor inertia) at the measured
        # motion (acceleration from filtered differences of qd) plus the load
        tau_expected = pin.rnea(robot.pin_model, self._pin_data, q, qd, qdd_est) - robot.armature * qdd_est
        if self.config.expected_torque == "posture":
            for i, (tcp, sl) in enumerate(zip(tcps, self._slices, strict=True)):
                tau_expected[sl] += expected_load_torque(tcp.J, tcp.R, ref.wrench_d[k, i], ref.r_flange[k, i])
        else:
            tau_expected += ref.tau_rec[k]
        dtau = tau_expected - tau_measured
        wrench = np.stack([external_wrench(tcp.J, dtau[sl]) for tcp, sl in zip(tcps, self._slices, strict=True)])
        if not sw.tau_vft:
            tau_vft = np.zeros(robot.n_q)
        elif self.config.vft_translation == "force":
            tau_vft = virtual_force_translation(tcps[0].J, tcps[1].J, wrench[0], wrench[1])
        else:
            J_1, J_2 = tcps[0].J, tcps[1].J
            tau_vft = np.concatenate(
                (displacement_translation(J_2, J_1, wrench[1, :3]), displacement_translation(J_1, J_2, wrench[0, :3]))
            )
        if sw.tau_biman and robot.config.redundant:
            tau_biman = tau_biman + nullspace_posture_torque(J, self.config.K_s1, self._K_q, q_d, q)
        tau_ff = tau_rec + tau_biman + tau_vft
        tau_u, saturated = saturate(tau_imp + f_dyn + tau_ff, robot.tau_max_nm)
        return ControlTerms(
            tau_u, tau_imp, f_dyn, tau_rec, tau_biman, tau_vft, tau_ff, tau_expected, dtau, wrench, e, q_d, saturated
        )


def _write_terms(c: ControlTerms, out: np.ndarray) -> None:
    """Copy a tick's terms into the flat layout of app.fastpath (TERMS_ROWS, then wrench_est, e_task)."""
    n = len(c.tau_u)
    for i, name in enumerate(_TERMS_ROWS):
        out[i * n : (i + 1) * n] = getattr(c, name)
    out[10 * n : 10 * n + 12] = c.wrench_est.ravel()
    out[10 * n + 12 : 10 * n + 24] = c.e_task


#: The flat terms layout (must equal app.fastpath.TERMS_ROWS; a test checks it).
_TERMS_ROWS = (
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

#: Packed reference tables by reference (the same CMP is run by many episodes); a few are kept.
_TABLES: dict[int, tuple[Reference, np.ndarray]] = {}


class _FastController:
    """The compiled tick's tables: the model, the packed reference and the parameters (app.fastpath)."""

    @staticmethod
    def create(controller: Controller) -> _FastController | None:
        """The fast path for this controller, or None where it does not apply (see _fast_model)."""
        fast = _fast_model(controller.robot)
        return None if fast is None else _FastController(*fast)

    def __init__(self, fastpath: Any, mt: np.ndarray, placements: np.ndarray) -> None:
        self.fastpath = fastpath
        self.tick = fastpath.controller_tick
        self.mt = mt
        self.placements = placements
        self.reference: Reference | None = None
        self.config: ControllerConfig | None = None
        self.table = np.zeros((1, 1))
        self.par = np.zeros(1)
        self.args: tuple[np.ndarray, ...] = ()

    def prepare(self, c: Controller) -> None:
        """Pack the reference and the parameters (on a new reference or configuration)."""
        ref = c.reference
        cached = _TABLES.get(id(ref))
        if cached is None or cached[0] is not ref:
            if len(_TABLES) >= 4:
                _TABLES.pop(next(iter(_TABLES)))
            cached = (ref, self.fastpath.reference_table(ref))
            _TABLES[id(ref)] = cached
        self.table = cached[1]
        cfg, robot = c.config, c.robot
        self.par = self.fastpath.controller_params(
            robot.n_q,
            c._K_q,
            c._accel_alpha,
            c.dt_s,
            ref.dt_s,
            tuple(cfg.switches),
            cfg.expected_torque == "posture",
            cfg.vft_translation == "force",
            robot.config.redundant,
            cfg.K_s1,
            (SIGMA_MIN, DISPLACEMENT_SIGMA_MIN_M, DISPLACEMENT_GAIN_MAX),
            c._D_q,
            robot.damping,
            robot.armature,
            robot.tau_max_nm,
            c._K_task,
            c._D_task,
            self.placements,
        )
        self.reference, self.config = ref, cfg
        self.args = (self.mt, self.table, self.par, c._accel_state)


#: Per robot: (app.fastpath, its model table, the TCP placements), or None where the kernels do not apply.
_FAST_MODELS: weakref.WeakKeyDictionary[Robot, tuple[Any, np.ndarray, np.ndarray] | None] = weakref.WeakKeyDictionary()


def _fast_model(robot: Robot) -> tuple[Any, np.ndarray, np.ndarray] | None:
    """The compiled kernels' view of the controller's model, or None where they do not apply: numba
    missing or switched off, or a model they do not reproduce (checked against pinocchio here)."""
    if robot in _FAST_MODELS:
        return _FAST_MODELS[robot]
    from app import fastpath

    result = None
    if fastpath.AVAILABLE:
        model = robot.pin_model
        joints: list[int] = []
        placements: list[np.ndarray] = []
        for arm in ARMS:
            sl = robot.arm_slice(arm)
            frame = model.frames[robot.tcp_frame_id[arm]]
            chain = list(model.supports[frame.parentJoint])[1:]
            if [model.joints[s].idx_v for s in chain] != list(range(sl.start, sl.stop)):
                joints = []  # the kernels assume each TCP moves with exactly its arm's joints
                break
            joints.append(frame.parentJoint)
            placements += [frame.placement.rotation.reshape(9), frame.placement.translation]
        mt = fastpath.model_table(model, (joints[0], joints[1])) if joints else None
        if mt is not None and _same_dynamics(fastpath, mt, robot):
            result = (fastpath, mt, np.concatenate(placements))
        else:
            warnings.warn("the compiled tick does not reproduce this model: running the reference", stacklevel=3)
    _FAST_MODELS[robot] = result
    return result


def _same_dynamics(fastpath: Any, mt: np.ndarray, robot: Robot) -> bool:
    """Whether the compiled kinematics and dynamics give pinocchio's joint Jacobian and rnea at a random state."""
    rng = np.random.default_rng(0)
    n = robot.n_q
    q = robot.q_home + rng.uniform(-0.5, 0.5, n)
    qd, qdd_a, qdd_b = rng.normal(size=(3, n))
    nj = mt.shape[0]
    oR, op, Jw = np.empty((nj, 3, 3)), np.empty((nj, 3)), np.empty((6, n))
    tau_a, tau_b = np.empty(n), np.empty(n)
    fastpath.rigid_body(mt, q, qd, qdd_a, qdd_b, oR, op, Jw, tau_a, tau_b)
    model, data = robot.pin_model, robot.pin_model.createData()
    ok = np.allclose(tau_a, pin.rnea(model, data, q, qd, qdd_a), rtol=0.0, atol=1e-9)
    ok = ok and np.allclose(tau_b, pin.rnea(model, data, q, qd, qdd_b), rtol=0.0, atol=1e-9)
    pin.computeJointJacobians(model, data, q)
    ok = ok and np.allclose(Jw, data.J, rtol=0.0, atol=1e-12)
    return bool(ok)


def safety_torque(robot: Robot, pin_data: pin.Data, q: np.ndarray, qd: np.ndarray, tau_rec: np.ndarray) -> np.ndarray:
    """The safe stop: gravity of the robot, the learned load torque held, and strong joint damping [Nm]."""
    g = pin.computeGeneralizedGravity(robot.pin_model, pin_data, q)
    tau, _ = saturate(g + tau_rec - 20.0 * qd, robot.tau_max_nm)
    return tau
