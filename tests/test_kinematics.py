"""The cooperative task space: Jacobians against finite differences, and the IK."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from app.errors import InputError, WorkspaceError
from app.kinematics import (
    ArmKinematics,
    TaskTarget,
    absolute_rotation,
    orientation_error,
    solve_ik_trajectory,
    task_error,
    tcp_from_joint,
)
from app.robot import Robot
from app.trajectory import TaskSpec, task_targets


def rotation_rate_world(R_of: callable, q: np.ndarray, qd: np.ndarray, h: float = 1e-6) -> np.ndarray:  # type: ignore[valid-type]
    """Angular velocity in the world of the rotation R(q) moving with qd, by central differences."""
    R_plus, R_minus = R_of(q + h * qd), R_of(q - h * qd)
    return pin.log3(R_plus @ R_minus.T) / (2.0 * h)


def test_task_jacobian_matches_finite_differences_of_positions(kin: ArmKinematics, robot: Robot, rng) -> None:  # type: ignore[no-untyped-def]
    h = 1e-6
    for _ in range(5):
        q = robot.q_home + rng.uniform(-0.3, 0.3, robot.n_q)
        qd = rng.normal(size=robot.n_q)
        _, J, _ = kin.task(q)
        plus, _, _ = kin.task(q + h * qd)
        minus, _, _ = kin.task(q - h * qd)
        v = J @ qd
        np.testing.assert_allclose(v[0:3], (plus.p_abs - minus.p_abs) / (2 * h), atol=1e-6)
        np.testing.assert_allclose(v[6:9], (plus.p_rel - minus.p_rel) / (2 * h), atol=1e-6)


def test_a_tcp_read_off_its_joint_is_pinocchios_frame(robot: Robot, rng) -> None:  # type: ignore[no-untyped-def]
    """tcp_from_joint (what the tick reads) against pinocchio's own updateFramePlacement and
    getFrameJacobian(LOCAL_WORLD_ALIGNED), and against finite differences of the frame's position, for the
    arms' TCPs and for a tool frame with an offset and a turn on each (the arms' TCPs sit on their joints)."""
    model = pin.Model(robot.pin_model)
    frames = []
    for arm in ("left", "right"):
        tcp = model.frames[robot.tcp_frame_id[arm]]
        offset = pin.SE3(pin.exp3(rng.normal(size=3)), rng.uniform(-0.1, 0.1, 3))
        tool = model.addFrame(pin.Frame(f"{arm}_tool", tcp.parentJoint, robot.tcp_frame_id[arm], offset, pin.OP_FRAME))
        frames += [robot.tcp_frame_id[arm], tool]
    data = model.createData()
    n = robot.n_arm
    for _ in range(3):
        q = robot.q_home + rng.uniform(-0.5, 0.5, robot.n_q)
        pin.crba(model, data, q, pin.Convention.WORLD)  # as the controller: it fills data.J and data.oMi
        for i, f in enumerate(frames):
            frame = model.frames[f]
            joint = data.oMi[frame.parentJoint]
            first = 0 if i < 2 else n
            tcp = tcp_from_joint(
                data.J, first, n, joint.translation, joint.rotation,
                frame.placement.translation.copy(), frame.placement.rotation.copy(order="C"),
            )  # fmt: skip
            placement = pin.updateFramePlacement(model, data, f)
            J = pin.getFrameJacobian(model, data, f, pin.LOCAL_WORLD_ALIGNED)[:, first : first + n]
            np.testing.assert_allclose(tcp.p, placement.translation, atol=1e-14)
            np.testing.assert_allclose(tcp.R, placement.rotation, atol=1e-14)
            np.testing.assert_allclose(tcp.J, J, atol=1e-14)
            h, qd = 1e-6, rng.normal(size=robot.n_q)
            qd[np.r_[0:first, first + n : robot.n_q]] = 0.0  # the arm's own joints move the point
            positions = []
            for sign in (1.0, -1.0):
                d = model.createData()
                pin.framesForwardKinematics(model, d, q + sign * h * qd)
                positions.append(d.oMf[f].translation.copy())
            moved = (positions[0] - positions[1]) / (2 * h)
            np.testing.assert_allclose(tcp.J[:3] @ qd[first : first + n], moved, atol=1e-7)


def test_relative_angular_velocity_is_exact(kin: ArmKinematics, robot: Robot, rng) -> None:  # type: ignore[no-untyped-def]
    # The rate of R_rel = R_1^T R_2 is R_rel S(w_b) with w_b = R_2^T (w_2 - w_1): J_rel's rows must give
    # w_2 - w_1 = R_1 R_rel w_b, with w_b from central differences of R_rel.
    h = 1e-6
    for _ in range(5):
        q = robot.q_home + rng.uniform(-0.5, 0.5, robot.n_q)
        qd = rng.normal(size=robot.n_q)
        pose, J, _ = kin.task(q)
        R_plus, R_minus = kin.task(q + h * qd)[0].R_rel, kin.task(q - h * qd)[0].R_rel
        w_b = pin.log3(R_minus.T @ R_plus) / (2 * h)
        np.testing.assert_allclose((J @ qd)[9:12], pose.R_1 @ pose.R_rel @ w_b, atol=1e-5)


def test_absolute_angular_velocity_is_the_mean_for_a_fixed_relative_axis() -> None:
    # When R_2^1 turns about a fixed axis k, w_abs = (w_1 + w_2) / 2 holds exactly (eq. abs_w):
    # here R_1 is fixed and R_2 = R_1 exp(k theta(t)), so w_abs must be w_2 / 2 = R_1 k theta_dot / 2.
    R_1 = pin.exp3(np.array([0.2, -0.4, 0.9]))
    k = np.array([0.6, 0.0, 0.8])
    theta_dot, h = 1.3, 1e-6

    def R_abs(t: float) -> np.ndarray:
        return absolute_rotation(R_1, R_1 @ pin.exp3(k * (0.7 + theta_dot * t)))

    w_abs = pin.log3(R_abs(h) @ R_abs(-h).T) / (2 * h)
    np.testing.assert_allclose(w_abs, 0.5 * R_1 @ k * theta_dot, atol=1e-8)


def test_absolute_angular_velocity_is_close_to_the_mean_near_home(kin: ArmKinematics, robot: Robot, rng) -> None:  # type: ignore[no-untyped-def]
    # In general eq. abs_w is a first-order approximation in the angle of R_2^1 (small near home).
    for _ in range(5):
        q = robot.q_home + rng.uniform(-0.05, 0.05, robot.n_q)
        qd = rng.normal(size=robot.n_q)
        pose, J, _ = kin.task(q)
        theta = np.linalg.norm(pin.log3(pose.R_rel))
        w = rotation_rate_world(lambda qq: kin.task(qq)[0].R_abs, q, qd)
        err = np.linalg.norm((J @ qd)[3:6] - w)
        assert err <= 0.5 * theta * np.linalg.norm(qd) + 1e-6


def test_orientation_error_is_the_small_rotation_vector() -> None:
    R = pin.exp3(np.array([0.3, -0.2, 0.5]))
    phi = np.array([1e-3, -2e-3, 0.5e-3])
    R_d = pin.exp3(phi) @ R  # a small rotation about a world axis
    np.testing.assert_allclose(orientation_error(R, R_d), phi, atol=1e-8)
    np.testing.assert_allclose(absolute_rotation(R, R), R, atol=1e-12)


def test_ik_follows_a_smooth_task_trajectory(kin: ArmKinematics, robot: Robot) -> None:
    spec = TaskSpec(duration_s=6.0)
    home, _, _ = kin.task(robot.q_home)
    t = np.arange(0.0, spec.duration_s, 0.01)
    targets = task_targets(spec, home, t)
    q = solve_ik_trajectory(kin, robot.q_home, targets, 0.01)
    travelled = np.linalg.norm(targets[len(t) // 3].p_absd - home.p_abs)
    assert travelled > 0.1  # the absolute frame really moves (tens of cm)
    for qq, target in zip(q, targets, strict=False):
        pose, _, (tcp_1, tcp_2) = kin.task(qq)
        e = task_error(pose, target)
        assert np.linalg.norm(e[0:3]) < 1e-4 and np.linalg.norm(e[6:9]) < 1e-4
        assert np.linalg.norm(tcp_2.p - tcp_1.p) == pytest.approx(np.linalg.norm(home.p_rel), abs=1e-4)


def test_ik_refuses_an_unreachable_target(kin: ArmKinematics, robot: Robot) -> None:
    home, _, _ = kin.task(robot.q_home)
    far = TaskTarget(
        home.p_abs + np.array([1.5, 0.0, 0.0]),
        home.R_abs,
        home.R_abs.T @ home.p_rel,
        home.R_rel,
        np.zeros(6),
        np.zeros(3),
        np.zeros(3),
    )
    with pytest.raises(WorkspaceError, match="reach"):
        solve_ik_trajectory(kin, robot.q_home, [far], 0.01)
    # reachable for the distance check but a jump too large for the corrections: no diverged output
    jump = far._replace(p_absd=home.p_abs + np.array([0.0, 0.0, 0.45]))
    with pytest.raises(WorkspaceError):
        solve_ik_trajectory(kin, robot.q_home, [jump], 0.01, max_corrections=2)
    with pytest.raises(InputError):
        solve_ik_trajectory(kin, robot.q_home, [far], -1.0)


def test_the_compiled_small_products_equal_numpys(rng: np.random.Generator) -> None:
    from app.linalg import matmul, matTvec, matvec

    for shape in ((3, 3), (6, 6), (12, 12), (6, 7), (12, 14)):
        A = rng.normal(size=shape)
        x, y = rng.normal(size=shape[1]), rng.normal(size=shape[0])
        np.testing.assert_allclose(matvec(A, x), A @ x, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(matTvec(A, y), A.T @ y, rtol=1e-13, atol=1e-13)
        B = rng.normal(size=(shape[1], 4))
        np.testing.assert_allclose(matmul(A, B), A @ B, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(matmul(A.T, A), A.T @ A, rtol=1e-13, atol=1e-13)  # a transposed view


def test_the_products_into_a_row_write_that_row_only_even_over_stale_values(rng: np.random.Generator) -> None:
    from app.linalg import matTvec_into, matvec_into

    A = rng.normal(size=(6, 7))
    x, y = rng.normal(size=7), rng.normal(size=6)
    table = np.full((3, 7), 5.0)  # stale values: matTvec_into must not add to them
    matTvec_into(table[1], A, y)
    np.testing.assert_allclose(table[1], A.T @ y, rtol=1e-13, atol=1e-13)
    matvec_into(table[2, :6], A, x)
    np.testing.assert_allclose(table[2, :6], A @ x, rtol=1e-13, atol=1e-13)
    assert np.all(table[0] == 5.0) and table[2, 6] == 5.0


def test_copy_into_writes_a_row_of_a_table_and_refuses_another_length(rng: np.random.Generator) -> None:
    from app.linalg import copy_into

    table, x = np.zeros((3, 4)), rng.normal(size=4)
    copy_into(table[1], x)
    np.testing.assert_array_equal(table, np.vstack((np.zeros(4), x, np.zeros(4))))
    with pytest.raises(ValueError, match="differ in length"):
        copy_into(table[2], x[:3])
    assert not table[2].any()


def test_the_half_way_rotation_is_pinocchios_exp_of_half_the_log(rng: np.random.Generator) -> None:
    from app.kinematics import absolute_rotation
    from app.linalg import half_way_rotation

    for angle in (0.0, 1e-9, 0.3, 1.5, 3.0, np.pi - 1e-6):
        for _ in range(20):
            axis = rng.normal(size=3)
            R = pin.exp3(angle * axis / np.linalg.norm(axis))
            np.testing.assert_allclose(half_way_rotation(R), pin.exp3(0.5 * pin.log3(R)), atol=1e-9)
    R_1, R_2 = pin.exp3(rng.normal(size=3)), pin.exp3(rng.normal(size=3))
    half = absolute_rotation(R_1, R_2)
    np.testing.assert_allclose(R_1.T @ half @ R_1.T @ half, R_1.T @ R_2, atol=1e-9)  # (R_1^T R_abs)^2 = R_2^1


def test_the_compiled_lu_solve_equals_lapacks(rng: np.random.Generator) -> None:
    from app.linalg import lu_solve

    for n in (1, 3, 6, 7, 12):
        for _ in range(20):
            A, b = rng.normal(size=(n, n)), rng.normal(size=n)
            x = np.linalg.solve(A, b)
            tol = 1e-13 * np.linalg.cond(A) * np.linalg.norm(x)
            assert np.linalg.norm(lu_solve(A, b) - x) <= tol
            assert np.linalg.norm(lu_solve(np.asfortranarray(A), b) - x) <= tol  # any layout, same result
    P = np.eye(6)[[1, 0, 3, 2, 5, 4]] * 3.0  # zeros on the diagonal: only pivoting solves it
    np.testing.assert_allclose(lu_solve(P, np.arange(6.0)), np.linalg.solve(P, np.arange(6.0)), rtol=1e-15)
    S = rng.normal(size=(6, 6))
    S[:, 5] = 0.0  # exactly singular: inf, which damped_pinv_solve's bound test sends to its SVD
    assert np.isinf(lu_solve(S, np.ones(6))).all()
    N = rng.normal(size=(6, 6))
    N[2, 3] = np.nan
    assert not np.isfinite(lu_solve(N, np.ones(6))).all()


@pytest.mark.slow
def test_the_damped_solve_is_exact_when_regular_and_bounded_when_singular(rng: np.random.Generator) -> None:
    from app.linalg import damped_pinv_solve

    A, b = rng.normal(size=(6, 6)), rng.normal(size=6)
    np.testing.assert_allclose(damped_pinv_solve(A, b), np.linalg.solve(A, b), atol=1e-10)
    np.testing.assert_allclose(damped_pinv_solve(np.zeros((6, 6)), b), 0.0)
    S = A.copy()
    S[5] = S[4]  # singular: the damped solve stays finite and bounded by |b| / sigma_min
    x = damped_pinv_solve(S, b, 0.02)
    assert np.isfinite(x).all() and np.linalg.norm(x) <= np.linalg.norm(b) / 0.02 + 1e-9
    W = rng.normal(size=(6, 7))  # wide: the minimum-norm solution
    np.testing.assert_allclose(damped_pinv_solve(W, b), np.linalg.pinv(W) @ b, atol=1e-10)
