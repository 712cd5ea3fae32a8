"""Per-arm forward kinematics and the cooperative (absolute/relative) task space of the paper.

Frames follow the paper's notation: ``p_1, R_1`` is the TCP of arm 1 (left) in the world, ``p_2, R_2``
of arm 2 (right). All Jacobians are world-aligned at the TCP: rows ``[v; omega]``.

The pure functions implement, by the paper's equation labels:
    abs_pos, abs_rot, rel_pos, rel_rot   the absolute/relative pose (Chiacchio 1998)
    j_abs, j_rel, bi-man_diff_kin        J_abs = [J1/2, J2/2], J_rel = [-J1, J2], J = [J_abs; J_rel]
    abs_error, rel_error                 task errors with the skew-symmetric orientation error
    v_absd, v_reld                       desired task velocities
    kinematics                           the IK step qd = J^+ (v_d + K e), damped near singularities

The small matrix products and SO(3) helpers they use live in app.linalg.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numba import njit

from app.errors import InputError
from app.linalg import SIGMA_MIN, copy_into, cross3, damped_pinv_solve, half_way_rotation, matmul, matvec, matvec_into
from app.linalg import add_into as add_into  # re-exported for the law, as matTvec
from app.linalg import dot as dot  # re-exported for the law
from app.linalg import matTvec as matTvec  # re-exported: the law imports its helpers from here
from app.robot import ARMS, Robot

Vec = np.ndarray
Mat = np.ndarray


class TcpState(NamedTuple):
    """One arm's TCP: position [m] (3,), rotation (3, 3), world-aligned Jacobian (6, n_arm)."""

    p: Vec
    R: Mat
    J: Mat


class TaskPose(NamedTuple):
    """The cooperative task pose.

    p_abs: absolute position in the world [m] (3,); R_abs: absolute rotation (3, 3);
    p_rel: relative position p_2 - p_1 in the world [m] (3,); R_rel: R_2 in frame 1 (3, 3);
    R_1: rotation of arm 1's TCP, the frame of the relative orientation error.
    """

    p_abs: Vec
    R_abs: Mat
    p_rel: Vec
    R_rel: Mat
    R_1: Mat


class TaskTarget(NamedTuple):
    """A desired cooperative pose and its velocity, as the paper specifies them.

    p_absd [m] and R_absd in the world; p_reld_abs [m]: relative position in the *absolute* frame;
    R_reld: desired R_2^1; v_absd (6,): [pd_absd; w_absd] in the world [m/s, rad/s];
    pd_reld_abs (3,): rate of p_reld_abs [m/s]; w_reld_1 (3,): relative angular velocity in frame 1.
    """

    p_absd: Vec
    R_absd: Mat
    p_reld_abs: Vec
    R_reld: Mat
    v_absd: Vec
    pd_reld_abs: Vec
    w_reld_1: Vec


@njit(cache=True)
def absolute_position(p_1: Vec, p_2: Vec) -> Vec:
    """Eq. abs_pos: p_abs = (p_1 + p_2) / 2 [m]."""
    return 0.5 * (p_1 + p_2)


@njit(cache=True)
def absolute_rotation(R_1: Mat, R_2: Mat) -> Mat:
    """Eq. abs_rot: R_abs = R_1 R_k(theta_12 / 2), the half-way rotation from R_1 to R_2."""
    return absolute_rotation_of_relative(R_1, relative_rotation(R_1, R_2))


@njit(cache=True)
def absolute_rotation_of_relative(R_1: Mat, R_rel: Mat) -> Mat:
    """Eq. abs_rot from R_1 and the relative rotation R_rel = R_1^T R_2 (eq. rel_rot), when that is at hand."""
    return matmul(R_1, half_way_rotation(R_rel))


@njit(cache=True)
def relative_position(p_1: Vec, p_2: Vec) -> Vec:
    """Eq. rel_pos: p_rel = p_2 - p_1, in the world [m]."""
    return p_2 - p_1


@njit(cache=True)
def relative_rotation(R_1: Mat, R_2: Mat) -> Mat:
    """Eq. rel_rot: R_rel^1 = R_2^1 = R_1^T R_2."""
    return matmul(np.ascontiguousarray(R_1.T), R_2)


@njit(cache=True)
def task_pose(tcp_1: TcpState, tcp_2: TcpState) -> TaskPose:
    """The absolute and relative pose of two TCPs (the relative rotation computed once, for both)."""
    R_rel = relative_rotation(tcp_1.R, tcp_2.R)
    return TaskPose(
        absolute_position(tcp_1.p, tcp_2.p),
        absolute_rotation_of_relative(tcp_1.R, R_rel),
        relative_position(tcp_1.p, tcp_2.p),
        R_rel,
        tcp_1.R,
    )


@njit(cache=True)
def tcp_from_joint(
    J_world: Mat, first_col: int, n_arm: int, p_joint: Vec, R_joint: Mat, p_local: Vec, R_local: Mat
) -> TcpState:
    """One TCP from its parent joint: what pinocchio's updateFramePlacement and getFrameJacobian
    (LOCAL_WORLD_ALIGNED) give, read from the joint quantities already in its Data, without two calls
    from Python each tick.

    Args:
        J_world (6, n_q): pinocchio's joint Jacobians in the WORLD frame (``data.J``, which crba in the
            WORLD convention and computeJointJacobians fill): each column the joint's spatial velocity
            [v; w] at the world origin.
        first_col, n_arm: the arm's columns, first_col to first_col + n_arm.
        p_joint [m], R_joint: the parent joint's placement in the world (``data.oMi``).
        p_local [m], R_local: the TCP frame's placement in that joint's frame (``model.frames[f].placement``).

    Returns:
        TcpState: p = p_joint + R_joint p_local, R = R_joint R_local, and J (6, n_arm), whose columns move
        the TCP point at v + w x p = v - p x w (the angular rows are the joint Jacobian's).
    """
    p, R = np.empty(3), np.zeros((3, 3))
    for i in range(3):
        acc = 0.0
        for k in range(3):
            acc += R_joint[i, k] * p_local[k]
            for j in range(3):
                R[i, j] += R_joint[i, k] * R_local[k, j]
        p[i] = acc + p_joint[i]
    J = np.empty((6, n_arm))
    for c in range(n_arm):
        col = first_col + c
        w_0, w_1, w_2 = J_world[3, col], J_world[4, col], J_world[5, col]
        J[0, c] = J_world[0, col] - (p[1] * w_2 - p[2] * w_1)
        J[1, c] = J_world[1, col] - (p[2] * w_0 - p[0] * w_2)
        J[2, c] = J_world[2, col] - (p[0] * w_1 - p[1] * w_0)
        J[3, c], J[4, c], J[5, c] = w_0, w_1, w_2
    return TcpState(p, R, J)


@njit(cache=True)
def task_jacobian(J_1: Mat, J_2: Mat) -> Mat:
    """Eqs. j_abs, j_rel, bi-man_diff_kin: J = [J_abs; J_rel] = [[J_1/2, J_2/2], [-J_1, J_2]], (12, 2 n_arm)."""
    n = J_1.shape[1]
    J = np.empty((12, 2 * n))
    for i in range(6):
        for j in range(n):
            J[i, j], J[i, n + j] = 0.5 * J_1[i, j], 0.5 * J_2[i, j]
            J[6 + i, j], J[6 + i, n + j] = -J_1[i, j], J_2[i, j]
    return J


@njit(cache=True)
def orientation_error(R: Mat, R_d: Mat) -> Vec:
    """The skew-symmetric orientation error 1/2 (S(n) n_d + S(s) s_d + S(a) a_d) (3,).

    For a small rotation it is the rotation vector that turns R into R_d, in R's parent frame.
    Computed as vee(M - M^T) / 2 with M = R_d R^T, since sum_i r_i x d_i = vee(sum_i d_i r_i^T - r_i d_i^T).
    """
    e = np.zeros(3)
    for k in range(3):  # M[i, j] = R_d[i, k] R[j, k]: the three differences without forming M
        e[0] += 0.5 * (R_d[2, k] * R[1, k] - R_d[1, k] * R[2, k])
        e[1] += 0.5 * (R_d[0, k] * R[2, k] - R_d[2, k] * R[0, k])
        e[2] += 0.5 * (R_d[1, k] * R[0, k] - R_d[0, k] * R[1, k])
    return e


@njit(cache=True)
def task_error_into(e: Vec, pose: TaskPose, target: TaskTarget) -> None:
    """Eqs. abs_error and rel_error: e = [e_abs; e_rel] (12,), in the world [m, rad], written into e."""
    for i in range(3):
        e[i] = target.p_absd[i] - pose.p_abs[i]
    copy_into(e[3:6], orientation_error(pose.R_abs, target.R_absd))
    matvec_into(e[6:9], pose.R_abs, target.p_reld_abs)
    for i in range(3):
        e[6 + i] -= pose.p_rel[i]
    matvec_into(e[9:12], pose.R_1, orientation_error(pose.R_rel, target.R_reld))


def task_error(pose: TaskPose, target: TaskTarget) -> Vec:
    """task_error_into for Python callers: e (12,) in a new array."""
    e = np.empty(12)
    task_error_into(e, pose, target)
    return e


@njit(cache=True)
def desired_task_velocity(pose: TaskPose, target: TaskTarget) -> Vec:
    """Eqs. v_absd and v_reld: v_d (12,) in the world [m/s, rad/s].

    The relative linear part is R_abs pd_reld^abs + S(w_absd) R_abs p_reld^abs; the relative angular
    part is the paper's w_reld^1 rotated into the world (J_rel's rows give w_2 - w_1 in the world).
    """
    v = np.empty(12)
    copy_into(v[0:6], target.v_absd)
    p_reld_w = matvec(pose.R_abs, target.p_reld_abs)
    copy_into(v[6:9], matvec(pose.R_abs, target.pd_reld_abs) + cross3(target.v_absd[3:6], p_reld_w))
    copy_into(v[9:12], matvec(pose.R_1, target.w_reld_1))
    return v


def ik_step(J: Mat, v_d: Vec, e: Vec, K: Vec | float, sigma_min: float = SIGMA_MIN) -> Vec:
    """Eq. kinematics: qd = J^+ (v_d + K e) [rad/s] with a damped pseudo-inverse.

    Args:
        J: (12, n) task Jacobian.
        v_d: (12,) desired task velocity.
        e: (12,) task error.
        K: gain [1/s], scalar or (12,) diagonal.
        sigma_min: see damped_pinv_solve.
    """
    return damped_pinv_solve(J, v_d + np.asarray(K) * e, sigma_min)


class ArmKinematics:
    """Forward kinematics of both arms with pinocchio (the controller's model).

    It owns one pinocchio Data; its methods are the only state-touching part of this module.
    """

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.model = robot.pin_model
        self.data = self.model.createData()
        self._frames = tuple(robot.tcp_frame_id[a] for a in ARMS)
        self._slices = tuple(robot.arm_slice(a) for a in ARMS)

    def tcp_states(self, q: Vec, check: bool = True) -> tuple[TcpState, TcpState]:
        """Both TCPs at configuration q (n_q,): (left, right), Jacobians world-aligned (6, n_arm)."""
        if check:
            q = self.robot.check_q(q)
        pin.computeJointJacobians(self.model, self.data, q)
        return self.read_tcps()

    def read_tcps(self) -> tuple[TcpState, TcpState]:
        """Both TCPs from the joint placements and Jacobians already in ``data`` (after
        ``computeJointJacobians``, or ``crba`` in the WORLD convention, which computes both)."""
        model, data = self.model, self.data
        out = []
        for frame, sl in zip(self._frames, self._slices, strict=True):
            T = pin.updateFramePlacement(model, data, frame).homogeneous
            J = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)
            out.append(TcpState(T[:3, 3].copy(), T[:3, :3].copy(), np.ascontiguousarray(J[:, sl])))
        return out[0], out[1]

    def task(self, q: Vec, check: bool = True) -> tuple[TaskPose, Mat, tuple[TcpState, TcpState]]:
        """The task pose, the 12 x n_q task Jacobian and both TCP states at q."""
        tcp = self.tcp_states(q, check)
        return task_pose(*tcp), task_jacobian(tcp[0].J, tcp[1].J), tcp


def nullspace_step(J: Mat, qd_0: Vec) -> Vec:
    """The secondary task of eq. kinematics2: (I - J^+ J) qd_0, the part of qd_0 that leaves the task still."""
    return qd_0 - np.linalg.pinv(J) @ (J @ qd_0)


#: Reach of one LWR-4 from the shoulder (joint 2) to the flange [m]: 0.40 + 0.39 + 0.078.
REACH_FROM_SHOULDER_M = 0.868
SHOULDER_HEIGHT_M = 0.3105


def tcp_targets(target: TaskTarget) -> tuple[Vec, Vec]:
    """The two TCP positions [m] implied by a task target (inverse of abs_pos/rel_pos)."""
    p_rel_w = target.R_absd @ target.p_reld_abs
    return target.p_absd - 0.5 * p_rel_w, target.p_absd + 0.5 * p_rel_w


def hand_distance_error_m(p_1: Sequence[float], p_2: Sequence[float], e_rel: Sequence[float]) -> float:
    """|p_2 - p_1| minus the desired distance between the hands [m] (> 0: they are farther apart).

    The desired distance is |p_reld| = |R_abs p_reld^abs| = |p_rel + e_rel| (eq. rel_error: e_rel is the
    relative position error), so it comes from the error without the reference. In plain floats (lists
    or arrays of three): compare mode takes it every tick of a push for every rig.
    """
    px, py, pz = p_2[0] - p_1[0], p_2[1] - p_1[1], p_2[2] - p_1[2]
    return math.hypot(px, py, pz) - math.hypot(px + e_rel[0], py + e_rel[1], pz + e_rel[2])


def solve_ik_trajectory(
    kin: ArmKinematics,
    q0: Vec,
    targets: list[TaskTarget],
    dt_s: float,
    K_per_s: float = 50.0,
    tol: float = 1e-5,
    max_error: float = 1e-3,
    max_corrections: int = 20,
    q_posture: np.ndarray | None = None,
    K_s_per_s: float = 5.0,
) -> np.ndarray:
    """Joint references for a task-space trajectory by integrating eq. kinematics.

    At each sample the velocity step ``qd = J^+ (v_d + K e)`` is integrated over ``dt_s``, then a few
    pure error corrections bring the task error below ``tol``. A target outside the workspace, a
    correction that does not converge below ``max_error``, or a joint limit crossed raises
    WorkspaceError instead of returning a diverged solution.

    Args:
        kin: the arms' kinematics.
        q0: start configuration (n_q,), near the first target.
        targets: the task targets, one per sample.
        dt_s: sample interval [s].
        K_per_s: task error gain K [1/s].
        tol: residual norm of e (12,) to reach at each sample [m, rad].
        max_error: residual above which the sample is declared unreachable.
        max_corrections: error corrections per sample.
        q_posture: for redundant arms, the demonstrated posture q_demo (n_q,) kept by the secondary
            task of eq. kinematics2, (I - J^+ J) K_s (q_demo - q); None: no secondary task.
        K_s_per_s: gain K_s of the secondary task [1/s].

    Returns:
        q (N, n_q) joint references [rad].
    """
    from app.errors import WorkspaceError

    robot = kin.robot
    q = robot.check_q(q0, "q0").copy()
    if not np.isfinite(dt_s) or dt_s <= 0.0:
        raise InputError(f"dt_s must be a positive time step, got {dt_s}")
    bases = [robot.mj_model.body(f"{a}/base").id for a in ARMS]
    import mujoco

    d0 = mujoco.MjData(robot.mj_model)
    mujoco.mj_kinematics(robot.mj_model, d0)
    shoulders = [d0.xpos[b] + np.array([0.0, 0.0, SHOULDER_HEIGHT_M]) for b in bases]
    for k, target in enumerate(targets):
        for arm, p, s in zip(ARMS, tcp_targets(target), shoulders, strict=False):
            dist = float(np.linalg.norm(p - s))
            if dist > REACH_FROM_SHOULDER_M:
                raise WorkspaceError(
                    f"sample {k} (t = {k * dt_s:.3f} s): the {arm} TCP target {np.round(p, 3)} is "
                    f"{dist:.3f} m from the shoulder, beyond the LWR-4's reach of {REACH_FROM_SHOULDER_M} m"
                )
    out = np.empty((len(targets), robot.n_q))
    posture = None if q_posture is None else robot.check_q(q_posture, "q_posture")
    for k, target in enumerate(targets):
        if k > 0:
            pose, J, _ = kin.task(q, check=False)
            qd = ik_step(J, desired_task_velocity(pose, target), task_error(pose, target), K_per_s)
            if posture is not None:
                qd = qd + nullspace_step(J, K_s_per_s * (posture - q))
            q = q + dt_s * qd
        err = np.inf
        for _ in range(max_corrections):
            pose, J, _ = kin.task(q, check=False)
            e = task_error(pose, target)
            err = float(np.linalg.norm(e))
            if err < tol:
                break
            q = q + damped_pinv_solve(J, e, SIGMA_MIN)
        if not err < max_error or not np.all(np.isfinite(q)):
            raise WorkspaceError(
                f"sample {k} (t = {k * dt_s:.3f} s): inverse kinematics did not converge "
                f"(task error {err:.2e}), the target is unreachable or singular"
            )
        if np.any(q < robot.q_min) or np.any(q > robot.q_max):
            bad = [robot.joint_names[i] for i in np.flatnonzero((q < robot.q_min) | (q > robot.q_max))]
            raise WorkspaceError(f"sample {k} (t = {k * dt_s:.3f} s): joint limits exceeded at {bad}")
        out[k] = q
    return out
